"""`hdrcap daemon`: capture and merge brackets continuously."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import EXIT_OK, UserError


def run(args: argparse.Namespace) -> int:
    from ..bracket import parse_exposure_time
    from ..daemon import DaemonOptions, run_daemon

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


def register(sub: argparse._SubParsersAction) -> None:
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
    d.set_defaults(func=run)
