"""`hdrcap merge`: bracket files to a radiance map."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from ..errors import EXIT_OK, UserError
from ..phases import mark
from .options import (add_merge_options, camera_key, frame_times, frames_camera_key, parse_times, read_curve_option,
                      settings_from, store_path)

log = logging.getLogger("hdrcap.merge")


def _check_args(args: argparse.Namespace) -> None:
    """The option combinations ``hdrcap merge`` refuses before reading anything."""
    if args.reference is not None and args.no_align:
        raise UserError(f"--reference {args.reference} picks the alignment's reference frame: drop --no-align "
                        "(without alignment every frame stays where it is)")
    unused = [f"--{name}" for name in ("lens", "aperture", "iso") if getattr(args, name, None) is not None]
    if unused and not args.flat_field and args.units != "cd/m2":
        raise UserError(f"{' '.join(unused)} only choose the stored flat field or absolute scale: add --flat-field "
                        "or --units cd/m2, or drop them")
    if args.registration != "mtb" and args.no_align:
        raise UserError(f"--registration {args.registration} refines the alignment: drop --no-align")


def _calibration(args: argparse.Namespace, frames, curve_given: bool):
    """The camera's stored records this merge uses (:func:`calib.camera_calibration.load_calibration`):
    the curve unless ``--curve`` gave one, the noise model for noise weighting, the flat field and
    absolute scale when asked for; UserError naming the option whose record is missing."""
    from calib.camera_calibration import CameraCalibration, load_calibration

    flat, absolute = bool(args.flat_field), args.units == "cd/m2"
    key = frames_camera_key(args, frames)
    if key is None:
        if flat or absolute:
            camera_key(args, frames, "--flat-field" if flat else "--units cd/m2")
        return CameraCalibration()
    path = store_path(args)
    settings = settings_from(args)
    iso = settings_from(args, iso=True).get("iso")
    cal = load_calibration(path, key, settings, iso=iso, curve=not curve_given, noise=args.weighting == "noise",
                           flat_field=flat, absolute=absolute)
    require_records(args, cal, key, path, curve_given)
    if flat:
        h, w = frames[0].pixels.shape[:2]
        try:
            cal.check_size(w, h)
        except ValueError as exc:
            raise UserError(f"--flat-field: {str(exc).replace('this bracket', frames[0].path.name)}") from None
    return cal


def require_records(args: argparse.Namespace, cal, key, path: Path, curve_given: bool) -> None:
    """UserError naming the option (``--flat-field``, ``--units cd/m2``, ``--camera-id``) whose record
    :func:`calib.camera_calibration.load_calibration` did not find in the store at ``path``."""
    flat, absolute = bool(args.flat_field), args.units == "cd/m2"
    settings = settings_from(args)
    iso = settings_from(args, iso=True).get("iso")
    scale_settings = {**settings, "iso": iso} if iso else settings
    for option, on, rec, what, which, tool in (
            ("--flat-field", flat, cal.flat_field, "vignetting model", settings, "calibrate-flat"),
            ("--units cd/m2", absolute, cal.absolute, "absolute scale", scale_settings, "calibrate-absolute"),
            (f"--camera-id {args.camera_id}", bool(args.camera_id) and not curve_given, cal.curve, "curve", None, None)):
        if on and rec is None:
            hint = f" (run hdrcap {tool})" if tool else ""
            if not path.is_file():
                raise UserError(f"{option}: calibration store {path} does not exist{hint}")
            raise UserError(f"{option}: no {what} stored for {key}{f' with {which}' if which else ''} in {path}{hint}")


def _print_report(args: argparse.Namespace, out: Path, frames, result, curve: str, exposure_lines: list[str]) -> None:
    n_clip = int(np.count_nonzero(result.clipped))
    print(f"wrote {out} ({result.radiance.shape[1]}×{result.radiance.shape[0]}, curve: {curve}, "
          f"{n_clip} pixel(s) clipped in every frame)")
    names = [f.path.name for f in frames]
    if result.weighting != result.weighting_requested:  # the method changed: one line says what was used and why
        from merge_cl.noise import MAX_NOISE_MISFIT

        print(f"  note: merged with {result.weighting} (hat × Δt) weights instead of {result.weighting_requested}: "
              f"the frames' noise does not follow the sensor model (median misfit {result.noise_misfit:.2f} > "
              f"{MAX_NOISE_MISFIT:.2f}; JPEG or film processing)")
    if result.exposure_check is None:
        for line in exposure_lines:  # the check could not run (e.g. "exposure check skipped: ...")
            print(f"  warning: {line}")
    else:
        pixels = result.exposure_source == "pixels"
        for line in result.exposure_check.messages(names):
            print(f"  warning: {line}" + ("" if pixels else " (use --trust-pixels to merge with it)"))
        for line in result.exposure_check.unverified_messages(names):
            print(f"  note: {line}")
    if result.processing is not None and result.processing.detected:
        print(f"  note: the frames do not follow one global response and fixed exposure ratios (a phone's "
              f"per-frame processing, or frames the alignment did not register): {result.processing.describe(names)}; "
              f"merged with the {'pixels' if result.exposure_source == 'pixels' else 'metadata'}' exposure ratios")
    if result.registration_fallback is not None:
        print(f"  warning: {result.registration_fallback}")
    if result.ghost is not None:
        print(f"  ghost removal: {int(np.count_nonzero(result.ghost))} pixel(s) filled from single frames")
    if result.alignment is not None and result.offsets is not None:
        ref = result.alignment.offsets[result.reference]
        for f, (dx, dy), mtb, c in zip(frames, result.offsets, result.alignment.offsets, result.alignment.confidence):
            moved = (dx, dy) != (mtb[0] - ref[0], mtb[1] - ref[1])
            print(f"  {f.path.name}: dx={dx:+d} dy={dy:+d} confidence={c:.3f}"
                  + (f" (moved by the radiance check from MTB's {mtb[0] - ref[0]:+d},{mtb[1] - ref[1]:+d})" if moved else ""))


def _log_result(frames, result, curve: str) -> None:
    """The merge's notes for the log: failed registration fits, provenance."""
    if result.registration is not None:
        for k, ok in enumerate(result.registration.refined):
            if not ok:
                log.warning("%s: registration refinement failed, kept the MTB offset", frames[k].path.name)
    for line in result.calibration.provenance_warnings(curve):
        log.warning("%s", line)


