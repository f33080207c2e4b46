"""Radiance merge of an exposure bracket (Debevec & Malik 1997), on OpenCL.

The kernel (``merge.cl``) computes, per pixel and channel,

    ln E = sum_k w_k(Z_k) * (ln g(Z_k) - ln dt_k) / sum_k w_k(Z_k)

where ``g`` is the inverse response (relative exposure per code), ``dt_k`` the
exposure time of frame ``k`` and ``Z_k`` the frame's code at the pixel after
the frame's alignment offset is applied. The result is linear radiance in the
units of ``g / dt``. The weights, cut-offs, noise model and per-frame tables
are the merge plan's (:mod:`merge_cl.merge_plan`, which lists the weightings).

Pixels clipped in every frame take the shortest exposure's value when it is
clipped high, the longest's otherwise, and are reported in ``MergeResult.clipped``;
one clipped high in all three channels is made neutral (each channel gets the
largest of the three): a white light source stays white.

Kernels: 8-bit frames go through ``merge8`` and 16-bit frames through ``merge16``,
explicit vector code with 8 or 16 pixels per work-item (:func:`vector_lanes`, by the
device's float vector width; ``merge.cl``);
``merge_debevec``, the one-pixel-per-item kernel, states the rules plainly and is
what the tests compare ``merge16`` with (bit-identical maps and flags on the
benchmarks; 16-bit 12 MP × 5: 0.41-0.50 s against its 3.8-7.0 s).

Optional ghost removal (``deghost=True``, :mod:`merge_cl.ghost`) replaces
regions whose frames disagree beyond the noise model by one frame's radiance.

References
----------
P. E. Debevec and J. Malik, "Recovering High Dynamic Range Radiance Maps from
Photographs", SIGGRAPH 1997, eq. (6).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import pyopencl as cl

from .context import in_buffer, kernel, out_buffer, read_back, runtime
from .coverage import check_coverage, covered_fallback, mask_uncovered
from .merge_plan import (  # WEIGHTINGS, hat_weights, hat_scale, MAX_FRAMES: importable here, beside the merge
    DEFAULT_WEIGHTING,
    MAX_FRAMES,
    WEIGHTINGS,
    MergePlan,
    check_weighting,
    hat_scale,
    hat_weights,
    is_linear_curve,
    merge8_tables,
    merge16_tables,
    plan_merge,
)
from .noise import NoiseModel

#: Passes of the noise-optimal merge: the first weights the measured codes,
#: each further one the signal predicted by the previous estimate (Granados et al. 2010).
NOISE_PASSES = 2

FLOAT32_MIN_NORMAL = float(np.finfo(np.float32).tiny)
FLOAT32_MAX = float(np.finfo(np.float32).max)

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
    white, cutoff : per-channel white level and first untrusted code (see
        :mod:`merge_cl.noise`).
    noise : the noise model used (given, or fitted to the bracket).
    ghost : H×W bool ghost mask when ``deghost=True``, else None.
    weighting : the weighting the merge used: the one asked for, except that
        ``"noise"`` with a model fitted to a bracket it does not describe
        (:attr:`merge_cl.noise.NoiseFit.describes_data`) falls back to ``"hat_dt"``.
    noise_misfit : that fit's median misfit (:func:`merge_cl.noise.fit_noise`), None when no model was fitted.
    """

    radiance: np.ndarray
    clipped: np.ndarray
    kernel_s: float
    white: np.ndarray | None = None
    cutoff: np.ndarray | None = None
    noise: NoiseModel | None = None
    ghost: np.ndarray | None = None
    weighting: str | None = None
    noise_misfit: float | None = None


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
    # the kernels work in float32: every radiance g(z) / dt must be a normal float32 number
    lo, hi = float(inv.min() / times.max()), float(inv.max() / times.min())
    if not (FLOAT32_MIN_NORMAL <= lo and hi <= FLOAT32_MAX):
        raise ValueError(f"exposure times {times.min():.3g}..{times.max():.3g} s with the inverse response's range "
                         f"{inv.min():.3g}..{inv.max():.3g} give radiances {lo:.3g}..{hi:.3g}, outside float32's "
                         "normal range: rescale the times or the curve")
    if offsets is None:
        offs = np.zeros((len(frames), 2), dtype=np.int32)
    else:
        offs = np.asarray(offsets, dtype=np.int64).reshape(-1, 2)
        if offs.shape[0] != len(frames):
            raise ValueError(f"{len(frames)} frames but {offs.shape[0]} offsets")
        # an offset beyond the frame covers nothing, however large: clip (int32 would wrap 2**32 + 1 to 1)
        h, w = shape[:2]
        offs = np.clip(offs, [-w, -h], [w, h]).astype(np.int32)
    return times, inv, offs


