"""Ghost removal: regions whose frames disagree beyond the noise model, filled from one frame.

1. Detection (``ghost.cl``): per pixel, the noise-weighted variance of the
   exposure-normalised log radiances of the frames (Reinhard et al., *High
   Dynamic Range Imaging*, 2nd ed. 2010, sec. 5.4, "variance-based ghost
   detection"), as a reduced χ²: each sample's variance is the noise model's
   (shot, read, quantisation; :mod:`merge_cl.noise`) plus ``floor²`` for
   curve and alignment error, so a static pixel scores about 1.
2. Scale: where the noise model under-describes the data (JPEG artefacts, a
   curve a few per cent off, film grain: the real brackets' static pixels
   score a median of 6–15, not ~1), the statistic is divided by its own lower
   quartile over the frame relative to a static bracket's
   (:data:`STATIC_QUARTILE`) — a robust estimate of the variance the model
   misses, valid while ghosts cover less than three quarters of the pixels
   that have a statistic; never below 1, so a model that holds is used as it
   is.
3. Mask: χ²/dof above ``threshold``; a 3×3 opening removes isolated noise
   hits, a dilation by ``dilate`` px closes the object and covers its edges;
   connected regions (``cv2.connectedComponentsWithStats``) smaller than
   ``min_area`` px are dropped.
4. Fill: each region takes the radiance of the single best-exposed frame —
   among the frames usable (unclipped, covering) on at least 98 % of the
   region, the one with the most noise-model information summed over it —
   blended into the merge in the log domain with a Gaussian feather of
   ``feather`` px outside the region (weight 1 inside), so no seam shows.
   Where that frame is clipped or does not cover a pixel, the merge is kept.

Choices where the issue is silent: threshold 16 (4σ: with ~10⁶ pixels a 3σ
rule flags thousands of static pixels), floor 0.03 (3 % curve error),
dilation 4 px, feather 6 px, minimum region 48 px.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import logging

import cv2
import numpy as np
import pyopencl as cl

from .context import kernel, runtime
from .noise import NoiseModel, noise_weight_tables

log = logging.getLogger("hdrcap.ghost")

MAX_FRAMES = 32

STATIC_QUARTILE = 1.0
"""Lower quartile of the statistic over a static bracket whose noise model holds: 0.35–1.02 on the simulated
camera (filmic, srgb, gamma and linear curves; 3, 5 and 7 frames 4, 1 and 2 stops apart), the max over three
channels of a reduced χ² (median 0.5–1.7)."""


@dataclass(frozen=True)
class GhostResult:
    """radiance: H×W×3 float32 with ghosts replaced; mask: H×W bool (the filled regions);
    stat: H×W float32 reduced χ² (-1: no channel with two usable frames); sources: per region (label 1…), the frame index used;
    variance_scale: the factor the statistic was divided by (:func:`variance_scale`, 1 when the
    noise model describes the bracket)."""

    radiance: np.ndarray
    mask: np.ndarray
    stat: np.ndarray
    sources: list[int]
    variance_scale: float = 1.0


def variance_scale(stat: np.ndarray) -> float:
    """How much more the frames of a bracket disagree than its noise model allows, ``>= 1``.

    The lower quartile of ``stat`` over the pixels that have one (the kernel writes -1 where no
    channel has two usable frames; frames that agree exactly score 0) divided by
    :data:`STATIC_QUARTILE`, at least 1. A robust scale estimate: a moving object covering up to
    three quarters of those pixels leaves the quartile on static ones (the median failed from 30 %
    on), as for a noise level read off the data when the camera is not calibrated (Hanji et al.,
    "Noise-aware merging of high dynamic range image stacks without camera calibration", ECCV W 2020).
    """
    have = stat[stat >= 0]
    if have.size == 0:
        return 1.0
    return max(1.0, float(np.quantile(have, 0.25)) / STATIC_QUARTILE)


def _weight_tables(frames, inv, white, cutoff, noise) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-variance tables of ln E (n×3×256) and the 16-bit index scale per channel."""
    if frames[0].dtype == np.uint8:
        return noise_weight_tables(inv, white, cutoff, noise), np.ones(3)
    # 16-bit: the table spans 0..white in 256 nodes
    n = len(frames)
    out = np.zeros((n, 3, 256))
    grid = np.arange(256.0)
    for c in range(3):
        v = grid * white[c] / 255.0
        g = np.interp(v / 257.0, grid, inv[c])
        s = g / np.interp(white[c] / 257.0, grid, inv[c])
        q = 1.0 / (12.0 * float(white[c]) ** 2)
        ok = (v > 0) & (v < cutoff[c])
        for k, m in enumerate(noise):
            out[k, c] = np.where(ok, s**2 / (m.variance(s) + q), 0.0)
    return out, 255.0 / white.astype(np.float64)