def _prepare_alignment() -> None:
    """:func:`merge_cl.align.prepare`, errors left to the alignment itself (which reports them on the
    command's thread: no OpenCL device, a failed build)."""
    from merge_cl.align import prepare

    try:
        prepare()
    except Exception:  # noqa: BLE001 - raised again, and reported, where the alignment runs
        pass


def _write(args: argparse.Namespace, out: Path, preview_path: Path | None, result, meta, standard) -> None:
    """Both files encoded under temporary names first and renamed together: a failure leaves neither."""
    from ..outputs import stage_preview
    from ..radiance_io import commit_staged, discard_staged, stage_radiance

    staged: list[tuple[str, Path]] = []
    try:
        staged.append((stage_radiance(out, result.radiance, meta, float32=args.float32, exr_attributes=standard),
                       out))
        mark(f"encode {out.suffix.lower()}")
        if preview_path is not None and result.preview is not None:
            staged.append((stage_preview(preview_path, result.preview), preview_path))
            mark("encode preview")
    except BaseException:
        discard_staged(staged)
        raise
    commit_staged(staged)
    mark("commit")


def run(args: argparse.Namespace) -> int:
    from ..frames import check_times, start_reading
    from ..orientation import ORIENTATION_NAMES
    from ..outputs import PREVIEW_FORMATS, check_outputs
    from ..radiance_io import FORMATS

    inputs = [("frame", f) for f in args.frames] + [("--curve", args.curve)]
    out, preview_path = check_outputs(
        [("-o", args.output, FORMATS), ("--preview", args.preview, PREVIEW_FORMATS)], inputs, store_path(args))
    if args.units == "cd/m2" and out.suffix.lower() != ".exr":
        raise UserError(f"{out}: --units cd/m2 needs an .exr output (only OpenEXR carries the units attributes)")
    _check_args(args)
    parsed_times = parse_times(args.times)
    given = read_curve_option(args.curve) if args.curve else None
    inv, measured = (given.inverse, given.measured) if given is not None else (None, None)
    reading = start_reading(args.frames)
    # while the frames decode on their threads: the merge's modules (pyopencl, the kernels' modules, the
    # store's) and, unless --no-align, the OpenCL runtime and the alignment's programs
    from ..pipeline import process_bracket

    if not args.no_align:
        _prepare_alignment()
    mark("imports and OpenCL start")
    frames = reading()
    mark("decode")
    times = check_times(frame_times(frames, parsed_times), [f.path.name for f in frames],
                        source="--times" if parsed_times is not None else "EXIF")
    if args.reference is not None and not 0 <= args.reference < len(frames):
        raise UserError(f"--reference {args.reference}: must be between 0 and {len(frames) - 1}")
    calibration = _calibration(args, frames, inv is not None)
    mark("calibration store")
    exposure_lines: list[str] = []  # the check's lines: printed below, by file name, once
    try:
        result = process_bracket(
            [f.pixels for f in frames], times, inverse_response=inv, align=not args.no_align,
            reference=args.reference, weighting=args.weighting, preview=preview_path is not None,
            deghost=args.deghost, exposure_source="pixels" if args.trust_pixels else "metadata", verify=True,
            registration=args.registration, warn=exposure_lines.append, jpeg=all(f.jpeg for f in frames),
            calibration=calibration, measured=measured, names=[f.path.name for f in frames])
    except ValueError as exc:  # what the frames and times cannot give (e.g. no response curve fits them)
        names = ", ".join(f.path.name for f in frames)
        raise UserError(f"{names}: cannot merge: {' '.join(str(exc).split())}") from None
    first = frames[0]
    # the frames' own identity, else the --camera-id whose calibration was used
    camera = " ".join(x for x in (first.make, first.model, first.serial) if x) or args.camera_id or "unknown"
    curve = str(args.curve) if args.curve else None
    meta, standard = result.attributes(camera, curve, frames=[f.path.name for f in frames])
    meta["exif_orientation"] = f"{first.orientation} ({ORIENTATION_NAMES[first.orientation]}), applied on read"
    _log_result(frames, result, meta["curve"])
    _write(args, out, preview_path, result, meta, standard)
    _print_report(args, out, frames, result, meta["curve"], exposure_lines)
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("merge", help="merge bracket frames into a radiance map")
    m.add_argument("frames", nargs="+", metavar="FRAME", help="8/16-bit PNG, TIFF or JPEG frames")
    m.add_argument("--times", nargs="+", metavar="T", help="exposure times in seconds (1/60 allowed); default: EXIF")
    m.add_argument("--curve", metavar="FILE", help="inverse response (JSON from hdrcap curves export, .csv code,r,g,b "
                                                   "or .npy); default: stored, else recovered from the frames")
    m.add_argument("--camera-id", metavar="NAME", help="use this camera's current stored curve (MAKE/MODEL/SERIAL or a name)")
    m.add_argument("--store", metavar="PATH", help="calibration store (default $HDRCAP_STORE, else the user data dir)")
    add_merge_options(m, "the camera's")
    m.add_argument("--preview", metavar="JPG", help="also write a tone-mapped preview (.jpg, .jpeg or .png)")
    m.add_argument("-o", "--output", required=True, metavar="OUT", help="output .exr, .hdr or .pfm")
    m.set_defaults(func=run)
