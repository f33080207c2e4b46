"""One bracket from pixels to a radiance map: align → (self-calibrate) → merge → preview.

The glue that ``hdrcap merge`` and the daemon share. Pure in the sense that it
takes arrays and returns arrays; writing files is the caller's business.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calib.debevec import calibrate_debevec
from merge_cl.align import AlignResult, align_mtb
from merge_cl.exposure import ExposureCheck, verify_exposures
from merge_cl.merge import DEFAULT_WEIGHTING, MergeResult, merge_debevec
from merge_cl.tonemap import OPERATORS as TONEMAP_OPERATORS
from merge_cl.tonemap import tonemap

log = logging.getLogger("hdrcap.pipeline")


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


def linear_inverse_response() -> np.ndarray:
    """Inverse response of a linear 16-bit sensor on the 0..255 code scale (v / 257).

    Node 0 is half a 16-bit DN (kept positive for the log domain), so the
    interpolated table is proportional to v down to 1 DN: 12/14-bit raw in
    uint16 keeps its dark end (a floor of half an 8-bit code flattened every
    value below 128 DN).
    """
    z = np.arange(256, dtype=np.float64)
    return np.tile(np.maximum(z, 0.5 / 257.0) / 255.0, (3, 1))


def to_8bit_for_alignment(frame: np.ndarray) -> np.ndarray:
    """MTB works on 8-bit grey levels; 16-bit frames are scaled down (the median/percentile is scale-free)."""
    if frame.dtype == np.uint8:
        return frame
    return (frame >> 8).astype(np.uint8)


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
) -> BracketResult:
    """Align, merge and tone-map one bracket.

    ``inverse_response=None`` recovers the response from the bracket itself
    with Debevec & Malik's solver (8-bit frames) or assumes a linear sensor
    (16-bit frames, e.g. developed RAW). ``tonemap_operator`` names the
    preview's operator (``merge_cl.tonemap.OPERATORS``, default Reinhard global).
    ``deghost`` removes ghosts (``merge_cl.ghost``). ``verify`` checks the
    exposure times against the pixels (``merge_cl.exposure``; flagged frames
    are logged); ``exposure_source="pixels"`` also merges with the estimated
    times (a recovered curve is then recalibrated with them).
    """
    if exposure_source not in ("metadata", "pixels"):
        raise ValueError(f"exposure_source {exposure_source!r}: use 'metadata' or 'pixels'")
    if preview and tonemap_operator not in TONEMAP_OPERATORS:
        raise ValueError(f"tonemap_operator {tonemap_operator!r}: unknown (use {', '.join(TONEMAP_OPERATORS)})")
    times = np.asarray(times_s, dtype=np.float64)
    alignment: AlignResult | None = None
    offsets = None
    if align:
        alignment = align_mtb([to_8bit_for_alignment(f) for f in frames], reference=reference, times=times)
        offsets = alignment.offsets
        ref = alignment.reference
    else:
        ref = reference if reference is not None else int(np.argsort(times)[len(times) // 2])
    if inverse_response is not None:
        inv, source = np.asarray(inverse_response, dtype=np.float64), "given"
    elif frames[0].dtype == np.uint8:
        inv, source = calibrate_debevec(list(frames), times).inverse, "recovered"
    else:
        inv, source = linear_inverse_response(), "linear"
    if offsets is not None and offsets[ref] != (0, 0):
        # Output in the reference frame's coordinates.
        rx, ry = offsets[ref]
        offsets = [(dx - rx, dy - ry) for dx, dy in offsets]
    check = None
    if verify or exposure_source == "pixels":
        try:
            check = verify_exposures(frames, times, inv, offsets)
        except ValueError as exc:
            if exposure_source == "pixels":
                raise
            log.warning("exposure check skipped: %s", exc)
    if check is not None:
        for msg in check.messages():
            log.warning(msg)
        if exposure_source == "pixels":
            times = check.times_pixels
            if source == "recovered":
                inv = calibrate_debevec(list(frames), times).inverse
                times = verify_exposures(frames, times, inv, offsets).times_pixels
    result: MergeResult = merge_debevec(frames, times, inv, offsets, weighting=weighting, deghost=deghost)
    shown = tonemap(result.radiance, tonemap_operator) if preview else None
    return BracketResult(
        radiance=result.radiance,
        clipped=result.clipped,
        alignment=alignment,
        inverse_response=inv,
        curve_source=source,
        preview=shown,
        merge_kernel_s=result.kernel_s,
        ghost=result.ghost,
        exposure_check=check,
        times_used=times,
    )
