"""The one bracket path: align → (self-calibrate) → align check → verify exposures → merge → corrections → preview.

:func:`process_bracket` is the sequence ``hdrcap merge`` and the daemon share (docs/design.md);
:class:`RunState` is what a run keeps between brackets. Pure in the sense that it takes arrays and
returns arrays; writing files is the caller's business (:meth:`BracketResult.attributes` gives the
file's attributes, docs/file-schema.md).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from calib.camera_calibration import CameraCalibration
from calib.curve import ResponseCurve
from calib.vignetting import VignettingModel, correct_vignetting
from merge_cl.align import AlignResult, align_mtb, release_workspaces
from merge_cl.exposure import ExposureCheck, verify_exposures
from merge_cl.processing import ProcessingCheck, check_processing
from merge_cl.merge import DEFAULT_WEIGHTING, MergeResult, merge_debevec
from merge_cl.noise import NoiseModel
from merge_cl.registration import Registration, refine_registration, warp_coverage, warp_frames
from merge_cl.tonemap import OPERATORS as TONEMAP_OPERATORS
from merge_cl.tonemap import tonemap
from merge_cl.translation import TranslationCheck, check_translations, link_msd

from .cores import thread_count
from .file_schema import bracket_attributes
from .phases import mark

log = logging.getLogger("hdrcap.pipeline")

#: Where the merge takes exposure times from (``exposure_source``).
EXPOSURE_SOURCES = ("metadata", "pixels")
#: Most curve solves :func:`check_offsets` repeats on moved offsets before it keeps what it has.
CHECK_ROUNDS = 4
#: Share of the first start's link disagreement under which :func:`check_offsets` takes the second start's
#: result (the offsets checked through the whole bracket's curve).
CHECK_START_MARGIN = 0.5


#: What :func:`align_frames` returns: ``(alignment, offsets relative to the reference, reference)``.
Aligned = tuple[AlignResult | None, list[tuple[int, int]] | None, int]


@dataclass(frozen=True)
class BracketResult:
    """One merged bracket: the radiance map and everything its file's attributes record (:meth:`attributes`)."""

    radiance: np.ndarray  # H×W×3 float32, reference frame's coordinates (corrected, when a calibration has corrections)
    clipped: np.ndarray  # H×W uint8 flags (see merge_cl.merge)
    alignment: AlignResult | None
    inverse_response: np.ndarray  # 3×256 used for the merge
    curve_source: str  # "given" | "store" | "recovered" | "linear"
    preview: np.ndarray | None  # H×W×3 uint8 sRGB
    merge_kernel_s: float
    ghost: np.ndarray | None = None  # H×W bool ghost mask (deghost=True)
    exposure_check: ExposureCheck | None = None  # metadata vs pixels (verify / exposure_source="pixels")
    exposure_times_s: np.ndarray | None = None  # exposure times the merge used
    registration: Registration | None = None  # sub-pixel / rotation refinement of the alignment, if asked for
    weighting: str | None = None  # the merge's weighting (noise falls back to hat_dt, see merge_cl.merge)
    noise_misfit: float | None = None  # median misfit of the bracket's fitted noise model, if one was fitted
    exposure_times_metadata_s: np.ndarray | None = None  # the times the frames' metadata gave
    exposure_source: str = "metadata"
    offsets: list[tuple[int, int]] | None = None  # offsets relative to the reference, MTB's as the radiance check left them (None: not aligned)
    reference: int = 0
    weighting_requested: str | None = None
    registration_fallback: str | None = None  # why a requested registration was not done (linear frames)
    relative_subsample: np.ndarray | None = None  # strided copy of the map before the corrections (keep_relative)
    calibration: CameraCalibration | None = None  # the stored records the merge used
    processing: ProcessingCheck | None = None  # one global response and fixed ratios? (verify)

    @property
    def times_used(self) -> np.ndarray | None:
        """The exposure times the merge used (:attr:`exposure_times_s`)."""
        return self.exposure_times_s

    def attributes(self, camera: str, curve: str | None = None, frames: Sequence[str] | None = None,
                   captured_at: str | None = None, exposure_times_nominal_s: Sequence[float] | None = None,
                   exposure_times_metadata_source: Sequence[str] | None = None,
                   ) -> tuple[dict[str, str], dict[str, object] | None]:
        """The file's attributes: (``hdrcap:`` attributes, OpenEXR standard attributes), docs/file-schema.md.

        ``camera``: who took it; ``curve``: the curve's provenance (default: the stored curve's
        ``store:PATH#ID``, else :attr:`curve_source`); ``frames``: the input files' names;
        ``captured_at``: ISO 8601 UTC; ``exposure_times_nominal_s``: the camera's nominal shutter speeds.
        """
        return bracket_attributes(self, camera, curve, frames, captured_at, exposure_times_nominal_s,
                                  exposure_times_metadata_source)


