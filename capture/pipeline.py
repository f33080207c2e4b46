"""One bracket from pixels to a radiance map: align → (self-calibrate) → merge → preview.

The glue that ``hdrcap merge`` and the daemon share. Pure in the sense that it
takes arrays and returns arrays; writing files is the caller's business.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from calib.curve import ResponseCurve
from calib.vignetting import VignettingModel, correct_vignetting
from merge_cl.align import AlignResult, align_mtb
from merge_cl.exposure import ExposureCheck, verify_exposures
from merge_cl.merge import DEFAULT_WEIGHTING, MergeResult, merge_debevec
from merge_cl.noise import NoiseModel
from merge_cl.registration import Registration, refine_registration, warp_coverage, warp_frames
from merge_cl.tonemap import OPERATORS as TONEMAP_OPERATORS
from merge_cl.tonemap import tonemap

log = logging.getLogger("hdrcap.pipeline")

#: Where the merge takes exposure times from (``exposure_source``).
EXPOSURE_SOURCES = ("metadata", "pixels")


@dataclass(frozen=True)
class BracketResult:
    radiance: np.ndarray  # H×W×3 float32, reference frame's coordinates
    clipped: np.ndarray  # H×W uint8 flags (see merge_cl.merge)
    alignment: AlignResult | None
    inverse_response: np.ndarray  # 3×256 used for the merge
    curve_source: str  # "given" | "recovered" | "linear"
    preview: np.ndarray | None  # H×W×3 uint8 sRGB
    merge_kernel_s: float
    ghost: np.ndarray | None = None  # H×W bool ghost mask (deghost=True)
    exposure_check: ExposureCheck | None = None  # metadata vs pixels (verify / exposure_source="pixels")
    times_used: np.ndarray | None = None  # exposure times the merge used
    registration: Registration | None = None  # sub-pixel / rotation refinement of the alignment, if asked for
    weighting: str | None = None  # the merge's weighting (noise falls back to hat_dt, see merge_cl.merge)
    noise_misfit: float | None = None  # median misfit of the bracket's fitted noise model, if one was fitted


def linear_inverse_response() -> np.ndarray:
    """Inverse response of a linear 16-bit sensor on the 0..255 code scale (v / 257).

    Node 0 is half a 16-bit DN (kept positive for the log domain), so the
    interpolated table is proportional to v down to 1 DN: 12/14-bit raw in
    uint16 keeps its dark end (a floor of half an 8-bit code flattened every
    value below 128 DN).
    """
    z = np.arange(256, dtype=np.float64)
    return np.tile(np.maximum(z, 0.5 / 257.0) / 255.0, (3, 1))


def to_8bit_for_alignment(frame: np.ndarray, bits: int | None = None) -> np.ndarray:
    """8-bit grey levels for MTB from an 8- or 16-bit frame.

    16-bit frames hold linear data of some bit depth (12/14-bit raw in uint16,
    or developed RAW scaled to 16 bits): ``bits`` is that depth — pass the
    bracket's (:func:`bracket_bit_depth`) so every frame is scaled alike; by
    default the frame's own largest value decides. The values go through a
    square root before 8-bit quantisation,
    so dark levels are not all crushed into a few codes. MTB thresholds at
    percentiles, so this monotone mapping changes nothing but how finely the
    levels (and the ±4-level exclusion band) resolve the signal.
    """
    if frame.dtype == np.uint8:
        return frame
    return _sqrt_lut(bracket_bit_depth([frame]) if bits is None else bits)[frame]


def frames_for_alignment(frames: Sequence[np.ndarray]) -> list[np.ndarray]:
    """:func:`to_8bit_for_alignment` of a bracket, all frames at the bracket's bit depth (16-bit frames
    mapped on a thread per core: numpy's table lookup, 0.13 s per 12 MP frame, releases the GIL)."""
    if frames[0].dtype != np.uint16:
        return [to_8bit_for_alignment(f) for f in frames]
    bits = bracket_bit_depth(frames)
    with ThreadPoolExecutor(max_workers=max(1, min(len(frames), os.cpu_count() or 1))) as pool:
        return list(pool.map(lambda f: to_8bit_for_alignment(f, bits), frames))


def bracket_bit_depth(frames: Sequence[np.ndarray]) -> int:
    """Bit depth of linear 16-bit data, from the largest value in the bracket (at least 8)."""
    return max(8, max(int(f.max()) for f in frames).bit_length())


_SQRT_LUTS: dict[int, np.ndarray] = {}