_lock = threading.Lock()


def ghost_statistic(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    inv: np.ndarray,
    offsets: np.ndarray,
    white: np.ndarray,
    cutoff: np.ndarray,
    noise: Sequence[NoiseModel],
    floor: float = 0.03,
) -> np.ndarray:
    """Per-pixel reduced χ² of the frames' log radiances (H×W float32), on OpenCL."""
    rt = runtime()
    is16 = frames[0].dtype == np.uint16
    h, w = frames[0].shape[:2]
    n = len(frames)
    if is16:
        tab = inv[None, :, :] / times[:, None, None]
    else:
        tab = np.log(inv)[None, :, :] - np.log(times)[:, None, None]
    wt, us = _weight_tables(frames, inv, white, cutoff, noise)
    stat = np.empty((h, w), np.float32)
    mf = cl.mem_flags
    ctx = rt.context
    ro = mf.READ_ONLY | mf.COPY_HOST_PTR
    use = mf.USE_HOST_PTR if rt.is_cpu else mf.COPY_HOST_PTR
    fhost = [np.ascontiguousarray(f) for f in frames]
    fb = [cl.Buffer(ctx, mf.READ_ONLY | use, hostbuf=f) for f in fhost]
    sbuf = cl.Buffer(ctx, mf.WRITE_ONLY, stat.nbytes)
    knl = kernel("ghost.cl", "ghost_stat", f"-DMAX_FRAMES={MAX_FRAMES}" + (" -DIS16" if is16 else ""))
    host = [np.ascontiguousarray(offsets, dtype=np.int32), np.ascontiguousarray(tab, dtype=np.float32),
            np.ascontiguousarray(wt, dtype=np.float32)]
    obuf, tbuf, wbuf = (cl.Buffer(ctx, ro, hostbuf=a) for a in host)  # kept alive until the copy below
    knl.set_args(
        *(fb + [fb[0]] * (MAX_FRAMES - n)),
        np.int32(n), np.int32(w), np.int32(h),
        obuf, tbuf, wbuf,
        *(np.float32(u) for u in us),
        np.float32(floor * floor),
        sbuf,
    )
    lx = 64 if w >= 64 else w
    with _lock:
        cl.enqueue_nd_range_kernel(rt.queue, knl, ((w + lx - 1) // lx * lx, h), (lx, 1))
        cl.enqueue_copy(rt.queue, stat, sbuf).wait()
    return stat


def _frame_radiance(frame, k, times, inv, offset, ys: slice, xs: slice, white, cutoff):
    """Radiance from frame k alone on a window of output pixels, and where it is usable."""
    h, w = frame.shape[:2]
    yy = np.arange(ys.start, ys.stop)[:, None] - offset[1]
    xx = np.arange(xs.start, xs.stop)[None, :] - offset[0]
    inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
    z = frame[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)]
    grid = np.arange(256.0)
    e = np.empty(z.shape, np.float64)
    for c in range(3):
        zc = z[..., c]
        g = inv[c][zc] if frame.dtype == np.uint8 else np.interp(zc / 257.0, grid, inv[c])
        e[..., c] = g / times[k]
    usable = inside[..., None] & (z > 0) & (z < np.asarray(cutoff)[None, None, :])
    return e, np.all(usable, axis=2)


def remove_ghosts(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    inv: np.ndarray,
    offsets: np.ndarray,
    radiance: np.ndarray,
    white: np.ndarray,
    cutoff: np.ndarray,
    noise: Sequence[NoiseModel],
    threshold: float = 16.0,
    floor: float = 0.03,
    dilate: int = 4,
    feather: float = 6.0,
    min_area: int = 48,
) -> GhostResult:
    """Detect ghosts and fill each region from its best-exposed frame (see the module docstring).

    ``radiance`` is the merge of the same input; a new array is returned.
    """
    times = np.asarray(times, np.float64)
    inv = np.asarray(inv, np.float64)
    offs = np.asarray(offsets, np.int64).reshape(-1, 2)
    stat = ghost_statistic(frames, times, inv, offs, white, cutoff, noise, floor)
    scale = variance_scale(stat)
    if scale > 1.0:
        log.info("ghost detection: the frames disagree %.1fx more than the noise model allows on the quietest "
                 "pixels (lower quartile); threshold scaled to match", scale)
    raw = (stat > threshold * scale).astype(np.uint8)
    raw = cv2.morphologyEx(raw, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    if dilate > 0:
        raw = cv2.dilate(raw, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate + 1, 2 * dilate + 1)))
    nlab, labels, stats, _ = cv2.connectedComponentsWithStats(raw, connectivity=8)
    out = np.array(radiance, dtype=np.float32, copy=True)
    mask = np.zeros(raw.shape, bool)
    sources: list[int] = []
    h, w = raw.shape
    wt, us = _weight_tables(frames, inv, white, cutoff, noise)
    pad = int(np.ceil(3 * feather))
    for lab in range(1, nlab):
        x0, y0, bw, bh, area = (int(v) for v in stats[lab])
        if area < min_area:
            continue
        ys = slice(max(0, y0 - pad), min(h, y0 + bh + pad))
        xs = slice(max(0, x0 - pad), min(w, x0 + bw + pad))
        region = labels[ys, xs] == lab
        best_k, best_info, best = -1, (-1.0, -1.0), None
        for k, f in enumerate(frames):
            e, usable = _frame_radiance(f, k, times, inv, offs[k], ys, xs, white, cutoff)
            yy = np.arange(ys.start, ys.stop)[:, None] - offs[k][1]
            xx = np.arange(xs.start, xs.stop)[None, :] - offs[k][0]
            z = f[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)]
            if f.dtype == np.uint8:
                info = sum(wt[k, c][z[..., c]] for c in range(3))
            else:
                info = sum(np.interp(z[..., c] * us[c], np.arange(256.0), wt[k, c]) for c in range(3))
            total = float(np.sum(np.where(region & usable, info, 0.0)))
            share = float(np.count_nonzero(region & usable)) / float(np.count_nonzero(region))
            score = (min(share, 0.98), total)  # usable over (nearly) the whole region first, then information
            if best is None or score > best_info:
                best_k, best_info, best = k, score, (e, usable)
        e, usable = best
        alpha = cv2.GaussianBlur(region.astype(np.float32), (0, 0), feather) if feather > 0 else region.astype(np.float32)
        alpha = np.maximum(alpha * 2.0, region).clip(0.0, 1.0)  # 1 inside, falls to 0 over ~feather px
        alpha = np.where(usable, alpha, 0.0)[..., None]
        merged = out[ys, xs].astype(np.float64)
        blended = np.exp(alpha * np.log(np.maximum(e, 1e-30)) + (1.0 - alpha) * np.log(merged))
        out[ys, xs] = blended.astype(np.float32)
        mask[ys, xs] |= region
        sources.append(best_k)
    return GhostResult(out, mask, stat, sources, scale)
