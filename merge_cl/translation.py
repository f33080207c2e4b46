"""Integer translations checked in the log-radiance domain, once a response curve is known.

Ward's median threshold bitmaps (:mod:`merge_cl.align`) need no curve, which is why they run first, but a
bitmap keeps only which side of one grey level a pixel lies on. On a smooth gradient that level is a
contour whose place moves with the threshold's percentile, which differs between frames that see
different parts of the scene, and a frame several stops from the reference keeps few pixels on either
side of any level both share. Both lose real shifts by tens of pixels while small features (a bar, a
strip, a lamp) that carry the registration are outvoted.

With the inverse response ``g`` every frame becomes log relative radiance ``ln(mean_c g_c(z) / dt)``, and
two frames of a bracket then differ only by noise wherever both measure the scene. Each frame is
registered to its exposure neighbour on the way out from the reference (the pair whose common range is
widest), both clamped to the radiance range both measure (codes 12..240 of the mean curve), as
:mod:`merge_cl.registration` does for its sub-pixel fit: what one of them clipped is then flat at the same
level in both, and the clipped regions' edges still count. The shift is the minimum of the mean squared
difference over the overlap (at least a quarter of each side), searched coarse to fine on a 2×2 box
pyramid: every candidate within the largest shift at the coarsest level (sides of at least
:data:`TOP_SIDE` px), then ±1 per finer level (the search of Ward 2003, sec. 3, with a radiance
difference in place of the bitmaps' XOR). The MTB offset stays where it scores as well: the result is the
better of the two at the finest level searched, so the check never makes an offset worse by its own
measure.

Frames larger than ``max_side`` are searched on a copy box-reduced by a power of two; a frame whose
reduced search agrees with its MTB offset (within one reduced pixel) keeps the MTB offset, which is exact
at full resolution; one that does not is carried to full resolution ±1 px per halving of the reduction
and then compared with the MTB offset there (every other row). A link
whose frames share less than a stop of range cannot be judged and keeps the MTB offset.

References: G. Ward, "Fast, Robust Image Registration for Compositing High Dynamic Range Photographs from
Hand-Held Exposures", J. Graphics Tools 8(2), 2003; P. E. Debevec and J. Malik, SIGGRAPH 1997 (the
inverse response that makes frames comparable).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["TranslationCheck", "check_translations", "link_msd", "TOP_SIDE", "MAX_SHIFT"]

#: Shortest side (px) of the coarsest pyramid level searched exhaustively.
TOP_SIDE = 32
#: Largest shift (px, full resolution) searched: MTB's reach with six pyramid levels.
MAX_SHIFT = 63
#: Codes of the mean curve whose radiance a frame is trusted to measure (as merge_cl.registration).
TRUSTED_CODES = (12, 240)
#: Least overlap, as a share of each side, for a candidate shift to be scored.
MIN_OVERLAP = 0.25


@dataclass(frozen=True)
class TranslationCheck:
    """The offsets after the check (relative to ``reference``, OpenCV's shiftMat convention: the
    translation that lines frame k up with the reference) and, per frame, whether it moved from its MTB
    offset."""

    offsets: list[tuple[int, int]]
    reference: int
    moved: tuple[bool, ...]

    @property
    def any_moved(self) -> bool:
        return any(self.moved)


def _linear(frame: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """Mean over the channels of ``g_c(z)`` (float32; 16-bit values read at v/257 on the 256-entry table)."""
    if frame.dtype == np.uint8:
        lut = np.ascontiguousarray(inv.T.reshape(256, 1, 3), dtype=np.float32)
        lin = cv2.LUT(np.ascontiguousarray(frame), lut)
    else:
        grid = np.arange(256.0)
        lin = np.stack([np.interp(frame[..., c] / 257.0, grid, inv[c]) for c in range(3)], -1).astype(np.float32)
    return cv2.transform(lin, np.full((1, 3), 1.0 / 3.0, np.float32))


def _log_radiance(frame: np.ndarray, inv: np.ndarray, dt: float, factor: int) -> np.ndarray:
    """``ln(mean_c g_c(z) / dt)`` of the frame box-reduced by the integer ``factor`` (float32; the frame
    cropped to a multiple of it: an integer reduction is OpenCV's fast area path)."""
    if factor > 1:
        h, w = frame.shape[0] // factor, frame.shape[1] // factor
        frame = cv2.resize(frame[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA)
    return cv2.log(np.maximum(_linear(frame, inv), np.float32(1e-30)) * np.float32(1.0 / dt))


def _trusted(inv: np.ndarray, dt: float) -> tuple[float, float]:
    g = inv.mean(axis=0)
    return float(np.log(max(g[TRUSTED_CODES[0]], 1e-30) / dt)), float(np.log(max(g[TRUSTED_CODES[1]], 1e-30) / dt))


def _reduction(shape: tuple[int, ...], max_side: int) -> int:
    """The power-of-two box reduction that brings the longer side to at most ``max_side``."""
    return 1 << max(0, int(np.ceil(np.log2(max(shape[0], shape[1]) / float(max_side)))))


def _common_range(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float] | None:
    """The log-radiance range two frames both measure (:func:`_trusted`), or None where it spans less
    than a stop: such a link cannot be judged."""
    lo, hi = max(a[0], b[0]), min(a[1], b[1])
    return (lo, hi) if hi - lo >= np.log(2.0) else None


def _score(a: np.ndarray, b: np.ndarray, dx: int, dy: int, step: int = 1) -> float:
    """Mean squared difference of ``a(x, y)`` and ``b(x - dx, y - dy)`` over their overlap (every
    ``step``-th row); inf where the overlap is under :data:`MIN_OVERLAP` of a side."""
    h, w = a.shape
    x0, x1, y0, y1 = max(0, dx), min(w, w + dx), max(0, dy), min(h, h + dy)
    if x1 - x0 < MIN_OVERLAP * w or y1 - y0 < MIN_OVERLAP * h:
        return float("inf")
    d = a[y0:y1:step, x0:x1] - b[y0 - dy : y1 - dy : step, x0 - dx : x1 - dx]
    return float(np.mean(np.square(d, dtype=np.float64)))


def _down(a: np.ndarray) -> np.ndarray:
    h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    return cv2.resize(a[:h, :w], (w // 2, h // 2), interpolation=cv2.INTER_AREA)


def _best(a: np.ndarray, b: np.ndarray, cands, step: int = 1) -> tuple[int, int]:
    """The candidate with the lowest score; ties to the smaller shift, then the candidate order."""
    scored = [(_score(a, b, dx, dy, step), abs(dx) + abs(dy), k, dx, dy) for k, (dx, dy) in enumerate(cands)]
    best = min(scored)
    return best[3], best[4]


def _search(a: np.ndarray, b: np.ndarray, reach: int, start: tuple[int, int]) -> tuple[int, int]:
    """Coarse-to-fine shift of ``b`` onto ``a`` (see the module doc), or ``start`` where it scores lower."""
    pa, pb = [a], [b]
    while min(pa[-1].shape) // 2 >= TOP_SIDE:
        pa.append(_down(pa[-1]))
        pb.append(_down(pb[-1]))
    top = len(pa) - 1
    r = (reach >> top) + 1
    dx = dy = 0
    for level in range(top, -1, -1):
        rr = r if level == top else 1
        dx, dy = _best(pa[level], pb[level], [(dx + i, dy + j) for j in range(-rr, rr + 1) for i in range(-rr, rr + 1)])
        if level:
            dx, dy = 2 * dx, 2 * dy
    return _best(a, b, [start, (dx, dy)])


def _refine(fa: np.ndarray, fb: np.ndarray, inv: np.ndarray, dts: tuple[float, float], rng: tuple[float, float],
            factor: int, found: tuple[int, int], rel: tuple[int, int]) -> tuple[int, int]:
    """A shift found at ``factor`` carried to full resolution: ±1 per halving of the reduction, then the
    better of it and MTB's ``rel`` at full resolution (every other row there)."""
    dx, dy = found
    f = factor
    while f > 1:
        f //= 2
        a = np.clip(_log_radiance(fa, inv, float(dts[0]), f), *rng)
        b = np.clip(_log_radiance(fb, inv, float(dts[1]), f), *rng)
        step = 2 if f == 1 else 1
        dx, dy = _best(a, b, [(2 * dx + i, 2 * dy + j) for j in (-1, 0, 1) for i in (-1, 0, 1)], step)
    return _best(a, b, [rel, (dx, dy)], 2)


def check_translations(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]],
    reference: int,
    max_side: int = 1024,
    max_shift: int = MAX_SHIFT,
) -> TranslationCheck:
    """Check MTB ``offsets`` (relative to ``reference``) in the log-radiance domain of
    ``inverse_response`` (3×256 ``g``) and replace the ones a radiance search beats (module doc).

    ``frames``: H×W×3 uint8 or uint16 in any order (the links follow the exposure times);
    ``max_side``: longest side searched at full resolution; ``max_shift``: largest shift searched (px).
    """
    n = len(frames)
    times = np.asarray(times_s, dtype=np.float64)
    inv = np.asarray(inverse_response, dtype=np.float64)
    mtb = [(int(o[0]) - int(offsets[reference][0]), int(o[1]) - int(offsets[reference][1])) for o in offsets]
    if n < 2:
        return TranslationCheck(mtb, reference, (False,) * n)
    factor = _reduction(frames[0].shape, max_side)

    def small(k: int) -> np.ndarray:  # on demand: two frames' worth at a time, not one per frame
        return _log_radiance(frames[k], inv, float(times[k]), factor)

    ranges = [_trusted(inv, float(t)) for t in times]
    order = sorted(range(n), key=lambda k: (times[k], k))
    pos = order.index(reference)
    out: dict[int, tuple[int, int]] = {reference: (0, 0)}
    reach = -(-int(max_shift) // factor)
    at_reference = small(reference)
    for step in (-1, 1):
        j = pos + step
        prev = at_reference
        while 0 <= j < n:
            nb, k = order[j - step], order[j]
            cur = small(k)
            common = _common_range(ranges[nb], ranges[k])
            if common is None:
                out[k] = mtb[k]
                prev = cur
                j += step
                continue
            lo, hi = common
            rel = (mtb[k][0] - out[nb][0], mtb[k][1] - out[nb][1])
            start = (round(rel[0] / factor), round(rel[1] / factor))
            dx, dy = _search(np.clip(prev, lo, hi), np.clip(cur, lo, hi), reach, start)
            if factor > 1:
                if abs(dx - start[0]) <= 1 and abs(dy - start[1]) <= 1:
                    dx, dy = rel  # agrees with MTB, which is exact at full resolution
                else:
                    dx, dy = _refine(frames[nb], frames[k], inv, (times[nb], times[k]), (lo, hi), factor, (dx, dy), rel)
            out[k] = (out[nb][0] + dx, out[nb][1] + dy)
            prev = cur
            j += step
    final = [out[k] for k in range(n)]
    return TranslationCheck(final, reference, tuple(final[k] != mtb[k] for k in range(n)))


def link_msd(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]],
    max_side: int = 1024,
) -> float:
    """How far a curve and offsets leave the bracket from agreeing with itself: the mean over the links of
    neighbouring exposures of the mean squared difference of their log radiance (``(ln E)²``), clamped to
    the range both measure and shifted by the offsets' difference, as :func:`check_translations` scores a
    candidate (frames larger than ``max_side`` box-reduced by a power of two, the shifts rounded with them).

    A curve bent to make misregistered frames agree can only do so in part: a pair of curve and offsets
    found from a different start that scores lower explains the frames better (``inf`` where no link can
    be judged)."""
    n = len(frames)
    times = np.asarray(times_s, dtype=np.float64)
    inv = np.asarray(inverse_response, dtype=np.float64)
    factor = _reduction(frames[0].shape, max_side)
    order = sorted(range(n), key=lambda k: (times[k], k))
    ranges = [_trusted(inv, float(t)) for t in times]
    scores = []
    prev = _log_radiance(frames[order[0]], inv, float(times[order[0]]), factor)
    for a, b in zip(order[:-1], order[1:]):  # each frame's log radiance once, two frames' worth at a time
        cur = _log_radiance(frames[b], inv, float(times[b]), factor)
        common = _common_range(ranges[a], ranges[b])
        if common is not None:
            dx = round((int(offsets[b][0]) - int(offsets[a][0])) / factor)
            dy = round((int(offsets[b][1]) - int(offsets[a][1])) / factor)
            scores.append(_score(np.clip(prev, *common), np.clip(cur, *common), dx, dy))
        prev = cur
    return float(np.mean(scores)) if scores else float("inf")
