"""Durand & Dorsey 2002 bilateral tone mapping, on OpenCL, with a bilateral-grid filter.

Durand & Dorsey 2002, "Fast Bilateral Filtering for the Display of
High-Dynamic-Range Images", SIGGRAPH, section 6:

    I       = (20 R + 40 G + B) / 61,   v = log10(I + δ)
    base    = bilateral(v; σ_s = 2 % of the image's larger side, σ_r = 0.4)
    detail  = v − base
    log10 I' = (base − max base) · log10(contrast) / (max base − min base) + detail   (contrast = 5)
    RGB'    = RGB · I' / I

The bilateral filter is approximated by the bilateral grid (Chen, Paris &
Durand 2007, "Real-time Edge-Aware Image Processing with the Bilateral Grid";
Paris & Durand 2006): nearest-cell splat of (v, 1) into a grid of spatial cell
``round(σ_s / 2)`` px and range cell ``σ_r / 2``, a separable Gaussian blur of
the grid (σ = σ_s / cell and 2 cells, truncated at 3σ), and a trilinear slice.
Sampling at half the sigmas (Chen et al. sample at the sigmas) lowers the
approximation error for a grid that is still tiny (12 MP window scene, 9
decades: ~100×77×48 cells). Against the exact brute-force filter
(tests/reference_tonemap.py, 128×96 window scene, σ_s = 6 px) the base layer
differs by 0.003 log10 units on average, 0.02 at the 99th percentile, 0.06 at
worst (a plain Gaussian: 0.33 on average); the 8-bit result by 0.5 levels on
average, 3 at the 99th percentile (tests/merge_cl/test_tonemap.py bounds these).
Choices where the paper is silent: the offset δ = 1e-6 keeps black pixels
finite; the absolute scale puts the brightest base at display white; sRGB
encoding as the other hdrcap operators.
"""

from __future__ import annotations

import math

import numpy as np
import pyopencl as cl

from .tonemap_common import (
    check_radiance, const_buffer, device_buffer, encode_srgb8, gaussian_taps, in_buffer, launch, minmax,
    read_float,
)

_CL = "tonemap_durand.cl"


def grid_steps(shape: tuple[int, int], sigma_space: float | None, sigma_range: float) -> tuple[float, int, float]:
    """(σ_s in px, spatial cell in px, range cell) for an H×W image."""
    ss = 0.02 * max(shape) if sigma_space is None else float(sigma_space)
    return ss, max(1, int(round(ss / 2.0))), sigma_range / 2.0


#: The bilateral grid's size limit (two grids of this many bytes are allocated).
MAX_GRID_BYTES = 1 << 30


def _check_sigmas(sigma_space: float | None, sigma_range: float) -> None:
    if sigma_space is not None and not sigma_space > 0:
        raise ValueError(f"sigma_space must be > 0 pixels, got {sigma_space}")
    if not sigma_range > 0:
        raise ValueError(f"sigma_range must be > 0 (log10 units), got {sigma_range}")


def _bilateral_grid_buf(v: cl.Buffer, shape: tuple[int, int], sigma_space: float, sigma_range: float) -> cl.Buffer:
    """Bilateral-grid filter of a float32 device image ``v`` (H×W); returns a new device image."""
    h, w = shape
    npix = h * w
    _, cell, cr = grid_steps(shape, sigma_space, sigma_range)
    vmin, vmax = minmax(v, npix)
    nx, ny, nz = (w - 1) // cell + 2, (h - 1) // cell + 2, int(math.floor((vmax - vmin) / cr)) + 2
    ncell = nx * ny * nz
    if 8 * ncell > MAX_GRID_BYTES:
        raise ValueError(f"bilateral grid of {nx}×{ny}×{nz} cells ({8 * ncell / 2**30:.1f} GiB) for sigma_space "
                         f"{sigma_space:g} px, sigma_range {sigma_range:g}: the range step is too fine for this map's "
                         f"log range {vmax - vmin:.3g} (at most {MAX_GRID_BYTES // 2**20} MiB)")
    grid, tmp = device_buffer(8 * ncell), device_buffer(8 * ncell)
    inv_cr = np.float32(1.0 / cr)
    launch(_CL, "grid_splat", (nx, ny), v, np.int32(w), np.int32(h), np.int32(cell), np.int32(nx),
           np.int32(ny), np.int32(nz), np.float32(vmin), inv_cr, grid)
    # axes of the (ny, nx, nz) grid: y (stride nx*nz), x (stride nz), z (stride 1)
    for length, stride, sigma in ((ny, nx * nz, sigma_space / cell), (nx, nz, sigma_space / cell),
                                  (nz, 1, sigma_range / cr)):
        taps, r = gaussian_taps(sigma)
        launch(_CL, "grid_blur", (ncell,), grid, tmp, np.int32(ncell), np.int32(length), np.int32(stride),
               const_buffer(taps), np.int32(r))
        grid, tmp = tmp, grid
    base = device_buffer(4 * npix)
    launch(_CL, "durand_slice", (w, h), v, grid, np.int32(w), np.int32(h), np.int32(cell), np.int32(nx),
           np.int32(ny), np.int32(nz), np.float32(vmin), inv_cr, base)
    return base


def bilateral_grid(image: np.ndarray, sigma_space: float, sigma_range: float) -> np.ndarray:
    """Bilateral-grid approximation of the bilateral filter of an H×W float image (float32 out)."""
    _check_sigmas(sigma_space, sigma_range)
    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"expected a non-empty H×W image, got shape {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError("image has NaN or infinite values")
    return read_float(_bilateral_grid_buf(in_buffer(img), img.shape, sigma_space, sigma_range), img.shape)


def durand(
    radiance: np.ndarray, contrast: float = 5.0, sigma_space: float | None = None, sigma_range: float = 0.4,
    delta: float = 1e-6,
) -> np.ndarray:
    """8-bit sRGB preview (H×W×3 uint8) of a linear radiance map, Durand & Dorsey 2002.

    ``sigma_space`` in pixels (default 2 % of the larger side), ``sigma_range``
    in log10 units, ``contrast`` the base layer's target contrast ratio.
    """
    _check_sigmas(sigma_space, sigma_range)
    if not contrast > 1:
        raise ValueError(f"contrast must be > 1, got {contrast}")
    rgb = check_radiance(radiance)
    h, w = rgb.shape[:2]
    npix = h * w
    ss, _, _ = grid_steps((h, w), sigma_space, sigma_range)
    rgb_buf = in_buffer(rgb)
    logi = device_buffer(4 * npix)
    launch(_CL, "log_intensity", (npix,), rgb_buf, np.int32(npix), np.float32(delta), logi)
    base = _bilateral_grid_buf(logi, (h, w), ss, sigma_range)
    bmin, bmax = minmax(base, npix)
    factor = math.log10(contrast) / max(bmax - bmin, 1e-6)
    k = device_buffer(4 * npix)
    launch(_CL, "durand_scale", (npix,), base, np.int32(npix), np.float32(bmax), np.float32(factor), k)
    return encode_srgb8(rgb_buf, k, (h, w))
