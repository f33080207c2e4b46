"""Float64 numpy reference of the radiance merge that merge_cl runs on OpenCL.

Independent of the kernel's table layout: it evaluates eq. (6) of Debevec & Malik 1997
directly per pixel, with the weights written out from their definitions (hat, hat × Δt,
inverse variance s² / (gain·s + read² + Δs²/12)), the white-level cut-off, the
saturation guard and the rules for pixels clipped in every frame. White levels,
cut-offs and the noise model are inputs (by default those the merge itself chose,
from ``merge_cl.noise``), so the comparison checks the kernel, not the estimators.
"""

from __future__ import annotations

import numpy as np

from merge_cl.noise import NoiseModel

GUARD_FACTOR = 1e-4


def _shifted(frame: np.ndarray, dx: int, dy: int) -> tuple[np.ndarray, np.ndarray]:
    """frame sampled at (x - dx, y - dy), with a validity mask (False outside the frame)."""
    h, w = frame.shape[:2]
    ys = np.arange(h)[:, None] - dy
    xs = np.arange(w)[None, :] - dx
    valid = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
    yc = np.clip(ys, 0, h - 1)
    xc = np.clip(xs, 0, w - 1)
    return frame[yc, xc], valid


def _g(inv_c: np.ndarray, z: np.ndarray, is16: bool) -> np.ndarray:
    if is16:
        return np.interp(np.asarray(z, np.float64) / 257.0, np.arange(256.0), inv_c)
    return inv_c[np.asarray(z, np.intp)]