@dataclass
class RunState:
    """What a run keeps between brackets, so that every map of a run is on one radiometric scale.

    ``inverse_response``: the curve recovered from the run's first 8-bit bracket (Debevec & Malik
    1997), reused; ``noise``: the noise model fitted on the first bracket when none is stored, and
    ``measured`` its measured code range; ``weighting`` that fit's verdict (``hat_dt`` when the frames do not follow the sensor model,
    :mod:`merge_cl.merge`); ``buffers``: the run's pool of radiance buffers (the caller acquires one
    and passes it as ``out``).
    """

    inverse_response: np.ndarray | None = None
    noise: NoiseModel | None = None
    weighting: str | None = None
    buffers: object | None = None
    measured: np.ndarray | None = None  # the recovered curve's measured code range (calib.curve)


def subsample(a: np.ndarray, max_pixels: int) -> np.ndarray:
    """A strided copy of ``a`` (H×W[×C]) with at most about ``max_pixels`` pixels."""
    step = max(1, int(np.ceil(np.sqrt(a.shape[0] * a.shape[1] / max_pixels))))
    return np.ascontiguousarray(a[::step, ::step])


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
    with ThreadPoolExecutor(max_workers=max(1, min(len(frames), thread_count()))) as pool:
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


def check_offsets(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    inv: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None,
    reference: int,
    resolve: Callable[[list[tuple[int, int]]], ResponseCurve] | None = None,
) -> tuple[list[tuple[int, int]] | None, ResponseCurve | None]:
    """Stage 1, second half: the MTB offsets checked through the curve (:mod:`merge_cl.translation`).

    Returns ``(offsets relative to the reference, re-solved curve or None)``. ``resolve``: for a curve
    recovered from this very bracket on the MTB offsets, the solve to repeat on the moved offsets (pair
    samples of misregistered frames bend the curve, and a bent curve misjudges the shifts): the curve is
    re-solved on the moved offsets and they are checked through it again, until no frame moves (at most
    :data:`CHECK_ROUNDS` solves: each round straightens the curve, which moves the shifts closer).

    A curve bent by frames MTB put far off can hold the rounds near those offsets (a gradient shifted
    along itself: a bend in the curve explains most of the shift). So with ``resolve`` the MTB offsets are
    also checked through a curve that needs no correspondence (Debevec's on the whole bracket's histograms,
    Grossberg & Nayar 2003), and where that moves frames the rounds run again from there; that result
    replaces the first only where its frames agree clearly better through its own curve
    (:func:`merge_cl.translation.link_msd`, under :data:`CHECK_START_MARGIN` of the first's): where no
    curve explains every frame (a phone's per-frame processing) the two differ by little, and the first
    start, MTB's, stays. ``offsets`` None (not aligned): unchanged."""
    if offsets is None:
        return None, None
    chk = check_translations(frames, times, inv, offsets, reference)
    if resolve is None:
        return chk.offsets, None
    first = _check_rounds(frames, times, chk, reference, resolve) if chk.any_moved else (chk.offsets, None)
    from calib.debevec import calibrate_debevec

    try:
        free = calibrate_debevec(list(frames), times).inverse
    except ValueError:  # too few samples for the whole bracket's histograms: the first start alone
        return first
    alt = check_translations(frames, times, free, offsets, reference)
    if not alt.any_moved or alt.offsets == first[0]:
        return first
    curve = resolve(alt.offsets)
    second = _check_rounds(frames, times, check_translations(frames, times, curve.inverse, alt.offsets, reference),
                           reference, resolve, curve)
    own = [link_msd(frames, times, inv if c is None else c.inverse, o) for o, c in (first, second)]
    if own[1] < CHECK_START_MARGIN * own[0]:
        log.info("alignment: the offsets checked through the whole bracket's curve explain the frames better "
                 "(%d frame(s) moved); curve re-solved", sum(alt.moved))
        return second
    return first


