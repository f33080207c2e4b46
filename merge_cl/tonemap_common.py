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

_LOCAL = 64


def check_radiance(radiance: np.ndarray, finite: bool = True) -> np.ndarray:
    """The map as C-contiguous float32 H×W×3; ValueError naming what is wrong otherwise.

    ``finite=False`` leaves the NaN / infinity test to the caller's first pass over
    the map (:func:`log_average_luminance_buf` counts them in the same read).
    """
    arr = np.asarray(radiance)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"expected an H×W×3 radiance map, got shape {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"radiance map is empty (shape {arr.shape})")
    rgb = np.ascontiguousarray(arr, dtype=np.float32)
    bad = rgb.size - int(np.count_nonzero(np.isfinite(rgb))) if finite else 0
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


_LL_CHUNK = 16  # values per work-item of minmax_partial (LL_CHUNK in tonemap.cl)
_LL_PIX = 1024  # pixels per work-item of log_lum_partial (LL_PIX in tonemap.cl)


def log_average_luminance_buf(rgb_buf: cl.Buffer, npix: int, delta: float) -> tuple[float, float]:
    """(exp(mean ln(delta + Lw)), max Lw) of Rec. 709 luminance, from an RGB float32 buffer.

    The same pass counts non-finite values: ValueError when the map has any
    (callers check only its shape, :func:`check_radiance` with ``finite=False``).
    """
    n_items = -(-npix // _LL_PIX)
    psum = np.empty(n_items, np.float32)
    pmax = np.empty(n_items, np.float32)
    pbad = np.empty(n_items, np.uint32)
    sbuf, mbuf, bbuf = device_buffer(psum.nbytes), device_buffer(pmax.nbytes), device_buffer(pbad.nbytes)
    knl = kernel("tonemap.cl", "log_lum_partial")
    knl.set_args(rgb_buf, np.int32(npix), np.float32(delta), sbuf, mbuf, bbuf)
    q = runtime().queue
    cl.enqueue_nd_range_kernel(q, knl, (n_items,), None)
    cl.enqueue_copy(q, psum, sbuf)
    cl.enqueue_copy(q, pmax, mbuf)
    cl.enqueue_copy(q, pbad, bbuf).wait()
    bad = int(pbad.sum(dtype=np.int64))
    if bad:
        raise ValueError(f"radiance map has {bad} NaN or infinite value(s)")
    # the kernel sums log2 (faster than log on PoCL): back to ln here
    return math.exp(math.log(2.0) * float(psum.sum(dtype=np.float64)) / npix), float(pmax.max())


def log_average_luminance(radiance: np.ndarray, delta: float = 1e-6) -> tuple[float, float]:
    """(log-average, maximum) of Rec. 709 luminance over an H×W×3 float32 map, on OpenCL."""
    rgb = np.ascontiguousarray(radiance, dtype=np.float32)
    return log_average_luminance_buf(in_buffer(rgb), rgb.shape[0] * rgb.shape[1], delta)


def minmax(buf: cl.Buffer, n: int) -> tuple[float, float]:
    """(min, max) of a float32 device buffer of ``n`` values (per-work-item partials, folded here)."""
    n_items = -(-n // _LL_CHUNK)
    local = _LOCAL if n_items >= _LOCAL else n_items
    n_items = -(-n_items // local) * local
    pmin = np.empty(n_items, np.float32)
    pmax = np.empty(n_items, np.float32)
    bmin, bmax = device_buffer(pmin.nbytes), device_buffer(pmax.nbytes)
    knl = kernel("tonemap.cl", "minmax_partial")
    knl.set_args(buf, np.int32(n), bmin, bmax)
    q = runtime().queue
    cl.enqueue_nd_range_kernel(q, knl, (n_items,), (local,))
    cl.enqueue_copy(q, pmin, bmin)
    cl.enqueue_copy(q, pmax, bmax).wait()
    return float(pmin.min()), float(pmax.max())


def luminance_buf(rgb_buf: cl.Buffer, npix: int) -> cl.Buffer:
    """Rec. 709 luminance of max(rgb, 0), a float32 device buffer."""
    lum = device_buffer(4 * npix)
    launch("tonemap.cl", "luminance709", (npix,), rgb_buf, np.int32(npix), lum)
    return lum


_tables: dict[int, tuple[cl.Buffer, cl.Buffer]] = {}

#: float32 bits >> SRGB_SHIFT index the bucket table (``SRGB_SHIFT`` in tonemap.cl).
SRGB_SHIFT = 15


def srgb8_host_tables() -> tuple[np.ndarray, np.ndarray]:
    """The bucket table and the thresholds of ``srgb8`` in tonemap.cl (host arrays).

    thresholds[c] = decode((c + 0.5) / 255), c = 0..254, IEC 61966-2-1 in float64,
    rounded up to float32 where rounding would move a boundary down;
    thresholds[255] = +inf. Negative and NaN inputs fall below every threshold (code 0).
    lut[i] is the code of the smallest float32 in [0, 1] whose bits >> SRGB_SHIFT
    equal i; every bucket holds at most one threshold (checked here), so the
    kernel's ``lut[i] + (v >= thresholds[lut[i]])`` is the exactly rounded code.
    """
    s = (np.arange(255, dtype=np.float64) + 0.5) / 255.0
    lin = np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)
    t = np.append(lin, np.inf).astype(np.float32)
    # float32 rounding must not move a boundary below the float64 one: step up to the next float
    below = t[:-1].astype(np.float64) < lin
    t[:-1][below] = np.nextafter(t[:-1][below], np.float32(np.inf))
    nb = (int(np.float32(1.0).view(np.uint32)) >> SRGB_SHIFT) + 1
    starts = (np.arange(nb, dtype=np.uint32) << SRGB_SHIFT).view(np.float32)
    ends = np.minimum(((np.arange(nb, dtype=np.uint32) + 1) << SRGB_SHIFT) - 1, np.float32(1.0).view(np.uint32))
    ends = ends.astype(np.uint32).view(np.float32)
    lut = np.searchsorted(t[:255], starts, side="right")
    span = np.searchsorted(t[:255], ends, side="right") - lut
    if span.max() > 1:  # a construction invariant of the table, not an input error
        raise AssertionError("sRGB bucket table: a bucket holds more than one code boundary")
    return lut.astype(np.uint8), t


def srgb8_tables() -> tuple[cl.Buffer, cl.Buffer]:
    """Device copies of :func:`srgb8_host_tables` (bucket table, thresholds), built once per context."""
    rt = runtime()
    bufs = _tables.get(id(rt.context))
    if bufs is None:
        lut, t = srgb8_host_tables()
        mf = cl.mem_flags
        lbuf = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=lut)
        bufs = _tables[id(rt.context)] = (lbuf, const_buffer(t))
    return bufs


def encode_srgb8(rgb_buf: cl.Buffer, k_buf: cl.Buffer, shape: tuple[int, int]) -> np.ndarray:
    """H×W×3 uint8 sRGB of ``k · max(rgb, 0)``, read back to the host."""
    h, w = shape
    npix = h * w
    out = np.empty((h, w, 3), np.uint8)
    obuf = device_buffer(out.nbytes)
    launch("tonemap.cl", "scale_to_srgb8", (npix,), rgb_buf, k_buf, np.int32(npix), *srgb8_tables(), obuf)
    cl.enqueue_copy(runtime().queue, out, obuf).wait()
    return out


def read_float(buf: cl.Buffer, shape: tuple[int, ...]) -> np.ndarray:
    """A float32 device buffer back on the host (for tests and debugging views)."""
    out = np.empty(shape, np.float32)
    cl.enqueue_copy(runtime().queue, out, buf).wait()
    return out