def merge_reference(frames, times_s, inverse_response, offsets=None, weighting="noise",
                    white=None, cutoff=None, noise=None, guard=True, coverage=None, floor=None):
    """Returns (radiance float64 H×W×3, flags uint8 H×W).

    ``white``, ``cutoff``: per-channel codes; ``noise``: NoiseModel or one per frame.
    Defaults are taken from a merge_cl plan of the same input (detection only).
    ``coverage``: optional H×W bool per frame; an uncovered sample has no weight
    (whatever its code) and the clipped-everywhere rule takes the shortest / longest
    *covering* frame (a pixel no frame covers: the longest frame's code 0, flagged low).
    ``floor``: optional per-channel lowest code with weight (a curve's measured range).
    """
    from merge_cl.merge import plan_merge

    times = np.asarray(times_s, dtype=np.float64)
    inv = np.asarray(inverse_response, dtype=np.float64)
    n = len(frames)
    offsets = [(0, 0)] * n if offsets is None else [tuple(map(int, o)) for o in offsets]
    if white is None or cutoff is None or noise is None:
        plan = plan_merge(frames, times, inv, np.asarray(offsets), weighting, noise, white)
        white = plan.white if white is None else white
        cutoff = plan.cutoff if cutoff is None else cutoff
        noise = plan.noise if noise is None else noise
    white = np.asarray(white, np.int64)
    cutoff = np.asarray(cutoff, np.int64)
    models = [noise] * n if isinstance(noise, NoiseModel) else list(noise)
    h, w = frames[0].shape[:2]
    is16 = frames[0].dtype == np.uint16
    hat_s = np.ones(n) if weighting == "hat" else times / times.max()

    def sample(k, est=None):
        s, valid = _shifted(frames[k], *offsets[k])
        z = s.astype(np.int64)
        lin = np.stack([_g(inv[c], z[..., c], is16) for c in range(3)], axis=-1)  # g(z)
        wk = np.zeros((h, w, 3))
        for c in range(3):
            zc = z[..., c]
            ok = (zc > 0) & (zc < cutoff[c]) & (zc >= (0 if floor is None else floor[c]))
            if weighting == "noise":
                gw = float(_g(inv[c], np.array([white[c]]), is16)[0])
                sig = lin[..., c] / gw
                if is16:
                    q = 1.0 / (12.0 * float(white[c]) ** 2)
                else:
                    # central difference of g (one-sided at the ends), as a fraction of g(white)
                    zp, zm = np.minimum(zc + 1, 255), np.maximum(zc - 1, 0)
                    q = ((inv[c][zp] - inv[c][zm]) / (zp - zm) / gw) ** 2 / 12.0
                if est is not None:  # later passes: the signal predicted by the previous estimate
                    sig = est[..., c] * times[k] / gw
                var = models[k].gain * sig + models[k].read ** 2 + q
                wc = sig**2 / var
            elif is16:
                u = zc * (255.0 / white[c])
                wc = hat_s[k] * np.minimum(u, 255.0 - u)
            else:
                wc = hat_s[k] * np.where(zc <= 127, zc, 255 - zc).astype(np.float64)
            wk[..., c] = np.where(ok, wc, 0.0)
        e = lin / times[k]
        # state: 0 code 0, 1 usable, 2 cut off
        st = np.where(z == 0, 0, np.where(z >= cutoff[None, None, :], 2, 1))
        if coverage is not None:
            valid = valid & np.asarray(coverage[k], bool)
            st = np.where(valid[..., None], st, 0)
        return wk * valid[..., None], e, st, valid

    n_pass = 2 if weighting == "noise" else 1  # merge_cl.merge.NOISE_PASSES (Granados et al. 2010)
    est = None
    for _ in range(n_pass):
        sw = np.zeros((h, w, 3))
        sl = np.zeros((h, w, 3))
        prev = None
        for k in np.argsort(times, kind="stable"):
            wk, e, st, valid = sample(int(k), est)
            if guard and prev is not None:
                pe, pst, pvalid = prev
                g_cut = np.array([_g(inv[c], np.array([cutoff[c]]), is16)[0] for c in range(3)]) / times[k]
                predicted = np.any((pst == 2) | ((pst == 1) & (pe >= g_cut)), axis=2) & pvalid
                wk = wk * np.where(predicted, GUARD_FACTOR, 1.0)[..., None]
            sw += wk
            sl += wk * np.log(e)
            prev = (e, st, valid)
        with np.errstate(invalid="ignore", divide="ignore"):
            est = np.where(sw > 0, np.exp(sl / np.where(sw > 0, sw, 1.0)), 0.0)
    rad = np.where(sw > 0, est, np.nan)
    scale = 257.0 if is16 else 1.0
    if coverage is None:
        ks, kl = int(np.argmin(times)), int(np.argmax(times))
        s_short, _ = _shifted(frames[ks], *offsets[ks])
        s_long, _ = _shifted(frames[kl], *offsets[kl])
        high = s_short.astype(np.float64) / scale >= 127.5
        e_short = np.stack([_g(inv[c], s_short[..., c], is16) for c in range(3)], -1) / times[ks]
        e_long = np.stack([_g(inv[c], s_long[..., c], is16) for c in range(3)], -1) / times[kl]
    else:  # the shortest and the longest frame that cover each pixel, pixel by pixel
        order = [int(k) for k in np.argsort(times, kind="stable")]
        z_s = np.zeros((h, w, 3)); t_s = np.full((h, w), times[order[-1]]); found_s = np.zeros((h, w), bool)
        z_l = np.zeros((h, w, 3)); t_l = np.full((h, w), times[order[-1]]); found_l = np.zeros((h, w), bool)
        for k in order:
            cov = np.asarray(coverage[k], bool) & ~found_s
            z_s[cov], t_s[cov], found_s = frames[k][cov], times[k], found_s | cov
        for k in order[::-1]:
            cov = np.asarray(coverage[k], bool) & ~found_l
            z_l[cov], t_l[cov], found_l = frames[k][cov], times[k], found_l | cov
        high = (z_s / scale >= 127.5) & found_s[..., None]
        e_short = np.stack([_g(inv[c], z_s[..., c], is16) for c in range(3)], -1) / t_s[..., None]
        e_long = np.stack([_g(inv[c], z_l[..., c], is16) for c in range(3)], -1) / t_l[..., None]
    fallback = np.where(high, e_short, e_long)
    empty = sw <= 0
    rad = np.where(empty, fallback, rad)
    all_high = np.all(empty & high, axis=2)
    rad[all_high] = rad[all_high].max(axis=1, keepdims=True)
    flags = np.zeros((h, w), np.uint8)
    flags |= np.any(empty & high, axis=2).astype(np.uint8) * 1
    flags |= np.any(empty & ~high, axis=2).astype(np.uint8) * 2
    return rad, flags
