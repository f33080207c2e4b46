"""Which samples the merge may use: each frame's coverage of the output grid, and the curve's measured codes.

A frame warped onto the reference grid (:func:`merge_cl.registration.warp_frames`)
covers only part of it: near the borders a rotated or shifted frame shows
nothing. There the frame must get weight 0 (no border fill, no interpolation
with black), and the rule for pixels that no frame measures (clipped in every
frame: the shortest exposure's value if it is clipped high, else the longest's;
Debevec & Malik 1997, as :mod:`merge_cl.merge` applies it) must consider only
the frames that cover the pixel. A pixel that no frame covers is flagged like a
clipped one.

The merge kernels give code 0 no weight (it is the censored bottom of the
code range in every weighting), so :func:`mask_uncovered` writes code 0 where a
frame does not cover the output, and :func:`covered_fallback` re-applies the
clipped-pixel rule, on the host, to the flagged pixels that some frame does
not cover (the kernel's rule looked at every frame there). Both are exact:
the tests compare them with the float64 reference (``tests/reference_merge.py``).

A response curve is measured only on the codes its samples constrained; outside
that range its values are extrapolated (:func:`calib.curve.bound_extrapolation`)
and say nothing a frame measured, so the merge treats those codes like clipped
ones (:func:`check_measured` checks the 3×2 range it is given).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["check_coverage", "check_measured", "covered_fallback", "mask_uncovered"]


def check_coverage(coverage: Sequence[np.ndarray], n_frames: int, shape: tuple[int, int]) -> list[np.ndarray]:
    """The coverage masks as H×W bool arrays, one per frame (``ValueError`` naming the first bad one)."""
    masks = list(coverage)
    if len(masks) != n_frames:
        raise ValueError(f"{n_frames} frames but {len(masks)} coverage masks")
    out = []
    for k, m in enumerate(masks):
        a = np.asarray(m)
        if a.shape != tuple(shape):
            raise ValueError(f"frame {k}: coverage mask is {a.shape}, the frames are {tuple(shape)}")
        out.append(a.astype(bool, copy=False))
    return out


def check_measured(measured: np.ndarray | Sequence[Sequence[int]]) -> np.ndarray:
    """A measured code range as a 3×2 int64 array of ``(lowest, highest)`` codes, ``0 <= lo <= hi <= 255``."""
    a = np.asarray(measured)
    if a.shape != (3, 2) or a.dtype.kind not in "iu":
        raise ValueError(f"measured code range must be 3×2 integer codes (lowest, highest per channel), got {a.tolist()}")
    a = a.astype(np.int64)
    if np.any(a < 0) or np.any(a > 255) or np.any(a[:, 0] > a[:, 1]):
        raise ValueError(f"measured code range must satisfy 0 <= lowest <= highest <= 255, got {a.tolist()}")
    return a


def mask_uncovered(frames: Sequence[np.ndarray], coverage: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Each frame with code 0 wherever its coverage mask is False (copied only where that changes it)."""
    out = []
    for f, m in zip(frames, coverage):
        if m.all() or not f[~m].any():
            out.append(f)
            continue
        g = f.copy()
        g[~m] = 0
        out.append(g)
    return out


def covered_fallback(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    inv: np.ndarray,
    coverage: Sequence[np.ndarray],
    usable: np.ndarray | None,
    cutoff: np.ndarray,
    radiance: np.ndarray,
    flags: np.ndarray,
) -> None:
    """Re-apply the clipped-everywhere rule among the covering frames, in place.

    ``frames`` already carry code 0 where they do not cover (:func:`mask_uncovered`).
    ``usable`` (8-bit) is the merge's n×3×256 weight table in frame order (a sample
    counts where it is > 0); ``None`` (16-bit) counts a value ``0 < v < cutoff[c]``.
    Only flagged pixels that some frame does not cover change: a channel with no
    usable covered sample takes the shortest covering frame's value when that is
    clipped high (code ≥ 128, or ≥ 32768 at 16 bits), else the longest covering
    frame's; all three channels clipped high become neutral (their largest value);
    ``radiance`` and ``flags`` (1 high, 2 low) are updated. A pixel no frame covers
    keeps the longest frame's code-0 value and is flagged low.
    """
    full = np.logical_and.reduce([np.asarray(m) for m in coverage])
    ys, xs = np.nonzero((flags != 0) & ~full)
    if ys.size == 0:
        return
    order = np.argsort(times, kind="stable")
    n, m = len(order), ys.size
    z = np.stack([frames[k][ys, xs] for k in order]).astype(np.int64)  # n × m × 3, time order
    cov = np.stack([coverage[k][ys, xs] for k in order])  # n × m
    ch = np.arange(3)
    if usable is not None:
        ok = np.asarray(usable)[order][np.arange(n)[:, None, None], ch[None, None, :], z] > 0
    else:
        ok = (z > 0) & (z < np.asarray(cutoff)[None, None, :])
    empty = ~np.any(ok & cov[..., None], axis=0)  # m × 3
    first = np.argmax(cov, axis=0)  # shortest covering frame (0 where none covers)
    last = n - 1 - np.argmax(cov[::-1], axis=0)  # longest covering frame (n - 1 where none covers)
    cols = np.arange(m)
    zs, zl = z[first, cols], z[last, cols]  # m × 3
    is16 = frames[0].dtype == np.uint16
    high = zs >= (32768 if is16 else 128)

    def value(codes: np.ndarray, k: np.ndarray) -> np.ndarray:
        if is16:
            grid = np.arange(256.0)
            g = np.stack([np.interp(codes[:, c] / 257.0, grid, inv[c]) for c in range(3)], axis=1)
        else:
            g = inv[ch[None, :], codes]
        return g / np.asarray(times, dtype=np.float64)[order][k][:, None]

    fb = np.where(high, value(zs, first), value(zl, last))
    rad = np.where(empty, fb, radiance[ys, xs].astype(np.float64))
    all_high = np.all(empty & high, axis=1)
    rad[all_high] = rad[all_high].max(axis=1, keepdims=True)
    radiance[ys, xs] = rad.astype(radiance.dtype)
    flags[ys, xs] = (np.any(empty & high, axis=1) * 1 | np.any(empty & ~high, axis=1) * 2).astype(np.uint8)
