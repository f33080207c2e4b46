"""`hdrcap merge`: bracket files to a radiance map."""

from __future__ import annotations

import argparse
import json
import logging
import warnings
from collections.abc import Sequence
from pathlib import Path

from ..errors import EXIT_OK, UserError

log = logging.getLogger("hdrcap.merge")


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


def read_curve_option(path: str, option: str = "--curve"):
    """The ResponseCurve of a ``--curve FILE``: JSON from ``hdrcap curves export``, CSV or ``.npy``.

    Any failure to read or validate it becomes a one-line UserError naming the option and the file.
    """
    import numpy as np

    from calib.store import read_curve_file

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


def store_path(args: argparse.Namespace) -> Path:
    """``--store``, else the default calibration store."""
    from calib.store import default_store_path

    return Path(args.store) if getattr(args, "store", None) else default_store_path()


def _stored_curve(args: argparse.Namespace, frames):
    """Current stored curve for --camera-id, else for the frames' EXIF identity when one is stored:
    (inverse, source, measured code range), Nones when there is none."""
    from calib.store import CalibrationStore, CameraKey, default_store_path

    if args.camera_id:
        key = CameraKey.parse(args.camera_id)
    else:
        f = frames[0]
        if not (f.make or f.model or f.serial):
            return None, None, None
        key = CameraKey(f.make or "", f.model or "", f.serial or "")
    path = Path(args.store) if args.store else default_store_path()
    if not path.is_file():
        if args.camera_id:
            raise UserError(f"--camera-id {args.camera_id}: calibration store {path} does not exist")
        return None, None, None
    with CalibrationStore(path, readonly=True) as store:
        stored = store.current_curve(key)
    if stored is None:
        if args.camera_id:
            raise UserError(f"--camera-id {args.camera_id}: no curve stored for {key} in {path}")
        return None, None, None
    return stored.curve.inverse, f"store:{path}#{stored.id}", stored.curve.measured