def _sqrt_lut(bits: int) -> np.ndarray:
    lut = _SQRT_LUTS.get(bits)
    if lut is None:
        v = np.arange(1 << 16, dtype=np.float64) / ((1 << bits) - 1)
        lut = _SQRT_LUTS[bits] = np.round(255.0 * np.sqrt(np.minimum(v, 1.0))).astype(np.uint8)
    return lut


def check_options(exposure_source: str, tonemap_operator: str | None = None) -> None:
    """Validate ``exposure_source`` and (unless None) the preview's ``tonemap_operator``; ValueError names it."""
    if exposure_source not in EXPOSURE_SOURCES:
        raise ValueError(f"exposure_source {exposure_source!r}: use 'metadata' or 'pixels'")
    if tonemap_operator is not None and tonemap_operator not in TONEMAP_OPERATORS:
        raise ValueError(f"tonemap_operator {tonemap_operator!r}: unknown (use {', '.join(TONEMAP_OPERATORS)})")


def align_frames(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    align: bool = True,
    reference: int | None = None,
    names: Sequence[str] | None = None,
) -> tuple[AlignResult | None, list[tuple[int, int]] | None, int]:
    """Stage 1: MTB alignment (Ward 2003, :func:`merge_cl.align.align_mtb`).

    Returns ``(alignment, offsets, reference)`` with the offsets made relative
    to the reference frame, so the merge's output is in its coordinates;
    ``align=False`` gives no offsets and the middle exposure (or ``reference``). ``names`` name the
    frames in the alignment's warnings (file names, frame ids).
    """
    if not align:
        ref = reference if reference is not None else int(np.argsort(times)[len(times) // 2])
        return None, None, ref
    alignment = align_mtb(frames_for_alignment(frames), reference=reference, times=times, names=names)
    ref = alignment.reference
    rx, ry = alignment.offsets[ref]
    offsets = [(int(dx - rx), int(dy - ry)) for dx, dy in alignment.offsets]
    return alignment, offsets, ref


def recover_response(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    jpeg: bool = False,
    offsets: Sequence[tuple[int, int]] | None = None,
) -> np.ndarray:
    """The inverse response of :func:`recover_curve` (3×256)."""
    return recover_curve(frames, times, jpeg, offsets).inverse


def recover_curve(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    jpeg: bool = False,
    offsets: Sequence[tuple[int, int]] | None = None,
) -> ResponseCurve:
    """A bracket's own response curve (Debevec & Malik 1997): for JPEG frames from the histograms of each
    exposure pair without the clipped areas' surroundings, on the frames as ``offsets`` register them
    (:func:`calib.sampling.sample_pairs`), else from the whole bracket's histograms (correspondence-free).

    Where the pairs leave too few samples (a small frame whose clipped surroundings cover most of it:
    a 96×72 two-frame JPEG bracket kept 201 tuples for 255 unknowns) the whole bracket's histograms are
    used instead, logged once per call; their own refusal, if any, is what is raised."""
    from calib.debevec import calibrate_debevec  # on use: scipy's solvers take ~0.5 s to import

    if jpeg:
        try:
            return calibrate_debevec(list(frames), times, sampling="pairs", offsets=offsets)
        except ValueError as exc:
            log.info("JPEG frames: the per-pair samples do not determine the curve (%s); "
                     "using the whole bracket's histograms", " ".join(str(exc).split()))
    return calibrate_debevec(list(frames), times)


def resolve_exposures(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    inv: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None,
    exposure_source: str = "metadata",
    verify: bool = False,
    recalibrate: bool = False,
    warn: Callable[[str], None] | None = None,
    jpeg: bool = False,
    names: Sequence[str] | None = None,
) -> tuple[ExposureCheck | None, np.ndarray, np.ndarray]:
    """Stage 2: the exposure times the merge uses (``merge_cl.exposure``, Debevec & Malik eq. 2 turned around).

    ``verify`` checks the metadata against the pixels (flagged frames are
    logged as warnings, frames it cannot tie to the others at INFO; a bracket
    too flat to measure is skipped with a warning); ``exposure_source="pixels"`` merges with the estimated times
    (an unmeasurable bracket then raises ValueError) and, with
    ``recalibrate`` (a curve recovered from this very bracket), re-solves the
    curve with them. ``warn`` receives each warning line (default: this
    module's logger); ``names`` name the frames in them. Returns ``(check, times, inverse_response)``.
    """
    warn = warn or log.warning
    check = None
    if verify or exposure_source == "pixels":
        try:
            check = verify_exposures(frames, times, inv, offsets)
        except ValueError as exc:
            if exposure_source == "pixels":
                raise
            warn(f"exposure check skipped: {exc}")
    if check is not None:
        for msg in check.messages(names):
            warn(msg)
        for msg in check.unverified_messages(names):  # what the pixels cannot tell: information, not a warning
            log.info(msg)
        if exposure_source == "pixels":
            times = check.times_pixels
            if recalibrate:
                inv = recover_response(frames, times, jpeg, offsets)
                times = verify_exposures(frames, times, inv, offsets).times_pixels
    return check, times, inv


def process_bracket(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray | None = None,
    align: bool = True,
    reference: int | None = None,
    weighting: str = DEFAULT_WEIGHTING,
    preview: bool = True,
    tonemap_operator: str = "reinhard",
    deghost: bool = False,
    exposure_source: str = "metadata",
    verify: bool = False,
    flat_field: VignettingModel | None = None,
    noise: NoiseModel | None = None,
    registration: str = "mtb",
    warn: Callable[[str], None] | None = None,
    jpeg: bool = False,
    measured: np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> BracketResult:
    """Align, merge and tone-map one bracket.

    ``inverse_response=None`` recovers the response from the bracket itself
    with Debevec & Malik's solver (8-bit frames) or assumes a linear sensor
    (16-bit frames, e.g. developed RAW). ``tonemap_operator`` names the
    preview's operator (``merge_cl.tonemap.OPERATORS``, default Reinhard global).
    ``deghost`` removes ghosts (``merge_cl.ghost``). ``verify`` checks the
    exposure times against the pixels (``merge_cl.exposure``; flagged frames
    are logged); ``exposure_source="pixels"`` also merges with the estimated
    times (a recovered curve is then recalibrated with them). ``flat_field``
    (optional) divides the merged map by a vignetting model's gain
    (:func:`calib.vignetting.correct_vignetting`; the reference frame's sensor
    grid, so the small shifts of the other frames are ignored).
    ``registration`` other than ``"mtb"`` refines the MTB offsets into that
    motion model (:mod:`merge_cl.registration`: ``translation``, ``euclidean``,
    ``affine``, ``homography``; 8-bit frames) and merges the frames resampled
    onto the reference grid. ``warn`` receives the exposure check's warning lines (default: this
    module's logger; see :func:`resolve_exposures`). ``jpeg``: the frames were JPEG files, so a
    recovered response samples them per exposure pair (:func:`recover_response`). ``measured``: the
    given curve's measured code range (:attr:`calib.curve.ResponseCurve.measured`; a recovered curve
    brings its own): codes outside it are merged like clipped codes. ``names``: what warnings call
    the frames (file names).
    """
    check_options(exposure_source, tonemap_operator if preview else None)
    times = np.asarray(times_s, dtype=np.float64)
    alignment, offsets, ref = align_frames(frames, times, align, reference, names)
    if inverse_response is not None:
        inv, source = np.asarray(inverse_response, dtype=np.float64), "given"
    elif frames[0].dtype == np.uint8:
        curve = recover_curve(frames, times, jpeg, offsets)
        inv, source, measured = curve.inverse, "recovered", curve.measured
    else:
        inv, source, measured = linear_inverse_response(), "linear", None
    check, times, inv = resolve_exposures(frames, times, inv, offsets, exposure_source, verify,
                                          recalibrate=source == "recovered", warn=warn, jpeg=jpeg, names=names)
    reg, coverage = None, None
    if registration != "mtb":
        if not align:
            raise ValueError(f"registration {registration!r} refines the alignment: it needs align=True")
        reg = refine_registration(frames, times, inv, offsets, ref, registration)
        coverage = warp_coverage(frames[0].shape[:2], reg)
        frames, offsets = warp_frames(frames, reg), None
    result: MergeResult = merge_debevec(frames, times, inv, offsets, weighting=weighting, deghost=deghost, noise=noise,
                                        coverage=coverage, measured=measured)
    radiance = result.radiance if flat_field is None else correct_vignetting(result.radiance, flat_field)
    shown = tonemap(radiance, tonemap_operator) if preview else None
    return BracketResult(
        radiance=radiance,
        clipped=result.clipped,
        alignment=alignment,
        inverse_response=inv,
        curve_source=source,
        preview=shown,
        merge_kernel_s=result.kernel_s,
        ghost=result.ghost,
        exposure_check=check,
        times_used=times,
        registration=reg,
        weighting=result.weighting,
        noise_misfit=result.noise_misfit,
    )
