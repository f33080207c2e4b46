"""Plain-numpy reference of merge_cl/align.py's MTB alignment (no OpenCL).

Ward 2003, "Fast, Robust Image Registration for Compositing High Dynamic Range
Photographs from Hand-Held Exposures", J. Graphics Tools 8(2), with the same
two fixes and the same rules as ``merge_cl/align.py`` (read its module
docstring): shared per-pair percentile chosen from the clip fractions of the
statistics sample (every k-th row of level 1), per-level percentile thresholds, 2x2 box pyramid rounded half up, score =
disagreeing / valid bits, admissible candidates have a valid count >= half the
best of the 9, ties by |dx|+|dy| then candidate order.  Bitmaps are boolean
arrays here (not packed words) and the overlap is taken by slicing, so the
code shares nothing with the OpenCL path but the constants.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Sequence

import numpy as np

CLIP_LO = 8
CLIP_HI = 247
MIN_COARSE_SIDE = 8


def grey(frame: np.ndarray) -> np.ndarray:
    """(54 R + 183 G + 19 B) >> 8 as uint8; grey input unchanged."""
    if frame.ndim == 2:
        return frame.astype(np.uint8)
    f = frame.astype(np.uint32)
    return ((54 * f[..., 0] + 183 * f[..., 1] + 19 * f[..., 2]) >> 8).astype(np.uint8)


def down(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[0] // 2, img.shape[1] // 2
    a = img[: 2 * h, : 2 * w].astype(np.uint32)
    s = a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]
    return ((s + 2) >> 2).astype(np.uint8)


def pyramid(g: np.ndarray, max_bits: int) -> list[np.ndarray]:
    n = max_bits
    while n > 1 and min(g.shape) >> (n - 1) < MIN_COARSE_SIDE:
        n -= 1
    levels = [g]
    for _ in range(n - 1):
        levels.append(down(levels[-1]))
    return levels


def percentile(a: np.ndarray, b: np.ndarray, plain_median: bool = False) -> float:
    """Shared percentile of a pair of grey images (the statistics level; 0.5 for ``plain_median``)."""
    if plain_median:
        return 0.5
    lo = max(np.count_nonzero(a <= CLIP_LO) / a.size, np.count_nonzero(b <= CLIP_LO) / b.size)
    hi = 1.0 - max(np.count_nonzero(a >= CLIP_HI) / a.size, np.count_nonzero(b >= CLIP_HI) / b.size)
    if hi <= lo:
        return 0.5
    q = (hi - lo) / 4.0
    return min(max(0.5, lo + q), hi - q)


def threshold(img: np.ndarray, p: float) -> int:
    """Smallest t with #(img <= t) >= p * n."""
    need = p * float(img.size)
    cum = np.cumsum(np.bincount(img.ravel(), minlength=256))
    return int(np.nonzero(cum >= need)[0][0])


def counts(ga: np.ndarray, ta: int, gb: np.ndarray, tb: int, dx: int, dy: int, excl: int) -> tuple[int, int]:
    """(disagreeing, valid) bits of b shifted by (dx, dy) against a: a(x, y) meets b(x-dx, y-dy)."""
    h, w = ga.shape
    ba, va = ga > ta, np.abs(ga.astype(int) - ta) > excl
    bb, vb = gb > tb, np.abs(gb.astype(int) - tb) > excl
    x0, x1 = max(0, dx), min(w, w + dx)
    y0, y1 = max(0, dy), min(h, h + dy)
    if x1 <= x0 or y1 <= y0:
        return 0, 0
    sa = (slice(y0, y1), slice(x0, x1))
    sb = (slice(y0 - dy, y1 - dy), slice(x0 - dx, x1 - dx))
    valid = va[sa] & vb[sb]
    diff = (ba[sa] != bb[sb]) & valid
    return int(diff.sum()), int(valid.sum())


def pick(cands: list[tuple[int, int, int, int]], dx0: int, dy0: int) -> tuple[int, int]:
    """cands: (dx, dy, diff, valid) in candidate order (dy outer, dx inner, -1..1)."""
    vmax = max(c[3] for c in cands)
    ok = [(Fraction(d, v), abs(dx) + abs(dy), k, dx, dy)
          for k, (dx, dy, d, v) in enumerate(cands) if v > 0 and 2 * v >= vmax]
    if not ok:
        return dx0, dy0
    best = min(ok)
    return best[3], best[4]


STAT_ROWS = 128


def stat_level(levels: list[np.ndarray]) -> int:
    """The level whose grey distribution gives level 0's thresholds and the clip fractions: 1 if it exists."""
    return 1 if len(levels) > 1 else 0


def stat_sample(levels: list[np.ndarray]) -> np.ndarray:
    """The statistics: every k-th row of the statistics level, k = max(1, rows // STAT_ROWS)."""
    g = levels[stat_level(levels)]
    return g[:: max(1, g.shape[0] // STAT_ROWS)]


def align_pair(a: np.ndarray, b: np.ndarray, max_bits: int = 6, exclude_range: int = 4,
               plain_median: bool = False) -> tuple[int, int]:
    """Offset (dx, dy) to apply to frame b so that it lines up with frame a."""
    ga, gb = grey(a), grey(b)
    pa, pb = pyramid(ga, max_bits), pyramid(gb, max_bits)
    s = stat_level(pa)
    sa, sb = stat_sample(pa), stat_sample(pb)
    p = percentile(sa, sb, plain_median)
    dx = dy = 0
    for level in range(len(pa) - 1, -1, -1):
        la, lb = pa[level], pb[level]
        ta = threshold(sa if level <= s else la, p)
        tb = threshold(sb if level <= s else lb, p)
        cands = []
        for j in (-1, 0, 1):
            for i in (-1, 0, 1):
                cands.append((dx + i, dy + j) + counts(la, ta, lb, tb, dx + i, dy + j, exclude_range))
        dx, dy = pick(cands, dx, dy)
        if level:
            dx, dy = 2 * dx, 2 * dy
    return dx, dy


def disagreement(a: np.ndarray, b: np.ndarray, dx: int, dy: int, exclude_range: int = 4,
                 max_bits: int = 6) -> float:
    ga, gb = grey(a), grey(b)
    pa, pb = pyramid(ga, max_bits), pyramid(gb, max_bits)
    sa, sb = stat_sample(pa), stat_sample(pb)
    p = percentile(sa, sb)
    d, v = counts(ga, threshold(sa, p), gb, threshold(sb, p), dx, dy, exclude_range)
    return d / v if v else 1.0


def reference_index(frames: Sequence[np.ndarray], times: Sequence[float] | None = None, max_bits: int = 6) -> int:
    def mean(f):
        levels = pyramid(grey(f), max_bits)
        return float(stat_sample(levels).astype(np.float64).mean())

    keys = list(times) if times is not None else [mean(f) for f in frames]
    order = sorted(range(len(frames)), key=lambda i: (keys[i], i))
    return order[len(frames) // 2]


def align_mtb(frames: Sequence[np.ndarray], reference: int | None = None, times: Sequence[float] | None = None,
              max_bits: int = 6, exclude_range: int = 4, plain_median: bool = False) -> list[tuple[int, int]]:
    """Direct-to-reference offsets of every frame, input order."""
    ref = reference_index(frames, times, max_bits) if reference is None else reference
    return [(0, 0) if i == ref else align_pair(frames[ref], f, max_bits, exclude_range, plain_median)
            for i, f in enumerate(frames)]
