"""Tone mapping of radiance maps for display previews, on OpenCL.

Reinhard, Stark, Shirley & Ferwerda 2002, "Photographic Tone Reproduction for
Digital Images", SIGGRAPH: the global operator, eq. (1)-(4):

    Lavg = exp(mean(ln(delta + Lw)))
    Lm   = a * Lw / Lavg
    Ld   = Lm * (1 + Lm / Lwhite**2) / (1 + Lm)

with key ``a = 0.18`` and ``Lwhite`` the largest scaled luminance by default
(``Lwhite -> inf`` gives ``Lm / (1 + Lm)``). Colours keep their ratios
(scaled by ``Ld / Lw``) and are encoded with the sRGB transfer function.
"""

from __future__ import annotations

import math

import numpy as np
import pyopencl as cl

from .context import kernel, runtime


def log_average_luminance(radiance: np.ndarray, delta: float = 1e-6) -> tuple[float, float]:
    """(log-average, maximum) of Rec. 709 luminance over an H×W×3 float32 map, on OpenCL."""
    rt = runtime()
    rgb = np.ascontiguousarray(radiance, dtype=np.float32)
    npix = rgb.shape[0] * rgb.shape[1]
    mf = cl.mem_flags
    use = mf.USE_HOST_PTR if rt.is_cpu else mf.COPY_HOST_PTR
    ibuf = cl.Buffer(rt.context, mf.READ_ONLY | use, hostbuf=rgb)
    local = 64
    groups = 64
    psum = np.empty(groups, np.float32)
    pmax = np.empty(groups, np.float32)
    sbuf = cl.Buffer(rt.context, mf.WRITE_ONLY, psum.nbytes)
    mbuf = cl.Buffer(rt.context, mf.WRITE_ONLY, pmax.nbytes)
    knl = kernel("tonemap.cl", "log_lum_partial")
    knl.set_args(
        ibuf, np.int32(npix), np.float32(delta),
        sbuf, mbuf, cl.LocalMemory(4 * local), cl.LocalMemory(4 * local),
    )
    cl.enqueue_nd_range_kernel(rt.queue, knl, (groups * local,), (local,))
    cl.enqueue_copy(rt.queue, psum, sbuf)
    cl.enqueue_copy(rt.queue, pmax, mbuf).wait()
    return math.exp(float(psum.astype(np.float64).sum()) / npix), float(pmax.max())


def reinhard_global(
    radiance: np.ndarray, key: float = 0.18, white: float | None = None, delta: float = 1e-6
) -> np.ndarray:
    """8-bit sRGB preview (H×W×3 uint8) of a linear radiance map, Reinhard et al. 2002 global.

    ``white`` is the smallest luminance mapped to pure white, in the map's own
    units; ``None`` uses the map's maximum.
    """
    if radiance.ndim != 3 or radiance.shape[2] != 3:
        raise ValueError(f"expected an H×W×3 radiance map, got shape {radiance.shape}")
    rt = runtime()
    rgb = np.ascontiguousarray(radiance, dtype=np.float32)
    lavg, lmax = log_average_luminance(rgb, delta)
    scale = key / max(lavg, 1e-30)
    lwhite = scale * (lmax if white is None else white)
    inv_white2 = 1.0 / (lwhite * lwhite) if lwhite > 0 and math.isfinite(lwhite) else 0.0
    h, w = rgb.shape[:2]
    npix = h * w
    out = np.empty((h, w, 3), np.uint8)
    mf = cl.mem_flags
    use = mf.USE_HOST_PTR if rt.is_cpu else mf.COPY_HOST_PTR
    ibuf = cl.Buffer(rt.context, mf.READ_ONLY | use, hostbuf=rgb)
    obuf = cl.Buffer(rt.context, mf.WRITE_ONLY, out.nbytes)
    local = 64
    knl = kernel("tonemap.cl", "reinhard_global")
    knl.set_args(ibuf, np.int32(npix), np.float32(scale), np.float32(inv_white2), obuf)
    cl.enqueue_nd_range_kernel(rt.queue, knl, ((npix + local - 1) // local * local,), (local,))
    cl.enqueue_copy(rt.queue, out, obuf).wait()
    return out
