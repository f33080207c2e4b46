"""Float64 numpy references of the tone mappers in :mod:`merge_cl.tonemap` (the kernels must match them).

Each function follows the same equations, parameter defaults and discretisation
as the OpenCL path (documented in ``merge_cl/tonemap.py``), in float64 and with
scipy doing the filtering, so a disagreement points at the kernels. Outputs are
display values in [0, 1] before the sRGB encoding (``encode_srgb8`` gives the
8-bit image) so tests can compare in float and in 8-bit levels.

``bilateral_brute_force`` is the exact (O(N·r²)) bilateral filter, Tomasi &
Manduchi 1998, that the grid approximation is compared with on small images.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

LUM_709 = np.array([0.2126, 0.7152, 0.0722])
DURAND_WEIGHTS = np.array([20.0, 40.0, 1.0]) / 61.0


def luminance(rgb: np.ndarray) -> np.ndarray:
    return np.maximum(np.asarray(rgb, np.float64), 0.0) @ LUM_709


def encode_srgb8(display_rgb: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 transfer function, then round to 8 bits."""
    v = np.clip(display_rgb, 0.0, 1.0)
    s = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1 / 2.4) - 0.055)
    return np.floor(255.0 * s + 0.5).astype(np.uint8)


def _apply_ratio(rgb: np.ndarray, lw: np.ndarray, ld: np.ndarray) -> np.ndarray:
    k = np.where(lw > 0, ld / np.where(lw > 0, lw, 1.0), 0.0)
    return np.maximum(np.asarray(rgb, np.float64), 0.0) * k[..., None]


