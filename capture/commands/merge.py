"""`hdrcap merge`: bracket files to a radiance map."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from ..errors import EXIT_OK, UserError


def _parse_times(values: Sequence[str] | None) -> list[float] | None:
    from ..bracket import parse_exposure_time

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


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.curve import load_curve

    from ..frames import check_times, read_bracket_files
    from ..pipeline import process_bracket
    from ..radiance_io import FORMATS, write_radiance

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
        from ..outputs import write_preview

        write_preview(args.preview, result.preview)
    n_clip = int(np.count_nonzero(result.clipped))
    print(f"wrote {out} ({result.radiance.shape[1]}×{result.radiance.shape[0]}, curve: {meta['curve']}, "
          f"{n_clip} pixel(s) clipped in every frame)")
    if result.alignment is not None:
        for f, (dx, dy), c in zip(frames, result.alignment.offsets, result.alignment.confidence):
            print(f"  {f.path.name}: dx={dx:+d} dy={dy:+d} confidence={c:.3f}")
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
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
    m.set_defaults(func=run)
