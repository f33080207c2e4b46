"""The ``hdrcap`` command line: parse, call, print.

Exit codes: 0 success; 1 an unexpected internal failure; 2 bad input or
configuration (a one-line message, no traceback); 3 a camera that cannot be
opened; 4 no usable OpenCL device.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_CAMERA = 3
EXIT_OPENCL = 4


class UserError(Exception):
    """An error in what the user asked for; printed as one line, exit code 2."""


def _parse_times(values: Sequence[str] | None) -> list[float] | None:
    from .bracket import parse_exposure_time

    if values is None:
        return None
    out = []
    for v in values:
        try:
            out.append(parse_exposure_time(v))
        except ValueError as exc:
            raise UserError(f"--times: {exc}") from None
    return out


def _frame_times(frames, times: list[float] | None) -> list[float]:
    names = [f.path.name for f in frames]
    if times is not None:
        if len(times) != len(frames):
            raise UserError(f"--times gives {len(times)} values for {len(frames)} frames")
        return times
    missing = [n for f, n in zip(frames, names) if f.exif_exposure_s is None]
    if missing:
        raise UserError(
            f"{missing[0]}: no EXIF ExposureTime; give the exposure of every frame with --times "
            "(seconds, fractions allowed: --times 1/60 1/15 1/4)"
        )
    return [float(f.exif_exposure_s) for f in frames]


def _cmd_merge(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.curve import load_curve

    from .frames import check_times, read_bracket_files
    from .pipeline import process_bracket
    from .radiance_io import FORMATS, write_radiance

    out = Path(args.output)
    if out.suffix.lower() not in FORMATS:
        raise UserError(f"{out}: unsupported output format '{out.suffix}' (use .exr, .hdr or .pfm)")
    frames = read_bracket_files(args.frames)
    times = check_times(_frame_times(frames, _parse_times(args.times)), [f.path.name for f in frames])
    if args.reference is not None and not 0 <= args.reference < len(frames):
        raise UserError(f"--reference {args.reference}: must be between 0 and {len(frames) - 1}")
    inv = load_curve(args.curve).inverse if args.curve else None
    result = process_bracket(
        [f.pixels for f in frames],
        times,
        inverse_response=inv,
        align=not args.no_align,
        reference=args.reference,
        weighting=args.weighting,
        preview=args.preview is not None,
    )
    first = frames[0]
    meta = {
        "exposure_times_s": ",".join(repr(float(t)) for t in times),
        "frames": ",".join(f.path.name for f in frames),
        "camera": " ".join(x for x in (first.make, first.model, first.serial) if x) or "unknown",
        "curve": str(args.curve) if args.curve else result.curve_source,
        "weighting": args.weighting,
        "units": "relative radiance (inverse response / exposure time)",
    }
    if result.alignment is not None:
        meta["offsets"] = json.dumps(result.alignment.offsets)
        meta["reference_frame"] = frames[result.alignment.reference].path.name
    write_radiance(out, result.radiance, meta, float32=args.float32)
    if args.preview is not None and result.preview is not None:
        from .outputs import write_preview

        write_preview(args.preview, result.preview)
    n_clip = int(np.count_nonzero(result.clipped))
    print(f"wrote {out} ({result.radiance.shape[1]}×{result.radiance.shape[0]}, curve: {meta['curve']}, "
          f"{n_clip} pixel(s) clipped in every frame)")
    if result.alignment is not None:
        for f, (dx, dy), c in zip(frames, result.alignment.offsets, result.alignment.confidence):
            print(f"  {f.path.name}: dx={dx:+d} dy={dy:+d} confidence={c:.3f}")
    return EXIT_OK


def _cmd_align(args: argparse.Namespace) -> int:
    import numpy as np

    from merge_cl.align import align_mtb

    from .frames import read_bracket_files
    from .pipeline import to_8bit_for_alignment

    frames = read_bracket_files(args.frames)
    if args.reference is not None and not 0 <= args.reference < len(frames):
        raise UserError(f"--reference {args.reference}: must be between 0 and {len(frames) - 1}")
    times = [f.exif_exposure_s for f in frames]
    times_arg = None if any(t is None for t in times) else np.asarray(times, dtype=np.float64)
    res = align_mtb([to_8bit_for_alignment(f.pixels) for f in frames], reference=args.reference, times=times_arg)
    rows = [
        {"frame": str(f.path), "dx": int(dx), "dy": int(dy), "confidence": round(float(c), 4),
         "disagreement": round(float(d), 4), "reference": i == res.reference}
        for i, (f, (dx, dy), c, d) in enumerate(zip(frames, res.offsets, res.confidence, res.disagreement))
    ]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            mark = " (reference)" if r["reference"] else ""
            print(f"{r['frame']}: dx={r['dx']:+d} dy={r['dy']:+d} confidence={r['confidence']:.3f}{mark}")
    return EXIT_OK


def _cmd_daemon(args: argparse.Namespace) -> int:
    from .bracket import parse_exposure_time
    from .daemon import DaemonOptions, run_daemon

    try:
        center = parse_exposure_time(args.center)
    except ValueError as exc:
        raise UserError(f"--center: {exc}") from None
    if args.ev_step <= 0:
        raise UserError(f"--ev-step {args.ev_step}: must be positive")
    if args.frames < 2:
        raise UserError(f"--frames {args.frames}: a bracket needs at least 2 frames")
    if args.brackets is not None and args.brackets < 1:
        raise UserError(f"--brackets {args.brackets}: must be at least 1")
    opts = DaemonOptions(
        camera_uri=args.camera,
        out_dir=Path(args.out),
        brackets=args.brackets,
        center_s=center,
        ev_step=args.ev_step,
        frames=args.frames,
        interval_s=args.interval,
        fmt="." + args.format,
        align=not args.no_align,
    )
    return run_daemon(opts)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hdrcap", description="Exposure brackets to calibrated HDR radiance maps.")
    p.add_argument("--cl-device", metavar="SPEC",
                   help="OpenCL device: PLATFORM[:DEVICE], platform index or name substring "
                        "(default: $HDRCAP_CL_DEVICE, else PoCL's CPU device)")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("merge", help="merge bracket frames into a radiance map")
    m.add_argument("frames", nargs="+", metavar="FRAME", help="8/16-bit PNG, TIFF or JPEG frames")
    m.add_argument("--times", nargs="+", metavar="T", help="exposure times in seconds (1/60 allowed); default: EXIF")
    m.add_argument("--curve", metavar="FILE", help="inverse response (.csv code,r,g,b or .npy); default: recovered from the frames")
    m.add_argument("--no-align", action="store_true", help="skip MTB alignment")
    m.add_argument("--reference", type=int, metavar="K", help="index of the reference frame (default: the middle exposure)")
    m.add_argument("--weighting", choices=("hat_dt", "hat"), default="hat_dt", help="merge weights (default hat_dt)")
    m.add_argument("--float32", action="store_true", help="full-float EXR instead of half")
    m.add_argument("--preview", metavar="JPG", help="also write a tone-mapped preview")
    m.add_argument("-o", "--output", required=True, metavar="OUT", help="output .exr, .hdr or .pfm")
    m.set_defaults(func=_cmd_merge)

    a = sub.add_parser("align", help="MTB alignment offsets of bracket frames")
    a.add_argument("frames", nargs="+", metavar="FRAME")
    a.add_argument("--reference", type=int, metavar="K", help="index of the reference frame")
    a.add_argument("--json", action="store_true", help="print JSON")
    a.set_defaults(func=_cmd_align)

    d = sub.add_parser("daemon", help="capture, align, merge and write brackets continuously")
    d.add_argument("--camera", required=True, metavar="URI", help="camera URI, e.g. sim://?scene=window")
    d.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    d.add_argument("--brackets", type=int, metavar="N", help="stop after N brackets (default: run until stopped)")
    d.add_argument("--center", default="1/60", metavar="T", help="centre exposure in seconds (default 1/60)")
    d.add_argument("--ev-step", type=float, default=2.0, metavar="S", help="stops between frames (default 2)")
    d.add_argument("--frames", type=int, default=5, metavar="N", help="frames per bracket (default 5)")
    d.add_argument("--interval", type=float, default=0.0, metavar="S", help="seconds between bracket starts")
    d.add_argument("--format", choices=("exr", "hdr"), default="exr", help="radiance file format")
    d.add_argument("--no-align", action="store_true", help="skip MTB alignment")
    d.set_defaults(func=_cmd_daemon)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="hdrcap: %(levelname)s: %(message)s")

    from merge_cl.context import OpenCLUnavailableError, select_device

    from .camera import CameraError
    from .frames import FrameReadError
    from .radiance_io import RadianceFileError

    try:
        select_device(args.cl_device)
        return int(args.func(args))
    except OpenCLUnavailableError as exc:
        print(f"hdrcap: error: {exc}", file=sys.stderr)
        return EXIT_OPENCL
    except CameraError as exc:
        print(f"hdrcap: error: {exc}", file=sys.stderr)
        return EXIT_CAMERA
    except (UserError, FrameReadError, RadianceFileError, ValueError) as exc:
        print(f"hdrcap: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
