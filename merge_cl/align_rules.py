"""The host-side rules of median threshold bitmap alignment: pyramid levels, the pair's shared
threshold percentile, the statistics sample, the reference frame and the choice among candidates.

After G. Ward, "Fast, Robust Image Registration for Compositing High Dynamic
Range Photographs from Hand-Held Exposures", J. Graphics Tools 8(2), 2003, with
the changes :mod:`merge_cl.align` describes (a shared percentile where neither frame is
clipped; candidates scored per valid bit). Pure functions of histograms and counts, so
``tests/reference_mtb.py`` and the OpenCL path share them exactly (docs/design.md,
"Alignment: median threshold bitmaps").
"""

from __future__ import annotations

from fractions import Fraction
from typing import Sequence

import numpy as np

CLIP_LO = 8
"""Grey levels ``<= CLIP_LO`` count as clipped to black for the percentile choice."""
CLIP_HI = 247
"""Grey levels ``>= CLIP_HI`` count as clipped to white for the percentile choice."""
MIN_COARSE_SIDE = 8
"""Pyramid levels are dropped until the coarsest level is at least this many pixels a side."""
STAT_ROWS = 128
"""The statistics level is sampled every ``max(1, rows // STAT_ROWS)``-th row (see :func:`stat_row_step`)."""


def pyramid_dims(h: int, w: int, max_bits: int) -> list[tuple[int, int]]:
    """(height, width) of each pyramid level, finest first."""
    n = max_bits
    while n > 1 and min(h, w) >> (n - 1) < MIN_COARSE_SIDE:
        n -= 1
    dims = [(h, w)]
    for _ in range(n - 1):
        ph, pw = dims[-1]
        dims.append((ph // 2, pw // 2))
    return dims


def clip_fractions(hist0: np.ndarray) -> tuple[float, float]:
    """(share at/below CLIP_LO, share at/above CLIP_HI) of a histogram (the statistics level's)."""
    n = int(hist0.sum())
    return int(hist0[: CLIP_LO + 1].sum()) / n, int(hist0[CLIP_HI:].sum()) / n


def pair_percentile(fa: tuple[float, float], fb: tuple[float, float]) -> tuple[float, bool]:
    """The shared threshold percentile of a pair and whether an unclipped range existed."""
    lo = max(fa[0], fb[0])
    hi = 1.0 - max(fa[1], fb[1])
    if hi <= lo:
        return 0.5, False
    q = (hi - lo) / 4.0
    return min(max(0.5, lo + q), hi - q), True


def percentile_threshold(hist: np.ndarray, p: float) -> int:
    """Smallest grey level t with #(g <= t) >= p * n."""
    cum = np.cumsum(hist.astype(np.int64))
    need = p * float(cum[-1])
    return int(np.searchsorted(cum, need, side="left"))


def stat_row_step(rows: int) -> int:
    """Row step of the statistics sample: every row below 2 * STAT_ROWS rows, else every
    ``rows // STAT_ROWS``-th (at least STAT_ROWS rows counted; 137 of level 1's 1500 at 12 MP)."""
    return max(1, rows // STAT_ROWS)


def choose_reference(n: int, means: Sequence[float], times: Sequence[float] | None) -> int:
    """Middle (n // 2) of the frames sorted by exposure time, else by mean grey."""
    keys = list(times) if times is not None else list(means)
    order = sorted(range(n), key=lambda i: (keys[i], i))
    return order[n // 2]


def exposure_order(n: int, means: Sequence[float], times: Sequence[float] | None) -> list[int]:
    keys = list(times) if times is not None else list(means)
    return sorted(range(n), key=lambda i: (keys[i], i))


def best_candidate(counts: np.ndarray, dx0: int, dy0: int) -> tuple[int, int, int, int]:
    """Pick among 9 (diff, valid) pairs; returns (dx, dy, diff, valid).

    ``counts`` is (9, 2), candidate k = (j+1)*3 + (i+1) for offset (dx0+i, dy0+j).
    """
    vmax = int(counts[:, 1].max())
    best = None
    for k in range(9):
        d, v = int(counts[k, 0]), int(counts[k, 1])
        if v == 0 or 2 * v < vmax:
            continue
        dx, dy = dx0 + k % 3 - 1, dy0 + k // 3 - 1
        key = (Fraction(d, v), abs(dx) + abs(dy), k)
        if best is None or key < best[0]:
            best = (key, dx, dy, d, v)
    if best is None:
        c = counts[4]
        return dx0, dy0, int(c[0]), int(c[1])
    return best[1], best[2], best[3], best[4]