def _check_rounds(frames: Sequence[np.ndarray], times: np.ndarray, chk: TranslationCheck, reference: int,
                  resolve: Callable[[list[tuple[int, int]]], ResponseCurve], curve: ResponseCurve | None = None,
                  ) -> tuple[list[tuple[int, int]], ResponseCurve | None]:
    """:func:`check_offsets`'s rounds from one check ``chk`` (through ``curve``, or the caller's curve when
    None): while frames move, the curve re-solved on the moved offsets and they checked through it again."""
    if not chk.any_moved:
        return chk.offsets, curve
    log.info("alignment: %d frame(s) moved from their MTB offsets by the radiance check; curve re-solved",
             sum(chk.moved))
    moved = chk.offsets
    for _ in range(CHECK_ROUNDS):
        curve = resolve(moved)
        chk = check_translations(frames, times, curve.inverse, moved, reference)
        if not chk.any_moved:
            break
        moved = chk.offsets
    return moved, curve


def _checked_offsets(frames: Sequence[np.ndarray], times: np.ndarray, inv: np.ndarray, measured: np.ndarray | None,
                     offsets: list[tuple[int, int]] | None, ref: int, fresh: bool, jpeg: bool, state: RunState | None,
                     ) -> tuple[list[tuple[int, int]] | None, np.ndarray, np.ndarray | None]:
    """:func:`check_offsets` inside :func:`process_bracket`: ``(offsets, curve, measured range)``, the curve
    re-solved when it was recovered from this bracket (``fresh``) and frames moved (kept in ``state``)."""
    offsets, again = check_offsets(frames, times, inv, offsets, ref,
                                   (lambda o: recover_curve(frames, times, jpeg, o)) if fresh else None)
    if again is None:
        return offsets, inv, measured
    if state is not None:
        state.inverse_response, state.measured = again.inverse, again.measured
    return offsets, again.inverse, again.measured


def recover_response(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    jpeg: bool = False,
    offsets: Sequence[tuple[int, int]] | None = None,
) -> np.ndarray:
    """The inverse response (3×256) of :func:`recover_curve`."""
    return recover_curve(frames, times, jpeg, offsets).inverse


