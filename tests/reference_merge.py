"""Float64 numpy reference of the Debevec & Malik merge that merge_cl runs on OpenCL.

Independent of the kernel's table layout: it evaluates eq. (6) of Debevec & Malik 1997
directly, with the same weightings and the same rule for pixels clipped in every frame.
"""

from __future__ import annotations

import numpy as np

from merge_cl.merge import frame_weight_tables


def _shifted(frame: np.ndarray, dx: int, dy: int) -> tuple[np.ndarray, np.ndarray]:
    """frame sampled at (x - dx, y - dy), with a validity mask (False outside the frame)."""
    h, w = frame.shape[:2]
    ys = np.arange(h)[:, None] - dy
    xs = np.arange(w)[None, :] - dx
    valid = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
    yc = np.clip(ys, 0, h - 1)
    xc = np.clip(xs, 0, w - 1)
    return frame[yc, xc], valid


def merge_reference(frames, times_s, inverse_response, offsets=None, weighting="hat_dt"):
    times = np.asarray(times_s, dtype=np.float64)
    inv = np.asarray(inverse_response, dtype=np.float64)
    n = len(frames)
    offsets = [(0, 0)] * n if offsets is None else offsets
    wt = frame_weight_tables(times, weighting)
    h, w = frames[0].shape[:2]
    is16 = frames[0].dtype == np.uint16
    sw = np.zeros((h, w, 3))
    sl = np.zeros((h, w, 3))
    codes = np.arange(256, dtype=np.float64)

    def lookup(k, samples):
        out_w = np.empty(samples.shape)
        out_l = np.empty(samples.shape)
        for c in range(3):
            z = samples[..., c].astype(np.float64)
            if is16:
                u = z / 257.0
                out_w[..., c] = np.interp(u, codes, wt[k])
                out_l[..., c] = np.log(np.interp(u, codes, inv[c])) - np.log(times[k])
            else:
                zi = samples[..., c].astype(np.intp)
                out_w[..., c] = wt[k][zi]
                out_l[..., c] = np.log(inv[c][zi]) - np.log(times[k])
        return out_w, out_l

    for k, (f, (dx, dy)) in enumerate(zip(frames, offsets)):
        s, valid = _shifted(f, int(dx), int(dy))
        wk, lk = lookup(k, s)
        wk = wk * valid[..., None]
        sw += wk
        sl += wk * lk
    with np.errstate(invalid="ignore", divide="ignore"):
        rad = np.exp(sl / sw)
    ks, kl = int(np.argmin(times)), int(np.argmax(times))
    s_short, _ = _shifted(frames[ks], *map(int, offsets[ks]))
    s_long, _ = _shifted(frames[kl], *map(int, offsets[kl]))
    scale = 257.0 if is16 else 1.0
    high = s_short.astype(np.float64) / scale >= 127.5
    _, l_short = lookup(ks, s_short)
    _, l_long = lookup(kl, s_long)
    fallback = np.where(high, np.exp(l_short), np.exp(l_long))
    empty = sw <= 0
    rad = np.where(empty, fallback, rad)
    flags = np.zeros((h, w), np.uint8)
    flags |= np.any(empty & high, axis=2).astype(np.uint8) * 1
    flags |= np.any(empty & ~high, axis=2).astype(np.uint8) * 2
    return rad, flags
