"""`hdrcap daemon`: capture, align, merge and write brackets continuously (see :mod:`capture.daemon`).

Options given on the command line override the config file (``--config``);
each maps to one config key (shown in ``--help``), validated by the same rules.
"""

from __future__ import annotations

import argparse
import codecs
import os
import sys
import threading

from ..errors import UserError


def run(args: argparse.Namespace) -> int:
    from ..daemon import run_daemon

    if args.brackets is not None and args.brackets < 1:
        raise UserError(f"--brackets {args.brackets}: must be at least 1")
    if args.config is not None:
        _check_config_text(args.config)
    overrides: dict[str, object] = {}
    for opt, key in (("camera", "camera.uri"), ("out", "output.dir"), ("center", "bracket.center"),
                     ("ev_step", "bracket.ev_step"), ("frames", "bracket.frames"), ("format", "output.format"),
                     ("listen", "http.listen")):
        value = getattr(args, opt)
        if value is not None:
            overrides[key] = value
    if args.interval is not None:
        overrides["schedule.interval_s"] = args.interval
        overrides["schedule.mode"] = "interval"
    elif args.config is None and str(args.camera or "").startswith("folder:"):
        # a watched folder's brackets are taken as they arrive: the default interval paces a camera
        overrides["schedule.interval_s"] = 0.0
    if args.no_align:
        overrides["pipeline.align"] = False
    if args.log_json:
        overrides["log.format"] = "json"
    if args.auto_bracket:
        overrides["bracket.mode"] = "auto"
    if args.save_frames:
        overrides["output.save_frames"] = True
    if args.config is None and "output.dir" not in overrides:
        overrides["output.dir"] = "out"
    code = run_daemon(args.config, overrides, brackets=args.brackets)
    if any(t.name in ("hdrcap-align", "hdrcap-merge") and t.is_alive() for t in threading.enumerate()):
        # Stopped while a stage was inside a long kernel: its result is discarded anyway; exit now rather
        # than wait for it (outputs are written atomically and the writer has finished).
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _check_config_text(path: str) -> None:
    """A --config that is not UTF-8 text (an image given by mistake) is refused naming the file.

    TOML is UTF-8 by definition; the config loader reports what else is wrong (missing file, syntax,
    keys) with the file and key in the message.
    """
    limit = 16 << 20  # a config is a few KB; a huge file is still told apart by its first 16 MiB
    try:
        with open(path, "rb") as f:
            data = f.read(limit)
    except OSError:
        return  # missing or unreadable: the loader's message says which
    try:
        codecs.getincrementaldecoder("utf-8")().decode(data, final=len(data) < limit)
    except UnicodeDecodeError as exc:
        raise UserError(f"--config {path}: not a TOML file (not UTF-8 text: byte 0x{data[exc.start]:02x} at "
                        f"offset {exc.start})") from None


def _int_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser(
        "daemon", help="capture, align, merge and write brackets unattended",
        description="Capture, align, merge and write brackets until stopped (SIGTERM/SIGINT; SIGHUP re-reads "
                    "--config). Defaults without a config: one bracket every 60 s (schedule.mode = \"interval\", "
                    "schedule.interval_s = 60; --interval 0 captures one bracket after the other), 7 frames 2 stops "
                    "apart centred on 1/60 s (12 stops between the ends; --auto-bracket plans each bracket from the "
                    "last map instead; a folder:// camera's brackets are taken as they arrive), outputs under ./out, status "
                    "on http://127.0.0.1:8765.")
    d.add_argument("--config", metavar="FILE", help="TOML config (see hdrcap.example.toml); options below override it")
    d.add_argument("--camera", metavar="URI", help="camera URI, e.g. sim://?scene=window [camera.uri]")
    d.add_argument("--out", metavar="DIR", help="output folder (default: out) [output.dir]")
    d.add_argument("--brackets", type=_int_arg, metavar="N", help="stop after N written brackets (default: run until stopped)")
    d.add_argument("--center", metavar="T", help="centre exposure in seconds (default 1/60) [bracket.center]")
    d.add_argument("--ev-step", type=float, metavar="S", help="stops between frames (default 2) [bracket.ev_step]")
    d.add_argument("--frames", type=_int_arg, metavar="N", help="frames per bracket (default 7) [bracket.frames]")
    d.add_argument("--auto-bracket", action="store_true", help="choose exposures from the last map [bracket.mode]")
    d.add_argument("--save-frames", action="store_true",
                   help="keep each bracket's frames as PNG beside its map, for hdrcap reprocess [output.save_frames]")
    d.add_argument("--interval", type=float, metavar="S",
                   help="seconds between bracket starts (default 60; 0: one after the other) [schedule.interval_s]")
    d.add_argument("--format", choices=("exr", "hdr"), help="radiance file format (default exr) [output.format]")
    d.add_argument("--no-align", action="store_true", help="skip MTB alignment [pipeline.align]")
    d.add_argument("--listen", metavar="HOST:PORT", help="HTTP address (default 127.0.0.1:8765; '' disables) [http.listen]")
    d.add_argument("--log-json", action="store_true", help="JSON log lines [log.format]")
    d.set_defaults(func=run)
