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
from merge_cl.merge import MergeResult, merge_debevec
from merge_cl.tonemap import reinhard_global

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


def linear_inverse_response() -> np.ndarray:
    """Inverse response of a linear sensor on the 0..255 code scale (code 0 kept positive)."""
    z = np.arange(256, dtype=np.float64)
    return np.tile(np.maximum(z, 0.5) / 255.0, (3, 1))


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
    weighting: str = "hat_dt",
    preview: bool = True,
) -> BracketResult:
    """Align, merge and tone-map one bracket.

    ``inverse_response=None`` recovers the response from the bracket itself
    with Debevec & Malik's solver (8-bit frames) or assumes a linear sensor
    (16-bit frames, e.g. developed RAW).
    """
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
    result: MergeResult = merge_debevec(frames, times, inv, offsets, weighting=weighting)
    shown = reinhard_global(result.radiance) if preview else None
    return BracketResult(
        radiance=result.radiance,
        clipped=result.clipped,
        alignment=alignment,
        inverse_response=inv,
        curve_source=source,
        preview=shown,
        merge_kernel_s=result.kernel_s,
    )