def recover_curve(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    jpeg: bool = False,
    offsets: Sequence[tuple[int, int]] | None = None,
) -> ResponseCurve:
    """A bracket's own response curve (Debevec & Malik 1997) from the histograms of each exposure pair
    without the clipped areas' surroundings, on the frames as ``offsets`` register them
    (:func:`calib.sampling.sample_pairs`, :func:`calib.sampling.default_sampling`). Lossless frames without ``offsets``  (not aligned: their
    registration is unknown) take the whole bracket's histograms alone, which need no correspondence;
    JPEG frames without ``offsets`` are taken as registered (a tripod).

    Where the pairs leave too few samples (a small frame whose clipped surroundings cover most of it:
    a 96×72 two-frame JPEG bracket kept 201 tuples for 255 unknowns) they are taken again with narrower
    surroundings (:func:`calib.sampling.narrowing_clip_radius`), and where those too leave too few, the whole
    bracket's histograms are used instead, logged once per call; their own refusal, if any, is what is raised."""
    from calib.debevec import calibrate_debevec  # on use: scipy's solvers take ~0.5 s to import
    from calib.sampling import default_sampling, narrowing_clip_radius

    sampling = default_sampling(jpeg) if jpeg or offsets is not None else "bracket"
    if sampling == "bracket":
        return calibrate_debevec(list(frames), times)
    try:
        return narrowing_clip_radius(lambda r: calibrate_debevec(list(frames), times, sampling=sampling,
                                                                 offsets=offsets, clip_radius=r))
    except ValueError as exc:
        log.info("%s frames: the per-pair samples do not determine the curve (%s); using the whole bracket's "
                 "histograms", "JPEG" if jpeg else "the", " ".join(str(exc).split()))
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
) -> tuple[ExposureCheck | None, np.ndarray, np.ndarray, ProcessingCheck | None]:
    """Stage 2: the exposure times the merge uses (``merge_cl.exposure``, Debevec & Malik eq. 2 turned around).

    ``verify`` checks the metadata against the pixels (flagged frames are
    logged as warnings, frames it cannot tie to the others at INFO; a bracket
    too flat to measure is skipped with a warning); ``exposure_source="pixels"`` merges with the estimated times
    (an unmeasurable bracket then raises ValueError). A verified bracket is also measured for
    per-frame processing (:func:`merge_cl.processing.check_processing`: does it follow one global response
    and fixed exposure ratios?). With ``recalibrate`` (a curve recovered from this very bracket) the curve
    is re-solved with the estimated times. ``warn`` receives each warning line (default: this module's
    logger); ``names`` name the frames in them. Returns ``(check, times, inverse_response, processing
    check or None)``.
    """
    warn = warn or log.warning
    check = processing = None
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
        if verify:
            processing = check_processing(frames, times, inv, offsets, check)
        if exposure_source == "pixels":
            times, inv = _pixel_times(frames, check.times_pixels, inv, offsets, recalibrate, jpeg)
    return check, times, inv, processing


def _pixel_times(frames: Sequence[np.ndarray], times_pixels: np.ndarray, inv: np.ndarray,
                 offsets: Sequence[tuple[int, int]] | None, recalibrate: bool,
                 jpeg: bool) -> tuple[np.ndarray, np.ndarray]:
    """The pixels' exposure times and the curve to merge with: with ``recalibrate``, the curve re-solved
    with those times and the times measured again through it (ValueError when no curve fits them)."""
    if not recalibrate:
        return times_pixels, inv
    inv = recover_response(frames, times_pixels, jpeg, offsets)
    return verify_exposures(frames, times_pixels, inv, offsets).times_pixels, inv


def _curve(frames: Sequence[np.ndarray], times: np.ndarray, given: np.ndarray | None, measured: np.ndarray | None,
           calibration: CameraCalibration | None, state: RunState | None, jpeg: bool,
           offsets: Sequence[tuple[int, int]] | None) -> tuple[np.ndarray, str, bool, np.ndarray | None]:
    """(inverse response, source, recovered from this very bracket, measured code range): ``given`` (with
    ``measured``), else for 8-bit frames the stored curve, the run's recovered one or one recovered now;
    16-bit frames are linear (every code measured)."""
    if given is not None:
        return np.asarray(given, dtype=np.float64), "given", False, measured
    if frames[0].dtype != np.uint8:
        return linear_inverse_response(), "linear", False, None
    if calibration is not None and calibration.curve is not None:
        return calibration.inverse_response, "store", False, calibration.curve.curve.measured
    if state is not None and state.inverse_response is not None:
        return state.inverse_response, "recovered", False, state.measured
    curve = recover_curve(frames, times, jpeg, offsets)
    if state is not None:
        state.inverse_response, state.measured = curve.inverse, curve.measured
    return curve.inverse, "recovered", True, curve.measured


