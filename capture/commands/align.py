"""`hdrcap align`: MTB offsets of bracket files."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import EXIT_OK, UserError


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from merge_cl.align import align_mtb

    from ..frames import read_bracket_files
    from ..pipeline import frames_for_alignment

    frames = read_bracket_files(args.frames)
    if args.reference is not None and not 0 <= args.reference < len(frames):
        raise UserError(f"--reference {args.reference}: must be between 0 and {len(frames) - 1}")
    times = [f.exif_exposure_s for f in frames]
    times_arg = None if any(t is None for t in times) else np.asarray(times, dtype=np.float64)
    try:
        res = align_mtb(frames_for_alignment([f.pixels for f in frames]), reference=args.reference, times=times_arg,
                        names=[f.path.name for f in frames])
    except ValueError as exc:  # what these frames cannot give; the message names them
        names = ", ".join(f.path.name for f in frames)
        raise UserError(f"{names}: cannot align: {' '.join(str(exc).split())}") from None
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


def register(sub: argparse._SubParsersAction) -> None:
    a = sub.add_parser("align", help="MTB alignment offsets of bracket frames")
    a.add_argument("frames", nargs="+", metavar="FRAME")
    a.add_argument("--reference", type=int, metavar="K", help="index of the reference frame")
    a.add_argument("--json", action="store_true", help="print JSON")
    a.set_defaults(func=run)
