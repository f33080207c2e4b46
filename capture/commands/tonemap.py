"""`hdrcap tonemap`: a radiance map (.exr/.hdr/.pfm) to an 8-bit sRGB JPEG or PNG.

Reads with :func:`capture.radiance_io.read_radiance`, maps with
:func:`merge_cl.tonemap.tonemap` and writes atomically with
:func:`capture.outputs.write_preview` (temporary name + rename), so a failure
leaves no file. Operator options not given keep the operator's defaults
(the papers': key 0.18, φ 8, ε 0.05, bias 0.85, contrast 5, σ_r 0.4 …); an
option that the chosen operator does not take is refused.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..errors import EXIT_OK, UserError


# CLI option -> the open interval its value must lie in (and every value must be finite)
_RANGES = {
    "key": (0.0, math.inf), "white": (0.0, math.inf), "phi": (0.0, math.inf), "epsilon": (0.0, math.inf),
    "bias": (0.0, 1.0), "contrast": (1.0, math.inf), "sigma_space": (0.0, math.inf), "sigma_range": (0.0, math.inf),
}


def _check_option(src: Path, opt: str, value: float) -> None:
    """UserError, in the operators' own wording plus the option, for a value outside its range."""
    lo, hi = _RANGES[opt]
    flag = "--" + opt.replace("_", "-")
    if not math.isfinite(value):
        raise UserError(f"{src}: {opt} must be a finite number, got {value} ({flag})")
    if not lo < value < hi:
        want = f"between {lo:g} and {hi:g} (exclusive)" if math.isfinite(hi) else f"> {lo:g}"
        raise UserError(f"{src}: {opt} must be {want}, got {value:g} ({flag})")


# CLI option -> the operator keyword it sets
_OPTIONS = {
    "key": "key", "white": "white", "phi": "phi", "epsilon": "epsilon", "bias": "bias",
    "contrast": "contrast", "sigma_space": "sigma_space", "sigma_range": "sigma_range",
}


def run(args: argparse.Namespace) -> int:
    from merge_cl.tonemap import OPERATORS, tonemap

    from calib.store import default_store_path

    from ..outputs import PREVIEW_FORMATS, check_outputs, write_preview
    from ..radiance_io import read_radiance

    src = Path(args.input)
    (out,) = check_outputs([("-o", args.output, PREVIEW_FORMATS)], [("input", src)], default_store_path())
    if args.operator not in OPERATORS:
        raise UserError(f"--operator {args.operator}: unknown (use {', '.join(OPERATORS)})")
    if not 1 <= args.quality <= 100:
        raise UserError(f"--quality {args.quality}: must be between 1 and 100")
    params = {kw: getattr(args, opt) for opt, kw in _OPTIONS.items() if getattr(args, opt) is not None}
    for opt in _OPTIONS:
        if getattr(args, opt) is not None:
            _check_option(src, opt, getattr(args, opt))
    radiance, _ = read_radiance(src)
    try:
        image = tonemap(radiance, args.operator, **params)
    except ValueError as exc:
        raise UserError(f"{src}: {exc}") from None
    write_preview(out, image, quality=args.quality)
    print(f"wrote {out} ({image.shape[1]}×{image.shape[0]}, {args.operator})")
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser("tonemap", help="tone-map a radiance map to an 8-bit JPEG or PNG")
    t.add_argument("input", metavar="IN", help="radiance map: .exr, .hdr or .pfm")
    t.add_argument("-o", "--output", required=True, metavar="OUT", help="output .jpg, .jpeg or .png")
    t.add_argument("--operator", default="reinhard", metavar="NAME",
                   help="reinhard (2002 global, default), reinhard-local (dodging and burning), "
                        "drago (2003), durand (2002 bilateral)")
    t.add_argument("--key", type=float, help="reinhard, reinhard-local: key a (default 0.18)")
    t.add_argument("--white", type=float, help="reinhard: luminance mapped to white (default: the maximum)")
    t.add_argument("--phi", type=float, help="reinhard-local: sharpening φ (default 8)")
    t.add_argument("--epsilon", type=float, help="reinhard-local: activity threshold ε (default 0.05)")
    t.add_argument("--bias", type=float, help="drago: bias b in (0, 1) (default 0.85)")
    t.add_argument("--contrast", type=float, help="durand: base-layer target contrast (default 5)")
    t.add_argument("--sigma-space", type=float, dest="sigma_space",
                   help="durand: spatial σ in pixels (default 2%% of the larger side)")
    t.add_argument("--sigma-range", type=float, dest="sigma_range",
                   help="durand: range σ in log10 units (default 0.4)")
    t.add_argument("--quality", type=int, default=92, help="JPEG quality (default 92)")
    t.set_defaults(func=run)
