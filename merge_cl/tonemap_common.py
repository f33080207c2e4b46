"""Buffers, launches and reductions shared by the tone mappers (``tonemap*.py``).

Every operator computes a per-pixel colour scale ``k = Ld / Lw`` on the
device and :func:`encode_srgb8` turns ``k · max(rgb, 0)`` into 8-bit sRGB
(IEC 61966-2-1) with ``tonemap.cl``'s ``scale_to_srgb8``. Reductions run as
per-work-group partials on the device; the host only folds the 64 partials.
"""

from __future__ import annotations

import math

import numpy as np
import pyopencl as cl

from .context import kernel, runtime

_GROUPS = 64
_LOCAL = 64


def check_radiance(radiance: np.ndarray) -> np.ndarray:
    """The map as C-contiguous float32 H×W×3; ValueError naming what is wrong otherwise."""
    arr = np.asarray(radiance)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"expected an H×W×3 radiance map, got shape {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"radiance map is empty (shape {arr.shape})")
    rgb = np.ascontiguousarray(arr, dtype=np.float32)
    bad = rgb.size - int(np.count_nonzero(np.isfinite(rgb)))
    if bad:
        raise ValueError(f"radiance map has {bad} NaN or infinite value(s)")
    return rgb


def in_buffer(arr: np.ndarray) -> cl.Buffer:
    """Read-only device view of a host array (zero-copy on CPU devices)."""
    rt = runtime()
    mf = cl.mem_flags
    use = mf.USE_HOST_PTR if rt.is_cpu else mf.COPY_HOST_PTR
    return cl.Buffer(rt.context, mf.READ_ONLY | use, hostbuf=arr)


def device_buffer(nbytes: int) -> cl.Buffer:
    return cl.Buffer(runtime().context, cl.mem_flags.READ_WRITE, max(int(nbytes), 4))


def const_buffer(values: np.ndarray) -> cl.Buffer:
    rt = runtime()
    mf = cl.mem_flags
    return cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(values, np.float32))


def launch(cl_file: str, name: str, global_size: tuple[int, ...], *args) -> None:
    """Enqueue ``name`` over ``global_size`` (kernels guard their own bounds)."""
    knl = kernel(cl_file, name)
    knl.set_args(*args)
    cl.enqueue_nd_range_kernel(runtime().queue, knl, global_size, None)


def gaussian_taps(sigma: float, truncate: float = 3.0) -> tuple[np.ndarray, int]:
    """Normalised Gaussian taps and radius, built as ``scipy.ndimage.gaussian_filter1d`` builds them."""
    radius = int(truncate * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return (w / w.sum()).astype(np.float32), radius


def log_average_luminance_buf(rgb_buf: cl.Buffer, npix: int, delta: float) -> tuple[float, float]:
    """(exp(mean ln(delta + Lw)), max Lw) of Rec. 709 luminance, from an RGB float32 buffer."""
    psum = np.empty(_GROUPS, np.float32)
    pmax = np.empty(_GROUPS, np.float32)
    sbuf, mbuf = device_buffer(psum.nbytes), device_buffer(pmax.nbytes)
    knl = kernel("tonemap.cl", "log_lum_partial")
    knl.set_args(rgb_buf, np.int32(npix), np.float32(delta), sbuf, mbuf,
                 cl.LocalMemory(4 * _LOCAL), cl.LocalMemory(4 * _LOCAL))
    q = runtime().queue
    cl.enqueue_nd_range_kernel(q, knl, (_GROUPS * _LOCAL,), (_LOCAL,))
    cl.enqueue_copy(q, psum, sbuf)
    cl.enqueue_copy(q, pmax, mbuf).wait()
    return math.exp(float(psum.astype(np.float64).sum()) / npix), float(pmax.max())


def log_average_luminance(radiance: np.ndarray, delta: float = 1e-6) -> tuple[float, float]:
    """(log-average, maximum) of Rec. 709 luminance over an H×W×3 float32 map, on OpenCL."""
    rgb = np.ascontiguousarray(radiance, dtype=np.float32)
    return log_average_luminance_buf(in_buffer(rgb), rgb.shape[0] * rgb.shape[1], delta)


def minmax(buf: cl.Buffer, n: int) -> tuple[float, float]:
    """(min, max) of a float32 device buffer of ``n`` values."""
    pmin = np.empty(_GROUPS, np.float32)
    pmax = np.empty(_GROUPS, np.float32)
    bmin, bmax = device_buffer(pmin.nbytes), device_buffer(pmax.nbytes)
    knl = kernel("tonemap.cl", "minmax_partial")
    knl.set_args(buf, np.int32(n), bmin, bmax, cl.LocalMemory(4 * _LOCAL), cl.LocalMemory(4 * _LOCAL))
    q = runtime().queue
    cl.enqueue_nd_range_kernel(q, knl, (_GROUPS * _LOCAL,), (_LOCAL,))
    cl.enqueue_copy(q, pmin, bmin)
    cl.enqueue_copy(q, pmax, bmax).wait()
    return float(pmin.min()), float(pmax.max())


def luminance_buf(rgb_buf: cl.Buffer, npix: int) -> cl.Buffer:
    """Rec. 709 luminance of max(rgb, 0), a float32 device buffer."""
    lum = device_buffer(4 * npix)
    launch("tonemap.cl", "luminance709", (npix,), rgb_buf, np.int32(npix), lum)
    return lum


_thresholds: dict[int, cl.Buffer] = {}


def srgb8_thresholds() -> cl.Buffer:
    """Linear values at which the rounded 8-bit sRGB code steps up (``srgb8`` in tonemap.cl).

    thresholds[c] = decode((c + 0.5) / 255), c = 0..254, IEC 61966-2-1 in float64;
    thresholds[255] = +inf. Negative and NaN inputs fall below every threshold (code 0).
    """
    rt = runtime()
    buf = _thresholds.get(id(rt.context))
    if buf is None:
        s = (np.arange(255, dtype=np.float64) + 0.5) / 255.0
        lin = np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)
        t = np.append(lin, np.inf).astype(np.float32)
        # float32 rounding must not move a boundary below the float64 one: step up to the next float
        below = t[:-1].astype(np.float64) < lin
        t[:-1][below] = np.nextafter(t[:-1][below], np.float32(np.inf))
        buf = _thresholds[id(rt.context)] = const_buffer(t)
    return buf


def encode_srgb8(rgb_buf: cl.Buffer, k_buf: cl.Buffer, shape: tuple[int, int]) -> np.ndarray:
    """H×W×3 uint8 sRGB of ``k · max(rgb, 0)``, read back to the host."""
    h, w = shape
    npix = h * w
    out = np.empty((h, w, 3), np.uint8)
    obuf = device_buffer(out.nbytes)
    launch("tonemap.cl", "scale_to_srgb8", (npix,), rgb_buf, k_buf, np.int32(npix), srgb8_thresholds(), obuf)
    cl.enqueue_copy(runtime().queue, out, obuf).wait()
    return out


def read_float(buf: cl.Buffer, shape: tuple[int, ...]) -> np.ndarray:
    """A float32 device buffer back on the host (for tests and debugging views)."""
    out = np.empty(shape, np.float32)
    cl.enqueue_copy(runtime().queue, out, buf).wait()
    return out
