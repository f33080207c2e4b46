"""How well a bracket agrees with an inverse response curve (calibration drift check).

With the right inverse response ``I`` and exposure times, every well-exposed
pixel gives the same radiance estimate ``E = I(z) / t`` in every frame
(Debevec & Malik 1997, eq. 2: ``ln E = g(z) - ln t``).  The disagreement of
co-located estimates between frames, in stops, therefore measures how far the
curve (or the times) is from the camera that took the bracket.

Two figures: ``rms_stops``, the RMS of all co-located log ratios (noise,
registration and JPEG edges included), and ``systematic_stops``, the RMS of
the mean log ratio per half-stop band of exposure level (the mean of the two
frames' estimates) — noise, film grain and edges are zero-mean at each level
and average out, while a wrong curve or a wrong time shifts whole levels. The
systematic figure is what a drift check should watch: on the real brackets of
``../shared/data`` with their own fresh curves it is 0.08–0.13 stops where the
RMS is 0.21–0.25, and a wrong curve moves both alike.

Choices: pairs are frames adjacent in exposure time (they overlap most);
"well exposed" means codes ``lo..hi`` in both frames of the pair, per
channel, with ``hi`` 245 and ``lo`` by default the first code (at least 10)
whose relative exposure through the curve reaches ``LOW_SIGNAL`` (2 %) of
that at ``hi`` — the toe, where a step of one code is a large ratio (and a
film scan's fog sits), says more about noise than about the curve (a film
scan checked from code 10 on disagrees with its own curve several times more
than from the 2 % code on); co-location uses the alignment offsets (OpenCV's
convention, as :func:`merge_cl.align.align_mtb` returns them: the translation
that lines a frame up with the reference); frames larger than ``max_pixels``
are visited on a regular stride grid.  Every pixel with the same pair of codes
disagrees by the same amount, so each pair and channel is summed from the
joint code histogram of the two frames (``cv2.calcHist``), not pixel by
pixel.  The per-pair mean log ratio is part of the disagreement (a wrong time
or a wrong curve both show up there).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .curve import validate_inverse_response
from .debevec import _validate_times
from .sampling import as_frame_list

__all__ = ["ConsistencyReport", "PairConsistency", "bracket_consistency", "default_lo"]


@dataclass(frozen=True)
class PairConsistency:
    """Disagreement of one frame pair (indices into the frames as given)."""

    frame_a: int
    frame_b: int
    rms_stops: float  # RMS of log2(E_a / E_b) over the pair's samples
    mean_stops: float  # mean of log2(E_a / E_b): a systematic offset (time or curve error)
    n_samples: int


@dataclass(frozen=True)
class ConsistencyReport:
    rms_stops: float  # RMS over all pairs' samples together
    pairs: list[PairConsistency]
    n_samples: int
    systematic_stops: float = float("nan")  # RMS of the per-level mean log ratios (module docstring)
    lo: tuple[int, ...] = ()  # the lowest code counted, per channel


LOW_SIGNAL = 0.02
"""Default ``lo``: codes whose relative exposure is below this share of the exposure at ``hi`` are left out."""

LEVEL_BAND_STOPS = 0.5
"""Width of the exposure-level bands whose mean log ratios make the systematic figure."""


def default_lo(inverse_response: NDArray[np.float64], hi: int = 245, low_signal: float = LOW_SIGNAL) -> tuple[int, ...]:
    """Per channel, the first code (at least 10) whose exposure ``inverse[c, z]`` reaches
    ``low_signal * inverse[c, hi]``."""
    inv = np.asarray(inverse_response, dtype=np.float64)
    out = []
    for row in inv:
        above = np.flatnonzero(row[: hi] >= low_signal * row[hi])
        out.append(int(max(10, above[0])) if above.size else 10)
    return tuple(out)


def _overlap(h: int, w: int, oa: tuple[int, int], ob: tuple[int, int]):
    """Slices of frame a and frame b that show the same reference pixels."""
    # Reference pixel (x, y) is frame k's pixel (x - dx_k, y - dy_k).
    dxa, dya = oa
    dxb, dyb = ob
    x0 = max(0, dxa, dxb)
    x1 = min(w, w + dxa, w + dxb)
    y0 = max(0, dya, dyb)
    y1 = min(h, h + dya, h + dyb)
    if x1 <= x0 or y1 <= y0:
        return None
    return (
        (slice(y0 - dya, y1 - dya), slice(x0 - dxa, x1 - dxa)),
        (slice(y0 - dyb, y1 - dyb), slice(x0 - dxb, x1 - dxb)),
    )


def _grid(z: NDArray[np.uint8], stride: int) -> NDArray[np.uint8]:
    """Every ``stride``-th row and column of ``z`` from the first, as a contiguous H×W×C array
    (OpenCV's nearest-neighbour resize at exactly 1/stride picks those pixels, several times
    faster than numpy's strided copy; a last partial row or column is left out)."""
    z = z if z.ndim == 3 else z[..., None]
    nh, nw = z.shape[0] // stride, z.shape[1] // stride
    if stride == 1 or nh == 0 or nw == 0:
        return np.ascontiguousarray(z[::stride, ::stride])
    g = cv2.resize(z[: nh * stride, : nw * stride], (nw, nh), interpolation=cv2.INTER_NEAREST)
    return g.reshape(nh, nw, z.shape[2])


def _pair_sums(za: NDArray[np.uint8], zb: NDArray[np.uint8], log_inv: NDArray[np.float64], ta: float, tb: float,
               los: Sequence[int], hi: int, sys_sq: float) -> tuple[int, float, float, float]:
    """One frame pair's count, sum and sum of squares of the log2 radiance ratio over its co-located codes
    ``lo..hi`` per channel, and ``sys_sq`` plus the pair's systematic part (``n * mean^2`` per level band)."""
    n_ch = za.shape[2]
    n, s1, s2 = 0, 0.0, 0.0
    for c in range(n_ch):
        # the pair's co-located codes as a joint histogram: the disagreement of code i in frame a
        # against code j in frame b is the same for every pixel with that pair of codes
        joint = cv2.calcHist([za, zb], [c, n_ch + c], None, [256, 256], [0, 256, 0, 256])
        codes = slice(los[c], hi + 1)
        hist = joint[codes, codes].astype(np.float64)
        ea = log_inv[c, codes] - np.log2(ta)
        eb = log_inv[c, codes] - np.log2(tb)
        d = ea[:, None] - eb[None, :]
        n += int(round(hist.sum()))
        s1 += float(np.sum(hist * d))
        s2 += float(np.sum(hist * d * d))
        # per half-stop band of the level both estimates share (their mean): the band's mean ratio
        band = np.floor((ea[:, None] + eb[None, :]) / (2.0 * LEVEL_BAND_STOPS)).astype(np.int64).ravel()
        band -= band.min()
        bn = np.bincount(band, weights=hist.ravel())
        bs = np.bincount(band, weights=(hist * d).ravel())
        used = bn > 0
        sys_sq += float(np.sum(bs[used] ** 2 / bn[used]))  # sum over the bands of n * mean^2
    return n, s1, s2, sys_sq


def _check_inputs(n_frames: int, inv: NDArray[np.float64], offsets: Sequence[tuple[int, int]] | None,
                  lo: int | None, hi: int, max_pixels: int) -> tuple[list[tuple[int, int]], tuple[int, ...]]:
    """The per-frame offsets and the per-channel lowest code counted; ``ValueError`` naming a bad argument."""
    if offsets is None:
        offs = [(0, 0)] * n_frames
    else:
        offs = [(int(o[0]), int(o[1])) for o in offsets]
        if len(offs) != n_frames:
            raise ValueError(f"got {n_frames} frames but {len(offs)} offsets")
    if not 0 < hi < 255:
        raise ValueError(f"need 0 < hi < 255, got hi={hi}")
    if lo is None:
        los = default_lo(inv, hi)
        if max(los) >= hi:
            raise ValueError(f"need 0 < lo < hi < 255: the default lo ({max(los)}) is not below hi={hi}")
    elif not 0 < lo < hi:
        raise ValueError(f"need 0 < lo < hi < 255, got lo={lo} hi={hi}")
    else:
        los = (int(lo),) * 3
    if isinstance(max_pixels, bool) or not isinstance(max_pixels, (int, np.integer)) or max_pixels < 1:
        raise ValueError(f"max_pixels must be an integer >= 1, got {max_pixels!r}")
    return offs, los


def bracket_consistency(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    inverse_response: NDArray[np.float64],
    offsets: Sequence[tuple[int, int]] | None = None,
    *,
    lo: int | None = None,
    hi: int = 245,
    max_pixels: int = 1 << 20,
) -> ConsistencyReport:
    """Disagreement (stops) of exposure-normalised radiance between adjacent frames: RMS and systematic.

    ``frames`` uint8 ``H x W x 3`` (or grey), ``times_s`` seconds,
    ``inverse_response`` ``(3, 256)``, ``offsets`` per-frame ``(dx, dy)`` or
    None; ``lo`` the lowest code counted (``None``: :func:`default_lo` per
    channel); ``max_pixels`` (an integer >= 1) the most pixels visited per
    frame (a regular stride grid beyond).  Raises ``ValueError`` for bad input
    or when no pair has a well-exposed co-located pixel.
    """
    flist = as_frame_list(frames)
    times = _validate_times(times_s, len(flist))
    inv = validate_inverse_response(inverse_response)
    offs, los = _check_inputs(len(flist), inv, offsets, lo, hi, max_pixels)
    log_inv = np.log2(inv)
    h, w = flist[0].shape[:2]
    stride = max(1, int(np.ceil(np.sqrt(h * w / max_pixels))))
    order = np.argsort(times)
    pairs: list[PairConsistency] = []
    total_sq = 0.0
    total_n = 0
    sys_sq = 0.0  # per pair, channel and level band: n * (mean log ratio)^2, summed
    for a, b in zip(order[:-1], order[1:]):
        sl = _overlap(h, w, offs[a], offs[b])
        if sl is None:
            pairs.append(PairConsistency(int(a), int(b), float("nan"), float("nan"), 0))
            continue
        za, zb = _grid(flist[a][sl[0]], stride), _grid(flist[b][sl[1]], stride)
        n_ch = za.shape[2]
        n, s1, s2, sys_sq = _pair_sums(za, zb, log_inv, times[a], times[b], los, hi, sys_sq)
        if n == 0:
            pairs.append(PairConsistency(int(a), int(b), float("nan"), float("nan"), 0))
            continue
        pairs.append(PairConsistency(int(a), int(b), float(np.sqrt(s2 / n)), s1 / n, n))
        total_sq += s2
        total_n += n
    if total_n == 0:
        raise ValueError(f"no frame pair has co-located pixels with codes {min(los)}..{hi}; nothing to compare")
    return ConsistencyReport(rms_stops=float(np.sqrt(total_sq / total_n)), pairs=pairs, n_samples=total_n,
                             systematic_stops=float(np.sqrt(sys_sq / total_n)), lo=tuple(los[:n_ch]))
