"""Radiance merge of an exposure bracket (Debevec & Malik 1997), on OpenCL.

The kernel (``merge.cl``) computes, per pixel and channel,

    ln E = sum_k w_k(Z_k) * (ln g(Z_k) - ln dt_k) / sum_k w_k(Z_k)

where ``g`` is the inverse response (relative exposure per code), ``dt_k`` the
exposure time of frame ``k`` and ``Z_k`` the frame's code at the pixel after
the frame's alignment offset is applied. The result is linear radiance in the
units of ``g / dt``.

Weightings
----------
``"hat"``
    The paper's triangle ``w(z) = z`` for ``z <= 127``, ``255 - z`` above;
    zero at both clip ends. Kept to compare with the peers (OpenCV, Luminance HDR).
``"hat_dt"`` (default)
    The hat times ``dt_k``. With shot noise the variance of ``ln E`` estimated
    from one frame falls as ``1 / (E * dt)``, so longer exposures deserve
    proportionally more weight (Robertson et al. 2003; Hasinoff et al. 2010
    show the optimum under shot noise is proportional to exposure).

Pixels clipped in every frame take the shortest exposure's value when it is
clipped high, the longest's otherwise, and are reported in ``MergeResult.clipped``.

References
----------
P. E. Debevec and J. Malik, "Recovering High Dynamic Range Radiance Maps from
Photographs", SIGGRAPH 1997, eq. (6).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from .context import kernel, runtime

MAX_FRAMES = 32
WEIGHTINGS = ("hat", "hat_dt")

CLIPPED_HIGH = 1
CLIPPED_LOW = 2


@dataclass(frozen=True)
class MergeResult:
    """Output of :func:`merge_debevec`.

    radiance : H×W×3 float32, linear, in the units of ``inverse_response / dt``.
    clipped : H×W uint8 flags, OR over channels: ``CLIPPED_HIGH`` (1) where a
        channel was clipped high in every frame (value from the shortest
        exposure), ``CLIPPED_LOW`` (2) where clipped low in every frame (value
        from the longest).
    kernel_s : time spent in the kernel, from OpenCL profiling.
    """

    radiance: np.ndarray
    clipped: np.ndarray
    kernel_s: float


def hat_weights(n_codes: int = 256) -> np.ndarray:
    """Debevec & Malik's hat: ``z - Zmin`` below the middle, ``Zmax - z`` above; 0 at the ends."""
    z = np.arange(n_codes, dtype=np.float64)
    zmax = n_codes - 1
    return np.where(z <= zmax / 2.0, z, zmax - z)


def frame_weight_tables(times_s: np.ndarray, weighting: str) -> np.ndarray:
    """Per-frame weight tables ``w_k(z)`` (nframes × 256, float64) for a weighting name."""
    if weighting not in WEIGHTINGS:
        raise ValueError(f"unknown weighting '{weighting}' (choose from {', '.join(WEIGHTINGS)})")
    hat = hat_weights()
    if weighting == "hat":
        scale = np.ones_like(times_s)
    else:
        scale = times_s / times_s.max()
    return scale[:, None] * hat[None, :]


def _check_inputs(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if len(frames) < 1:
        raise ValueError("merge needs at least one frame")
    if len(frames) > MAX_FRAMES:
        raise ValueError(f"merge takes at most {MAX_FRAMES} frames, got {len(frames)}")
    shape = frames[0].shape
    dtype = frames[0].dtype
    for i, f in enumerate(frames):
        if f.ndim != 3 or f.shape[2] != 3:
            raise ValueError(f"frame {i}: expected an H×W×3 RGB array, got shape {f.shape}")
        if f.shape != shape:
            raise ValueError(f"frame {i}: size {f.shape[1]}×{f.shape[0]} differs from frame 0's {shape[1]}×{shape[0]}")
        if f.dtype != dtype or f.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"frame {i}: dtype {f.dtype}; all frames must be uint8 or all uint16")
    times = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if times.size != len(frames):
        raise ValueError(f"{len(frames)} frames but {times.size} exposure times")
    if not np.all(np.isfinite(times)) or np.any(times <= 0):
        raise ValueError(f"exposure times must be positive and finite, got {times.tolist()}")
    inv = np.asarray(inverse_response, dtype=np.float64)
    if inv.shape != (3, 256):
        raise ValueError(f"inverse response must be 3×256 (channel × code), got {inv.shape}")
    if not np.all(np.isfinite(inv)) or np.any(inv <= 0):
        raise ValueError("inverse response must be positive and finite at every code")
    if offsets is None:
        offs = np.zeros((len(frames), 2), dtype=np.int32)
    else:
        offs = np.asarray(offsets, dtype=np.int64).reshape(-1, 2)
        if offs.shape[0] != len(frames):
            raise ValueError(f"{len(frames)} frames but {offs.shape[0]} offsets")
        offs = offs.astype(np.int32)
    return times, inv, offs