class _Merger:
    """Launches ``merge_debevec``; keeps the programs and the output buffers for reuse."""

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def run(
        self,
        frames: Sequence[np.ndarray],
        times: np.ndarray,
        offs: np.ndarray,
        plan: MergePlan,
        guard: bool,
        out: np.ndarray | None,
    ) -> MergeResult:
        rt = runtime()
        is16 = plan.is16
        h, w = frames[0].shape[:2]
        n = len(frames)
        if not is16:
            return self._run_vector("merge8", frames, times, offs, plan, merge8_tables(plan), guard, out)
        if _MERGE16:
            return self._run_vector("merge16", frames, times, offs, plan, merge16_tables(plan), guard, out)
        tab = plan.tab.astype(np.float32)
        wtab = plan.wtab.astype(np.float32)
        out = _check_out(out, h, w)
        flags = np.empty((h, w), dtype=np.uint8)

        mf = cl.mem_flags
        ctx = rt.context
        fbufs = [in_buffer(f) for f in frames]
        args = fbufs + [fbufs[0]] * (MAX_FRAMES - n)
        obuf = out_buffer(out)
        gbuf = out_buffer(flags)
        ro = mf.READ_ONLY | mf.COPY_HOST_PTR
        offbuf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(offs))
        tbuf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(tab))
        wbuf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(wtab))
        guard_buf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(plan.guard.astype(np.float32)))
        order_buf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(plan.order))
        ntab_buf = cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(plan.ntab.astype(np.float32)))
        npass = NOISE_PASSES if plan.weighting == "noise" else 1
        shortest = int(np.argmin(times))
        longest = int(np.argmax(times))
        opts = f"-DMAX_FRAMES={MAX_FRAMES}" + (" -DIS16" if is16 else "")
        if plan.weighting == "noise":
            opts += " -DNOISE_W"
        knl = kernel("merge.cl", "merge_debevec", opts)
        knl.set_args(
            *args,
            np.int32(n),
            np.int32(w),
            np.int32(h),
            offbuf,
            tbuf,
            wbuf,
            guard_buf,
            order_buf,
            ntab_buf,
            np.int32(npass),
            np.int32(shortest),
            np.int32(longest),
            np.int32(1 if guard else 0),
            obuf,
            gbuf,
        )
        lx = 64 if w >= 64 else w
        gx = (w + lx - 1) // lx * lx
        with self._lock:
            evt = cl.enqueue_nd_range_kernel(rt.queue, knl, (gx, h), (lx, 1))
            evt.wait()
            for buf, host in ((obuf, out), (gbuf, flags)):
                read_back(buf, host)
        kernel_s = (evt.profile.end - evt.profile.start) * 1e-9
        return MergeResult(out, flags, kernel_s, plan.white, plan.cutoff, plan.noise[int(np.argmax(times))],
                           None, plan.weighting, plan.noise_misfit)


    def _run_vector(
        self,
        name: str,
        frames: Sequence[np.ndarray],
        times: np.ndarray,
        offs: np.ndarray,
        plan: MergePlan,
        tables: Sequence[np.ndarray],
        guard: bool,
        out: np.ndarray | None,
    ) -> MergeResult:
        """Launch ``merge8`` or ``merge16`` (merge.cl): frames, offsets and ``tables`` in time order,
        :func:`vector_lanes` pixels of a row per work-item, one build per frame count and weighting."""
        rt = runtime()
        h, w = frames[0].shape[:2]
        n = len(frames)
        out = _check_out(out, h, w)
        flags = np.empty((h, w), dtype=np.uint8)
        order = plan.order
        longest = int(np.flatnonzero(order == int(np.argmax(times)))[0])
        fbufs = [in_buffer(frames[k]) for k in order]
        args = fbufs + [fbufs[0]] * (MAX_FRAMES - n)
        lanes = vector_lanes()
        opts = f"-DMAX_FRAMES={MAX_FRAMES} -DNFRAMES={n} -DLONGEST={longest} -DVW={lanes}"
        if plan.is16:
            opts += " -DIS16"
            if is_linear_curve(plan.tab):
                opts += " -DLINEAR16"
        if plan.weighting == "noise":
            opts += f" -DNOISE_W -DNOISE_PASSES_CL={NOISE_PASSES}"
        knl = kernel("merge.cl", name, opts)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        # kept referenced until the kernel has run (clSetKernelArg does not retain buffers)
        small = [cl.Buffer(rt.context, ro, hostbuf=np.ascontiguousarray(offs[order], dtype=np.int32))]
        small += [cl.Buffer(rt.context, ro, hostbuf=np.ascontiguousarray(t, dtype=np.float32)) for t in tables]
        obuf = out_buffer(out)
        gbuf = out_buffer(flags)
        knl.set_args(*args, np.int32(w), np.int32(h), *small, np.int32(1 if guard else 0), obuf, gbuf)
        items = (w + lanes - 1) // lanes
        lx = min(MERGE8_LOCAL, items)
        gx = (items + lx - 1) // lx * lx
        with self._lock:
            evt = cl.enqueue_nd_range_kernel(rt.queue, knl, (gx, h), (lx, 1))
            evt.wait()
            for buf, host in ((obuf, out), (gbuf, flags)):
                read_back(buf, host)
        kernel_s = (evt.profile.end - evt.profile.start) * 1e-9
        return MergeResult(out, flags, kernel_s, plan.white, plan.cutoff, plan.noise[int(np.argmax(times))],
                           None, plan.weighting, plan.noise_misfit)