def _register(frames: Sequence[np.ndarray], times: np.ndarray, inv: np.ndarray,
              offsets: list[tuple[int, int]] | None, ref: int, registration: str,
              ) -> tuple[Sequence[np.ndarray], list[tuple[int, int]] | None, Registration | None, str | None,
                         np.ndarray | None]:
    """Refine the MTB offsets into ``registration``'s motion model and resample the frames onto the
    reference (:mod:`merge_cl.registration`; 8-bit frames). Linear 16-bit frames keep their integer
    MTB offsets: returned with the reason, for the caller to warn. Last: the warped frames' coverage
    (:func:`merge_cl.registration.warp_coverage`: where a frame has no data it gets no vote)."""
    if registration == "mtb":
        return frames, offsets, None, None, None
    if offsets is None:
        raise ValueError(f"registration {registration!r} refines the alignment: it needs align=True")
    if frames[0].dtype != np.uint8:
        return frames, offsets, None, (f"registration {registration!r} needs 8-bit frames: these linear "
                                       "frames are merged with the integer MTB offsets"), None
    reg = refine_registration(frames, times, inv, offsets, ref, registration)
    return warp_frames(frames, reg), None, reg, None, warp_coverage(frames[0].shape[:2], reg)


def cut_off_range(measured: np.ndarray | None) -> np.ndarray | None:
    """The part of a curve's measured code range (:attr:`calib.curve.ResponseCurve.measured`) the merge
    enforces: codes above it are cut off like clipped codes (and guard the next frame, Debevec & Malik's
    saturation rule), codes below it keep their weight.

    Below the range the curve is the bounded extrapolation of :func:`calib.curve.bound_extrapolation` and the
    hat (or noise) weight of those codes is already small, so they count only where a pixel has nothing
    better. With no weight at all, a pixel whose samples all lie there has none left and takes the
    clipped-pixel rule (the shortest frame's code decides "bright" or "dark"), which on pixels whose codes
    disagree between frames (film dust, noise in the toe) is off by stops, and the real brackets' split
    halves show it (bench/NOTES.md)."""
    if measured is None:
        return None
    rng = np.asarray(measured, dtype=np.int64)
    return np.column_stack([np.zeros(len(rng), np.int64), rng[:, 1]])


def _merge(frames: Sequence[np.ndarray], times: np.ndarray, inv: np.ndarray,
           offsets: list[tuple[int, int]] | None, weighting: str, deghost: bool, noise: NoiseModel | None,
           calibration: CameraCalibration | None, state: RunState | None, out: np.ndarray | None,
           coverage: np.ndarray | None = None, measured: np.ndarray | None = None) -> MergeResult:
    """The radiance merge with the noise model given, stored, or the run's, recording a first fit in ``state``.

    The run's verdict on its noise model applies to noise weighting only (a later ``hat`` or
    ``hat_dt`` is merged as asked)."""
    if noise is None and calibration is not None:
        noise = calibration.noise_model
    if noise is None and state is not None:
        noise = state.noise
    if state is not None and weighting == "noise" and state.weighting:
        weighting = state.weighting
    result = merge_debevec(frames, times, inv, offsets, weighting=weighting, out=out, deghost=deghost, noise=noise,
                           coverage=coverage, measured=cut_off_range(measured))
    if state is not None and noise is None and weighting == "noise":
        state.noise, state.weighting = result.noise, result.weighting
    return result