class _Merger:
    """Launches ``merge_debevec``; keeps the programs and the output buffers for reuse."""

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def run(
        self,
        frames: Sequence[np.ndarray],
        times: np.ndarray,
        inv: np.ndarray,
        offs: np.ndarray,
        weighting: str,
        out: np.ndarray | None,
    ) -> MergeResult:
        rt = runtime()
        is16 = frames[0].dtype == np.uint16
        h, w = frames[0].shape[:2]
        n = len(frames)
        wtab = frame_weight_tables(times, weighting).astype(np.float32)
        if is16:
            tab = (inv[None, :, :] / times[:, None, None]).astype(np.float32)
        else:
            tab = (np.log(inv)[None, :, :] - np.log(times)[:, None, None]).astype(np.float32)
        if out is None:
            out = np.empty((h, w, 3), dtype=np.float32)
        elif out.shape != (h, w, 3) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous {h}×{w}×3 float32 array")
        flags = np.empty((h, w), dtype=np.uint8)

        mf = cl.mem_flags
        ctx = rt.context
        use = mf.USE_HOST_PTR if rt.is_cpu else mf.COPY_HOST_PTR
        fbufs = [
            cl.Buffer(ctx, mf.READ_ONLY | use, hostbuf=np.ascontiguousarray(f)) for f in frames
        ]
        args = fbufs + [fbufs[0]] * (MAX_FRAMES - n)
        obuf = cl.Buffer(ctx, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=out) if rt.is_cpu else cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
        gbuf = cl.Buffer(ctx, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=flags) if rt.is_cpu else cl.Buffer(ctx, mf.WRITE_ONLY, flags.nbytes)
        ro = mf.READ_ONLY | mf.COPY_HOST_PTR
        offbuf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(offs))
        tbuf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(tab))
        wbuf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(wtab))
        shortest = int(np.argmin(times))
        longest = int(np.argmax(times))
        knl = kernel("merge.cl", "merge_debevec", f"-DMAX_FRAMES={MAX_FRAMES}" + (" -DIS16" if is16 else ""))
        knl.set_args(
            *args,
            np.int32(n),
            np.int32(w),
            np.int32(h),
            offbuf,
            tbuf,
            wbuf,
            np.int32(shortest),
            np.int32(longest),
            obuf,
            gbuf,
        )
        lx = 64 if w >= 64 else w
        gx = (w + lx - 1) // lx * lx
        with self._lock:
            evt = cl.enqueue_nd_range_kernel(rt.queue, knl, (gx, h), (lx, 1))
            evt.wait()
            if rt.is_cpu:
                # Map to make the host copy coherent (a no-op copy on CPU devices).
                for buf, host in ((obuf, out), (gbuf, flags)):
                    mapped, mevt = cl.enqueue_map_buffer(
                        rt.queue, buf, cl.map_flags.READ, 0, host.shape, host.dtype
                    )
                    mevt.wait()
                    mapped.base.release()
            else:
                cl.enqueue_copy(rt.queue, out, obuf)
                cl.enqueue_copy(rt.queue, flags, gbuf).wait()
        kernel_s = (evt.profile.end - evt.profile.start) * 1e-9
        return MergeResult(out, flags, kernel_s)


_merger = _Merger()


def merge_debevec(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None = None,
    weighting: str = "hat_dt",
    out: np.ndarray | None = None,
) -> MergeResult:
    """Merge a bracket into a linear radiance map (Debevec & Malik 1997).

    Parameters
    ----------
    frames : H×W×3 uint8 (or uint16) RGB arrays, any order.
    times_s : exposure time of each frame in seconds.
    inverse_response : 3×256 relative exposure per channel and code (``g``, not ``ln g``).
    offsets : per-frame ``(dx, dy)`` from alignment (OpenCV's convention: the
        translation that lines the frame up with the reference); the output is
        in the reference's coordinates. ``None``: no shifts.
    weighting : ``"hat_dt"`` (default) or ``"hat"``.
    out : optional preallocated H×W×3 float32 output (reused across brackets).

    Examples
    --------
    >>> import numpy as np
    >>> z = np.full((2, 2, 3), 128, np.uint8)
    >>> g = np.tile(np.linspace(0.01, 2.0, 256), (3, 1))
    >>> r = merge_debevec([z, z], [1 / 60, 1 / 30], g)
    >>> bool(np.all(np.isfinite(r.radiance)))
    True
    """
    times, inv, offs = _check_inputs(frames, times_s, inverse_response, offsets)
    return _merger.run(frames, times, inv, offs, weighting, out)


def merge(
    frames: Sequence[np.ndarray],
    times: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None = None,
) -> np.ndarray:
    """Radiance map (H×W×3 float32) of a bracket; see :func:`merge_debevec`."""
    return merge_debevec(frames, times, inverse_response, offsets).radiance


def radiance_stats(radiance: np.ndarray) -> dict[str, float]:
    """Summary statistics of a radiance map's photometric luminance (Rec. 709 Y)."""
    y = radiance[..., 0] * 0.2126 + radiance[..., 1] * 0.7152 + radiance[..., 2] * 0.0722
    p = np.percentile(y[:: max(1, y.shape[0] // 512), :: max(1, y.shape[1] // 512)], [1, 50, 99])
    return {
        "min": float(y.min()),
        "max": float(y.max()),
        "p01": float(p[0]),
        "p50": float(p[1]),
        "p99": float(p[2]),
    }