def _stored_noise(args: argparse.Namespace, frames):
    """The camera's stored sensor noise model (``hdrcap calibrate`` stores one), or None.

    Looked up like the curve (--camera-id, else the frames' EXIF identity); when
    none is stored the merge estimates the noise from the bracket itself.
    """
    from calib.store import CalibrationStore, CameraKey, default_store_path
    from merge_cl.noise import NoiseModel

    f = frames[0]
    if args.camera_id:
        key = CameraKey.parse(args.camera_id)
    elif f.make or f.model or f.serial:
        key = CameraKey(f.make or "", f.model or "", f.serial or "")
    else:
        return None, None
    path = Path(args.store) if args.store else default_store_path()
    if not path.is_file():
        return None, None
    with CalibrationStore(path, readonly=True) as store:
        stored = store.current_noise_model(key)
    if stored is None:
        return None, None
    return NoiseModel(**stored.value), f"store:{path}#{stored.id}"


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..frames import check_times, read_bracket_files
    from ..outputs import PREVIEW_FORMATS, check_outputs, stage_preview
    from ..pipeline import process_bracket
    from ..radiance_io import FORMATS, commit_staged, discard_staged, stage_radiance

    inputs = [("frame", f) for f in args.frames] + [("--curve", args.curve)]
    out, preview_path = check_outputs(
        [("-o", args.output, FORMATS), ("--preview", args.preview, PREVIEW_FORMATS)], inputs, store_path(args))
    if args.units == "cd/m2" and out.suffix.lower() != ".exr":
        raise UserError(f"{out}: --units cd/m2 needs an .exr output (only OpenEXR carries the units attributes)")
    parsed_times = _parse_times(args.times)
    given = read_curve_option(args.curve) if args.curve else None
    inv, measured = (given.inverse, given.measured) if given is not None else (None, None)
    frames = read_bracket_files(args.frames)
    times = check_times(_frame_times(frames, parsed_times), [f.path.name for f in frames],
                        source="--times" if parsed_times is not None else "EXIF")
    if args.reference is not None and not 0 <= args.reference < len(frames):
        raise UserError(f"--reference {args.reference}: must be between 0 and {len(frames) - 1}")
    if args.reference is not None and args.no_align:
        raise UserError(f"--reference {args.reference} picks the alignment's reference frame: drop --no-align "
                        "(without alignment every frame stays where it is)")
    unused = [f"--{name}" for name in ("lens", "aperture", "iso") if getattr(args, name, None) is not None]
    if unused and not args.flat_field and args.units != "cd/m2":
        raise UserError(f"{' '.join(unused)} only choose the stored flat field or absolute scale: add --flat-field "
                        "or --units cd/m2, or drop them")
    if args.registration != "mtb":
        if args.no_align:
            raise UserError(f"--registration {args.registration} refines the alignment: drop --no-align")
        if frames[0].pixels.dtype != np.uint8:
            raise UserError(f"{frames[0].path}: --registration {args.registration} needs 8-bit frames "
                            "(16-bit frames are aligned with integer MTB offsets)")
    from .calibrate_absolute import check_provenance, stored_absolute_scale
    from .calibrate_flat import stored_vignetting

    flat = stored_vignetting(args, frames) if args.flat_field else None
    absolute = stored_absolute_scale(args, frames) if args.units == "cd/m2" else None
    if inv is None:
        inv, args.curve, measured = _stored_curve(args, frames)
    noise, noise_source = _stored_noise(args, frames) if args.weighting == "noise" else (None, None)
    exposure_lines: list[str] = []  # the check's lines: printed below, by file name, once
    try:
        result = process_bracket(
            [f.pixels for f in frames],
            times,
            inverse_response=inv,
            align=not args.no_align,
            reference=args.reference,
            weighting=args.weighting,
            preview=preview_path is not None,
            deghost=args.deghost,
            exposure_source="pixels" if args.trust_pixels else "metadata",
            verify=True,
            flat_field=None if flat is None else flat.value,
            noise=noise,
            registration=args.registration,
            warn=exposure_lines.append,
            jpeg=all(f.jpeg for f in frames),
            measured=measured,
            names=[f.path.name for f in frames],
        )
    except ValueError as exc:  # what the frames and times cannot give (e.g. no response curve fits them)
        names = ", ".join(f.path.name for f in frames)
        raise UserError(f"{names}: cannot merge: {' '.join(str(exc).split())}") from None
    first = frames[0]
    meta = {
        "exposure_times_s": ",".join(repr(float(t)) for t in result.times_used),
        "frames": ",".join(f.path.name for f in frames),
        # the frames' own identity, else the --camera-id whose calibration was used
        "camera": " ".join(x for x in (first.make, first.model, first.serial) if x) or args.camera_id or "unknown",
        "curve": str(args.curve) if args.curve else result.curve_source,
        "weighting": result.weighting or args.weighting,
        "units": "relative radiance (inverse response / exposure time)",
    }
    if noise_source is not None:
        meta["noise_model"] = f"{noise_source} (gain {noise.gain:.4g}, read {noise.read:.4g})"
    if result.weighting != args.weighting:
        meta["weighting_requested"] = args.weighting
        meta["noise_model_misfit"] = f"{result.noise_misfit:.3g}"
    if args.trust_pixels:
        meta["exposure_source"] = "pixels"
        meta["exposure_times_metadata_s"] = ",".join(repr(float(t)) for t in times)
    if result.ghost is not None:
        meta["ghost_pixels"] = int(np.count_nonzero(result.ghost))
    if result.alignment is not None:
        meta["offsets"] = json.dumps(result.alignment.offsets)
        meta["reference_frame"] = frames[result.alignment.reference].path.name
    if result.registration is not None:
        reg = result.registration
        meta["registration"] = reg.model
        meta["registration_warps"] = json.dumps([np.round(m, 6).tolist() for m in reg.warps])
        for k, ok in enumerate(reg.refined):
            if not ok:
                log.warning("%s: registration refinement failed, kept the MTB offset", frames[k].path.name)
    radiance, exr_attributes = result.radiance, None
    if flat is not None:
        meta["flat_field"] = f"store#{flat.id} ({flat.value.describe()})"
    if absolute is not None:
        from calib.absolute import REC709_CHROMATICITIES, UNITS_CD_M2, to_luminance_units

        check_provenance(absolute, meta["curve"], flat is not None)
        radiance = to_luminance_units(result.radiance, absolute.value)
        meta["units"] = f"{UNITS_CD_M2} (linear sRGB/Rec.709 primaries; luminance Y = 0.2126R + 0.7152G + 0.0722B)"
        meta["absolute_scale"] = f"{absolute.value.factor!r} (store#{absolute.id})"
        exr_attributes = {"whiteLuminance": 1.0, "chromaticities": REC709_CHROMATICITIES}
    # both files are encoded under temporary names first and renamed together: a failure leaves neither
    staged: list[tuple[str, Path]] = []
    try:
        staged.append((stage_radiance(out, radiance, meta, float32=args.float32, exr_attributes=exr_attributes),
                       out))
        if preview_path is not None and result.preview is not None:
            staged.append((stage_preview(preview_path, result.preview), preview_path))
    except BaseException:
        discard_staged(staged)
        raise
    commit_staged(staged)
    n_clip = int(np.count_nonzero(result.clipped))
    print(f"wrote {out} ({result.radiance.shape[1]}×{result.radiance.shape[0]}, curve: {meta['curve']}, "
          f"{n_clip} pixel(s) clipped in every frame)")
    if result.weighting != args.weighting:  # the method changed: one line says what was used and why
        from merge_cl.noise import MAX_NOISE_MISFIT

        print(f"  note: merged with {result.weighting} (hat × Δt) weights instead of {args.weighting}: the frames' "
              f"noise does not follow the sensor model (median misfit {result.noise_misfit:.2f} > "
              f"{MAX_NOISE_MISFIT:.2f}; JPEG or film processing)")
    if result.exposure_check is None:
        for line in exposure_lines:  # the check could not run (e.g. "exposure check skipped: ...")
            print(f"  warning: {line}")
    else:
        for line in result.exposure_check.messages([f.path.name for f in frames]):
            print(f"  warning: {line}" + ("" if args.trust_pixels else " (use --trust-pixels to merge with it)"))
        for line in result.exposure_check.unverified_messages([f.path.name for f in frames]):
            print(f"  note: {line}")
    if result.ghost is not None:
        print(f"  ghost removal: {int(np.count_nonzero(result.ghost))} pixel(s) filled from single frames")
    if result.alignment is not None:
        for f, (dx, dy), c in zip(frames, result.alignment.offsets, result.alignment.confidence):
            print(f"  {f.path.name}: dx={dx:+d} dy={dy:+d} confidence={c:.3f}")
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("merge", help="merge bracket frames into a radiance map")
    m.add_argument("frames", nargs="+", metavar="FRAME", help="8/16-bit PNG, TIFF or JPEG frames")
    m.add_argument("--times", nargs="+", metavar="T", help="exposure times in seconds (1/60 allowed); default: EXIF")
    m.add_argument("--curve", metavar="FILE", help="inverse response (JSON from hdrcap curves export, .csv code,r,g,b "
                                                   "or .npy); default: stored, else recovered from the frames")
    m.add_argument("--camera-id", metavar="NAME", help="use this camera's current stored curve (MAKE/MODEL/SERIAL or a name)")
    m.add_argument("--store", metavar="PATH", help="calibration store (default $HDRCAP_STORE, else the user data dir)")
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
                   help="cd/m2: scale by the camera's stored absolute calibration (hdrcap calibrate-absolute)")
    m.add_argument("--flat-field", action="store_true",
                   help="divide by the camera's stored vignetting model (hdrcap calibrate-flat)")
    m.add_argument("--lens", metavar="L", help="--flat-field/--units: stored record for this lens")
    m.add_argument("--aperture", type=float, metavar="F", help="--flat-field/--units: stored record for this f-number")
    m.add_argument("--iso", type=float, metavar="ISO", help="--units: stored absolute scale for this ISO")
    m.add_argument("--preview", metavar="JPG", help="also write a tone-mapped preview (.jpg, .jpeg or .png)")
    m.add_argument("-o", "--output", required=True, metavar="OUT", help="output .exr, .hdr or .pfm")
    m.set_defaults(func=run)