def _finish(radiance: np.ndarray, calibration: CameraCalibration | None, flat_field: VignettingModel | None,
            keep_relative: int | None, tonemap_operator: str | None
            ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The merged map's corrections and preview: ``(radiance, relative subsample, preview)``.

    The subsample (at most ``keep_relative`` pixels) is copied before the calibration's flat field and
    absolute scale (in place) or ``flat_field``; the preview, tone mapped with ``tonemap_operator``, is
    None when that is None."""
    relative = None if keep_relative is None else np.array(subsample(radiance, keep_relative), copy=True)
    if calibration is not None and calibration.has_corrections:
        calibration.apply_corrections(radiance)
    if flat_field is not None:
        radiance = correct_vignetting(radiance, flat_field)
    mark("merge")
    if tonemap_operator is None:
        return radiance, relative, None
    shown = tonemap(radiance, tonemap_operator)
    mark("preview tone map")
    return radiance, relative, shown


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
    *,
    aligned: Aligned | None = None,
    offsets_checked: bool = False,
    calibration: CameraCalibration | None = None,
    state: RunState | None = None,
    out: np.ndarray | None = None,
    keep_relative: int | None = None,
    measured: np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> BracketResult:
    """The one bracket path: align → curve → align check → verify exposures → registration → merge → corrections → preview.

    ``hdrcap merge`` and the daemon both call it (docs/design.md). ``aligned``: an :func:`align_frames`
    result computed beforehand (the daemon's align stage), else MTB alignment unless ``align=False``;
    ``offsets_checked``: its offsets were already checked (:func:`check_offsets`) through the curve this
    call merges with (a curve recovered here checks them again). Curve: ``inverse_response``, else for 8-bit frames the ``calibration``'s stored curve, the run's
    (``state``) or one recovered here (:func:`recover_response`; ``jpeg``: sampled per exposure pair);
    16-bit frames are linear. ``verify``/``exposure_source``: :func:`resolve_exposures` (``warn``
    receives its warning lines). ``registration`` other than ``"mtb"`` refines the offsets
    (:mod:`merge_cl.registration`) for 8-bit frames; linear frames keep the MTB offsets and
    ``registration_fallback`` says so. Merge (:func:`merge_cl.merge.merge_debevec`): ``weighting``,
    ``deghost``, ``noise`` (else the calibration's, the run's, or fitted), into ``out`` when given.
    Corrections: the ``calibration``'s flat field and absolute scale (k / V, in place), or
    ``flat_field`` alone; ``keep_relative`` keeps a strided copy (at most that many pixels) from
    before them. Preview: ``tonemap_operator`` (``merge_cl.tonemap.OPERATORS``). ``measured``: the
    given curve's measured code range (:attr:`calib.curve.ResponseCurve.measured`; stored and recovered
    curves bring their own): codes outside it are merged like clipped codes. ``names``: what warnings
    call the frames (file names, frame ids).
    """
    check_options(exposure_source, tonemap_operator if preview else None)
    times = np.asarray(times_s, dtype=np.float64)
    alignment, offsets, ref = aligned if aligned is not None else align_frames(frames, times, align, reference, names)
    if aligned is None:
        release_workspaces()  # one bracket per call: their memory serves the merge (the daemon keeps its own)
    mark("align")
    inv, source, fresh, measured = _curve(frames, times, inverse_response, measured, calibration, state, jpeg,
                                          offsets)
    if fresh or not offsets_checked:
        offsets, inv, measured = _checked_offsets(frames, times, inv, measured, offsets, ref, fresh, jpeg, state)
    check, times_used, inv, processing = resolve_exposures(
        frames, times, inv, offsets, exposure_source, verify, recalibrate=fresh, warn=warn, jpeg=jpeg, names=names)
    if fresh and state is not None:
        state.inverse_response = inv  # re-solved with the measured times when exposure_source = "pixels"
    mark("curve and exposure check")
    merged, merge_offsets, reg, fallback, coverage = _register(frames, times_used, inv, offsets, ref, registration)
    result = _merge(merged, times_used, inv, merge_offsets, weighting, deghost, noise, calibration, state, out,
                    coverage, measured)
    radiance, relative, shown = _finish(result.radiance, calibration, flat_field, keep_relative,
                                        tonemap_operator if preview else None)
    return BracketResult(
        radiance=radiance, clipped=result.clipped, preview=shown, relative_subsample=relative,
        alignment=alignment, offsets=offsets, reference=ref, registration=reg, registration_fallback=fallback,
        inverse_response=inv, curve_source=source, calibration=calibration,
        exposure_check=check, exposure_times_s=times_used, exposure_times_metadata_s=times,
        exposure_source=exposure_source, processing=processing,
        merge_kernel_s=result.kernel_s, ghost=result.ghost, weighting=result.weighting,
        weighting_requested=weighting, noise_misfit=result.noise_misfit,
    )