#: 16-bit frames go through ``merge16``; False selects the scalar ``merge_debevec`` kernel (the tests
#: compare the two).
_MERGE16 = True

#: Pixels per work-item of ``merge8`` and ``merge16`` (their vector width, 8 or 16); None: from the device
#: (:func:`vector_lanes`).
MERGE8_LANES: int | None = None


def vector_lanes() -> int:
    """Pixels per work-item of the vector merge kernels on the current device.

    16 where the device's native float vector holds 16 (a CPU with AVX-512), else 8: on an AVX2 CPU
    (8-float vectors, 16 registers) 16 lanes are slower than 8 — the kernel keeps 30 vectors per pixel group for the second noise pass, and 16-float vectors there
    are register pairs that spill. ``MERGE8_LANES`` overrides it (the tests run both).
    """
    if MERGE8_LANES is not None:
        return MERGE8_LANES
    return 16 if runtime().device.native_vector_width_float >= 16 else 8


#: Work-items per work-group of ``merge8`` along a row.
MERGE8_LOCAL = 16


def _check_out(out: np.ndarray | None, h: int, w: int) -> np.ndarray:
    if out is None:
        return np.empty((h, w, 3), dtype=np.float32)
    if out.shape != (h, w, 3) or out.dtype != np.float32 or not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"out must be a writable C-contiguous {h}×{w}×3 float32 array")
    return out


_merger = _Merger()


