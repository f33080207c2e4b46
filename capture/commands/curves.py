"""`hdrcap curves`: list, show, export, import and pin stored response curves."""

from __future__ import annotations

import argparse
import json

from calib.curve_file import EXPORT_FORMATS

from ..errors import EXIT_OK, UserError
from .options import store_path


def _line(s) -> str:
    settings = ",".join(f"{k}={v}" for k, v in sorted(s.settings.items())) or "-"
    return (f"{s.id:5d}{'*' if s.pinned else ' '} {str(s.camera):32s} {settings:20s} {s.curve.method:48s} "
            f"residual {s.curve.residual:.4g}  {s.created_at.isoformat(timespec='seconds')}")


def run(args: argparse.Namespace) -> int:
    from calib.curve_file import export_curve, read_curve_file
    from calib.store import CalibrationStore, CameraKey

    from ..outputs import check_outputs
    from ..radiance_io import os_reason

    act = args.action
    store_file = store_path(args)
    if act == "import":
        check_outputs([], [("curve file", args.file)], store_file, store_written=True)
        try:
            curve, cam, settings = read_curve_file(args.file)
        except Exception as exc:  # the reader's ValueErrors, and whatever numpy/json raise on odd files
            msg = " ".join(str(exc).split()) or type(exc).__name__
            raise UserError(msg if msg.startswith(str(args.file)) else f"{args.file}: {msg}") from None
        key = CameraKey.parse(args.camera_id) if args.camera_id else cam
        if key is None:
            raise UserError(f"{args.file}: carries no camera identity; give --camera-id NAME")
        with CalibrationStore(args.store) as store:
            cid = store.add_curve(key, curve, settings or {})
        print(f"imported {args.file} as curve {cid} for {key}")
        return EXIT_OK
    if act == "export":
        # before the store is opened: the output may not be the store (or its -wal/-shm), nor a folder
        # or a file in a folder that does not exist or cannot be written
        check_outputs([("-o", args.output, None if args.format else tuple(f".{f}" for f in EXPORT_FORMATS))],
                      store=store_file)
    readonly = act in ("list", "show", "export")
    with CalibrationStore(args.store, readonly=readonly) as store:
        if act == "list":
            for s in store.list_curves():
                print(_line(s))
        elif act == "show":
            s = store.get_curve(args.id)
            print(_line(s))
            print(json.dumps({"summary": s.curve.summary, "params": s.curve.params}, indent=1, default=str))
        elif act == "export":
            s = store.get_curve(args.id)
            try:
                out = export_curve(s, args.output, args.format)
            except OSError as exc:  # calib.store writes it through a temporary file it removes on failure
                raise UserError(f"-o {args.output}: cannot write ({os_reason(exc)})") from None
            print(f"wrote {out}")
        elif act == "pin":
            store.pin(args.id)
            print(f"pinned curve {args.id}")
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("curves", help="manage the calibration store")
    c.add_argument("--store", metavar="PATH", help="calibration store (default $HDRCAP_STORE, else the user data dir)")
    s = c.add_subparsers(dest="action", required=True)
    s.add_parser("list", help="all stored curves (* = pinned)")
    sh = s.add_parser("show", help="one curve's details")
    sh.add_argument("id", type=int)
    ex = s.add_parser("export", help="write a curve to a file")
    ex.add_argument("id", type=int)
    exts = ", ".join(f".{f}" for f in EXPORT_FORMATS)
    ex.add_argument("-o", "--output", required=True, metavar="FILE", help=f"{exts} (other names with --format)")
    ex.add_argument("--format", choices=EXPORT_FORMATS, help=f"default: from the extension ({exts})")
    im = s.add_parser("import", help="add a curve from JSON, CSV or .npy (OpenCV 256x1x3 allowed)")
    im.add_argument("file")
    im.add_argument("--camera-id", metavar="NAME", help="MAKE/MODEL/SERIAL or a free name (JSON carries its own)")
    pn = s.add_parser("pin", help="make a curve current for its camera and settings")
    pn.add_argument("id", type=int)
    c.set_defaults(func=run)