def reinhard_global(rgb: np.ndarray, key: float = 0.18, white: float | None = None, delta: float = 1e-6) -> np.ndarray:
    """Reinhard et al. 2002, eq. (1)-(4)."""
    lw = luminance(rgb)
    lavg = math.exp(float(np.mean(np.log(delta + lw))))
    scale = key / lavg
    lwhite = scale * (lw.max() if white is None else white)
    lm = scale * lw
    ld = lm * (1 + lm / lwhite**2) / (1 + lm)
    return _apply_ratio(rgb, lw, ld)


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian, truncated at 3σ, edges clamped (scipy's 'nearest')."""
    out = ndimage.gaussian_filter1d(img, sigma, axis=1, mode="nearest", truncate=3.0)
    return ndimage.gaussian_filter1d(out, sigma, axis=0, mode="nearest", truncate=3.0)


def reinhard_local(
    rgb: np.ndarray, key: float = 0.18, phi: float = 8.0, epsilon: float = 0.05,
    scales: int = 8, ratio: float = 1.6, delta: float = 1e-6,
) -> np.ndarray:
    """Reinhard et al. 2002 dodging and burning, eq. (5)-(9).

    s_i = ratio**i (i = 0..scales-1); V1(s) is Lm blurred with σ = α1·s/√2,
    α1 = 1/(2√2), i.e. σ = s/4, and V2(s) = V1(ratio·s) (α2 = 1.6 α1).
    s_m is the largest scale with |V(s)| < ε among the scales below the first
    one that fails (the smallest scale when even it fails).
    """
    lw = luminance(rgb)
    lavg = math.exp(float(np.mean(np.log(delta + lw))))
    lm = key / lavg * lw
    blurred = [gaussian_blur(lm, ratio**i / 4.0) for i in range(scales + 1)]
    chosen = blurred[0].copy()
    done = np.zeros(lm.shape, bool)
    for i in range(scales):
        s = ratio**i
        v1, v2 = blurred[i], blurred[i + 1]
        v = (v1 - v2) / (2.0**phi * key / (s * s) + v1)
        ok = ~done & (np.abs(v) < epsilon)
        chosen[ok] = v1[ok]
        done |= ~ok
    ld = lm / (1.0 + chosen)
    return _apply_ratio(rgb, lw, ld)


def drago(rgb: np.ndarray, bias: float = 0.85, ld_max: float = 100.0, delta: float = 1e-6) -> np.ndarray:
    """Drago et al. 2003, eq. (4): adaptive logarithmic mapping.

    Lw is world luminance over its log-average (the world adaptation);
    Ld = (Ldmax/100) / log10(Lwmax + 1) · ln(Lw + 1) / ln(2 + 8 (Lw/Lwmax)^(ln b / ln 0.5)).
    """
    y = luminance(rgb)
    lwa = math.exp(float(np.mean(np.log(delta + y))))
    lw = y / lwa
    lwmax = lw.max()
    p = math.log(bias) / math.log(0.5)
    ld = (ld_max / 100.0) / (math.log1p(lwmax) / math.log(10.0)) * np.log1p(lw) / np.log(2.0 + 8.0 * np.power(lw / lwmax, p))
    return _apply_ratio(rgb, y, ld)


def bilateral_brute_force(img: np.ndarray, sigma_space: float, sigma_range: float) -> np.ndarray:
    """Exact bilateral filter (Gaussian spatial and range kernels, window 3σ_s, edges excluded)."""
    img = np.asarray(img, np.float64)
    h, w = img.shape
    r = int(math.ceil(3 * sigma_space))
    num = np.zeros_like(img)
    den = np.zeros_like(img)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ws = math.exp(-(dx * dx + dy * dy) / (2 * sigma_space**2))
            if ws < 1e-6:
                continue
            ys, yd = slice(max(0, -dy), min(h, h - dy)), slice(max(0, dy), min(h, h + dy))
            xs, xd = slice(max(0, -dx), min(w, w - dx)), slice(max(0, dx), min(w, w + dx))
            nb = img[yd, xd]
            wt = ws * np.exp(-((nb - img[ys, xs]) ** 2) / (2 * sigma_range**2))
            num[ys, xs] += wt * nb
            den[ys, xs] += wt
    return num / den


def grid_steps(shape: tuple[int, int], sigma_space: float | None, sigma_range: float) -> tuple[float, int, float]:
    """(σ_s in px, spatial cell in px, range cell) exactly as merge_cl.tonemap chooses them."""
    ss = 0.02 * max(shape) if sigma_space is None else float(sigma_space)
    return ss, max(1, int(round(ss / 2.0))), sigma_range / 2.0


def grid_dims(shape: tuple[int, int], cell: int, z_extent: float) -> tuple[int, int, int]:
    """Grid size: every slice coordinate (x/cell, y/cell, (v-vmin)/cr) falls inside, no clamping."""
    h, w = shape
    return (w - 1) // cell + 2, (h - 1) // cell + 2, int(math.floor(z_extent)) + 2


def bilateral_grid(img: np.ndarray, sigma_space: float, sigma_range: float) -> np.ndarray:
    """Bilateral grid (Chen, Paris & Durand 2007), same discretisation as the kernels.

    Nearest-cell splat of (v, 1) with spatial cell ``round(σ_s/2)`` px and range
    cell σ_r/2, a separable Gaussian blur of the grid (σ in cells, truncated at
    3σ, zero outside) and a trilinear slice; result = Σwv / Σw.
    """
    img = np.asarray(img, np.float64)
    h, w = img.shape
    _, cs, cr = grid_steps((h, w), sigma_space, sigma_range)
    vmin = img.min()
    gx = (np.arange(w) + cs // 2) // cs
    gy = (np.arange(h) + cs // 2) // cs
    gz = np.floor((img - vmin) / cr + 0.5).astype(np.int64)
    nx, ny, nz = grid_dims((h, w), cs, (img.max() - vmin) / cr)
    idx = (gy[:, None] * nx + gx[None, :]) * nz + gz
    wv = np.bincount(idx.ravel(), weights=img.ravel(), minlength=nx * ny * nz).reshape(ny, nx, nz)
    wt = np.bincount(idx.ravel(), minlength=nx * ny * nz).astype(np.float64).reshape(ny, nx, nz)
    sig = (sigma_space / cs, sigma_space / cs, sigma_range / cr)
    for axis, s in enumerate(sig):
        wv = ndimage.gaussian_filter1d(wv, s, axis=axis, mode="constant", cval=0.0, truncate=3.0)
        wt = ndimage.gaussian_filter1d(wt, s, axis=axis, mode="constant", cval=0.0, truncate=3.0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    coords = np.stack([yy / cs, xx / cs, (img - vmin) / cr])
    num = ndimage.map_coordinates(wv, coords, order=1, mode="nearest")
    den = ndimage.map_coordinates(wt, coords, order=1, mode="nearest")
    return np.where(den > 1e-12, num / np.where(den > 1e-12, den, 1.0), img)


def durand(
    rgb: np.ndarray, contrast: float = 5.0, sigma_space: float | None = None, sigma_range: float = 0.4,
    brute_force: bool = False, delta: float = 1e-6,
) -> np.ndarray:
    """Durand & Dorsey 2002: base = bilateral(log10 I), detail = log10 I − base, I = (20R+40G+B)/61.

    log10 Iout = (base − max base)·log10(contrast)/(max base − min base) + detail,
    colours keep their ratios to I.
    """
    rgbp = np.maximum(np.asarray(rgb, np.float64), 0.0)
    inten = rgbp @ DURAND_WEIGHTS
    logi = np.log10(inten + delta)
    ss, _, _ = grid_steps(logi.shape, sigma_space, sigma_range)
    base = bilateral_brute_force(logi, ss, sigma_range) if brute_force else bilateral_grid(logi, ss, sigma_range)
    bmin, bmax = base.min(), base.max()
    factor = math.log10(contrast) / max(bmax - bmin, 1e-6)
    out = np.power(10.0, (base - bmax) * factor + (logi - base))
    k = out / (inten + delta)
    return rgbp * k[..., None]