def merge_debevec(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None = None,
    weighting: str = DEFAULT_WEIGHTING,
    out: np.ndarray | None = None,
    noise: NoiseModel | Sequence[NoiseModel] | None = None,
    white: Sequence[int] | np.ndarray | None = None,
    guard: bool = True,
    deghost: bool = False,
    coverage: Sequence[np.ndarray] | None = None,
    measured: np.ndarray | None = None,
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
    weighting : ``"noise"`` (default), ``"hat_dt"`` or ``"hat"``.
    out : optional preallocated H×W×3 float32 output (reused across brackets).
    noise : the sensor's :class:`~merge_cl.noise.NoiseModel` (one, or one per
        frame); ``None`` fits one to the bracket (``"noise"`` weighting or
        ``deghost``), else uses the default model for the margins.
    white : per-channel white level; ``None`` detects it from the data.
    guard : lower a frame's weight where the darker frame predicts clipping.
    deghost : detect and remove ghosts (:func:`merge_cl.ghost.remove_ghosts`).
    coverage : optional H×W bool per frame, False where the frame has no sample
        (a resampled frame's uncovered border, :func:`merge_cl.registration.warp_coverage`):
        there the frame gets weight 0 and is left out of the clipped-pixel rule
        (:mod:`merge_cl.coverage`).
    measured : optional 3×2 per-channel code range the response curve was measured
        on (:attr:`calib.curve.ResponseCurve.measured`): codes above it are cut off
        like clipped codes, 8-bit codes below it get weight 0 (a pixel left with no
        sample is flagged).

    Examples
    --------
    >>> import numpy as np
    >>> z = np.full((2, 2, 3), 128, np.uint8)
    >>> g = np.tile(np.linspace(0.01, 2.0, 256), (3, 1))
    >>> r = merge_debevec([z, z], [1 / 60, 1 / 30], g)
    >>> bool(np.all(np.isfinite(r.radiance)))
    True
    """
    check_weighting(weighting)
    times, inv, offs = _check_inputs(frames, times_s, inverse_response, offsets)
    cov = None
    if coverage is not None:
        cov = check_coverage(coverage, len(frames), frames[0].shape[:2])
        frames = mask_uncovered(frames, cov)
    if noise is None and deghost and weighting != "noise":
        pre = plan_merge(frames, times, inv, offs, "noise", None, white)
        noise = pre.noise
    plan = plan_merge(frames, times, inv, offs, weighting, noise, white, measured)
    result = _merger.run(frames, times, offs, plan, guard, out)
    if cov is not None:
        covered_fallback(frames, times, inv, cov, None if plan.is16 else plan.wtab, plan.cutoff,
                         result.radiance, result.clipped)
    if not deghost:
        return result
    from .ghost import remove_ghosts

    g = remove_ghosts(frames, times, inv, offs, result.radiance, plan.white, plan.cutoff, plan.noise)
    return MergeResult(g.radiance, result.clipped, result.kernel_s, plan.white, plan.cutoff,
                       result.noise, g.mask, result.weighting, result.noise_misfit)


def merge(
    frames: Sequence[np.ndarray],
    times: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None = None,
) -> np.ndarray:
    """Radiance map (H×W×3 float32) of a bracket (default weighting); see :func:`merge_debevec`."""
    return merge_debevec(frames, times, inverse_response, offsets).radiance


#: Rec. 709 / sRGB-primaries luminance weights, as a 1×3 ``cv2.transform`` matrix
_REC709_Y = np.array([[0.2126, 0.7152, 0.0722]], dtype=np.float32)


def radiance_stats(radiance: np.ndarray) -> dict[str, float]:
    """Summary statistics of a radiance map's photometric luminance (Rec. 709 Y).

    Y in one multi-threaded pass (``cv2.transform``), its extremes by
    ``cv2.minMaxLoc`` (numpy's three temporaries cost far more),
    the percentiles from every (H // 512)-th row and (W // 512)-th column.
    """
    y = cv2.transform(np.ascontiguousarray(radiance, dtype=np.float32), _REC709_Y).reshape(radiance.shape[:2])
    lo, hi, _, _ = cv2.minMaxLoc(y)
    p = np.percentile(y[:: max(1, y.shape[0] // 512), :: max(1, y.shape[1] // 512)], [1, 50, 99])
    return {
        "min": float(lo),
        "max": float(hi),
        "p01": float(p[0]),
        "p50": float(p[1]),
        "p99": float(p[2]),
    }

