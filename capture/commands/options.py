"""Options several subcommands share: exposure times, the calibration store, the camera's identity
and settings, a ``--curve FILE``, the merge's options; each failure is a one-line
:class:`~capture.errors.UserError` naming the option."""

from __future__ import annotations

import argparse
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import UserError


def parse_times(values: Sequence[str] | None) -> list[float] | None:
    """``--times`` as seconds (fractions allowed: ``1/60``), or None when not given."""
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


def frame_times(frames, times: list[float] | None) -> list[float]:
    """The frames' exposure times: ``--times`` (one per frame), else each frame's EXIF ExposureTime."""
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


def store_path(args: argparse.Namespace) -> Path:
    """``--store``, else the default calibration store."""
    from calib.store import default_store_path

    return Path(args.store) if getattr(args, "store", None) else default_store_path()


def settings_from(args: argparse.Namespace, iso: bool = False) -> dict[str, str]:
    """``lens``, ``aperture`` (and ``iso``) from the options that were given."""
    out: dict[str, str] = {}
    if getattr(args, "lens", None):
        out["lens"] = str(args.lens).strip()
    for name in ("aperture",) + (("iso",) if iso else ()):
        v = getattr(args, name, None)
        if v is not None:
            if not (np.isfinite(v) and v > 0):
                raise UserError(f"--{name} {v}: must be a positive number")
            out[name] = f"{float(v):g}"
    return out


def frames_camera_key(args: argparse.Namespace, frames):
    """``--camera-id``, else the frames' EXIF identity; None when neither exists."""
    from calib.store import CameraKey

    if getattr(args, "camera_id", None):
        return CameraKey.parse(args.camera_id)
    f = frames[0]
    if f.make or f.model or f.serial:
        return CameraKey(f.make or "", f.model or "", f.serial or "")
    return None


def camera_key(args: argparse.Namespace, frames, what: str):
    """:func:`frames_camera_key`; UserError naming ``what`` when there is none."""
    key = frames_camera_key(args, frames)
    if key is None:
        raise UserError(f"{what} needs --camera-id NAME ({frames[0].path.name} has no camera identity in its EXIF)")
    return key


def files_camera_key(args: argparse.Namespace):
    """The source options of the calibration commands: ``--camera URI`` or ``--from FRAME... --camera-id NAME``.

    Returns the :class:`calib.store.CameraKey` of ``--camera-id`` for ``--from`` (None for ``--camera``);
    a one-line UserError for both, neither, or ``--from`` without an id.
    """
    from calib.store import CameraKey

    if args.from_files:
        if args.camera is not None:
            raise UserError("give either --camera or --from, not both")
        if not args.camera_id:
            raise UserError("--from needs --camera-id NAME (MAKE/MODEL/SERIAL or a free name)")
        return CameraKey.parse(args.camera_id)
    if args.camera is None:
        raise UserError("give --camera URI or --from FRAME...")
    return None


def read_curve_option(path: str, option: str = "--curve"):
    """The ResponseCurve of a ``--curve FILE``: JSON from ``hdrcap curves export``, CSV or ``.npy``.

    Any failure to read or validate it becomes a one-line UserError naming the option and the file.
    """
    from calib.curve_file import read_curve_file

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{option} {p}: " + ("no such file" if not p.exists() else "not a regular file"))
    try:
        with warnings.catch_warnings():
            # numpy's casts of odd files (complex values, overflow) warn; here they mean the file is bad
            warnings.simplefilter("error", getattr(np, "exceptions", np).ComplexWarning)
            warnings.simplefilter("error", RuntimeWarning)
            curve, _, _ = read_curve_file(p)
    except Exception as exc:  # the readers' ValueErrors, and whatever numpy/json raise on odd files
        msg = " ".join(str(exc).split()) or type(exc).__name__
        if not msg.startswith(str(p)):
            msg = f"{p}: cannot use it as a response curve: {msg}"
        raise UserError(f"{option} {msg}") from None
    return curve


def add_merge_options(m: argparse.ArgumentParser, whose: str) -> None:
    """The merge's options that ``hdrcap merge`` and ``hdrcap reprocess`` share (alignment, weights, ghosts,
    exposure source, precision, corrections); ``whose`` says whose stored records the corrections use."""
    m.add_argument("--no-align", action="store_true", help="skip MTB alignment")
    m.add_argument("--registration", choices=("mtb", "translation", "euclidean", "affine", "homography"),
                   default="mtb", help="refine the MTB offsets into this motion model (hand-held brackets; "
                                       "8-bit frames; default mtb: integer shifts only)")
    m.add_argument("--reference", type=int, metavar="K", help="index of the reference frame (default: the middle exposure)")
    m.add_argument("--weighting", choices=("noise", "hat_dt", "hat"), default="noise",
                   help="merge weights: noise-optimal inverse variance (default), hat×Δt, or the paper's hat")
    m.add_argument("--deghost", action="store_true", help="detect moving objects and fill them from one frame")
    m.add_argument("--trust-pixels", action="store_true",
                   help="merge with the exposure ratios measured from the pixels instead of the metadata")
    m.add_argument("--float32", action="store_true", help="full-float EXR instead of half")
    m.add_argument("--units", choices=("relative", "cd/m2"), default="relative",
                   help=f"cd/m2: scale by {whose} stored absolute calibration (hdrcap calibrate-absolute; exr output)")
    m.add_argument("--flat-field", action="store_true",
                   help=f"divide by {whose} stored vignetting model (hdrcap calibrate-flat)")
    m.add_argument("--lens", metavar="L", help="--flat-field/--units: stored record for this lens")
    m.add_argument("--aperture", type=float, metavar="F", help="--flat-field/--units: stored record for this f-number")
    m.add_argument("--iso", type=float, metavar="ISO", help="--units: stored absolute scale for this ISO")
