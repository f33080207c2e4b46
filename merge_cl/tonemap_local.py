"""Reinhard et al. 2002 local photographic operator (automatic dodging and burning), on OpenCL.

Reinhard, Stark, Shirley & Ferwerda 2002, "Photographic Tone Reproduction for
Digital Images", SIGGRAPH, section 3.2, eq. (5)-(9):

    Lm      = a Lw / Lavg                                  (key a = 0.18)
    V1(s)   = Lm ⊗ R1(s),  R1 a Gaussian of σ = α1 s / √2, α1 = 1/(2√2)  ⇒ σ = s/4
    V2(s)   = Lm ⊗ R2(s),  α2 = 1.6 α1                      ⇒ V2(s_i) = V1(s_{i+1})
    V(s)    = (V1 − V2) / (2^φ a / s² + V1)                (φ = 8)
    s_m     = the largest scale with |V(s_m)| < ε, scanning s_i = 1.6^i, i = 0..7 (ε = 0.05)
    Ld      = Lm / (1 + V1(s_m))

Choices where the paper is silent: the Gaussians are sampled and normalised
(scipy's ``gaussian_filter1d`` taps, truncated at 3σ) instead of the paper's
FFT, with clamped edges; the scan stops at the first scale that fails (a pixel
whose smallest scale fails keeps V1(s_1)); colours keep their ratios (scaled by
Ld / Lw) and are sRGB encoded, as in the global operator.
"""

from __future__ import annotations

import math

import numpy as np
import pyopencl as cl

from .context import kernel, runtime
from .tonemap_common import (
    check_radiance, const_buffer, device_buffer, encode_srgb8, gaussian_taps, in_buffer, log_average_luminance_buf,
)

_CL = "tonemap_local.cl"


_COL_ROWS = 128  # rows per work-item of the column passes (COL_ROWS in the .cl)


def _run(name: str, radius: int, size: tuple[int, int], *args) -> None:
    """Launch ``name`` built for a compile-time tap radius (``-DR=radius``)."""
    knl = kernel(_CL, name, f"-DR={radius}")
    knl.set_args(*args)
    cl.enqueue_nd_range_kernel(runtime().queue, knl, size, None)


#: The widest surround Gaussian allowed (sigma in pixels): 1.6**8 / 4 = 10.7 px is the paper's; a few thousand
#: covers any frame, and beyond it the taps alone would take gigabytes.
MAX_SIGMA_PX = 2048.0


def reinhard_local(
    radiance: np.ndarray, key: float = 0.18, phi: float = 8.0, epsilon: float = 0.05,
    scales: int = 8, ratio: float = 1.6, delta: float = 1e-6,
) -> np.ndarray:
    """8-bit sRGB preview (H×W×3 uint8) of a linear radiance map, Reinhard et al. 2002 local operator.

    Passes: the log-average reduction, the padded luminance, then per scale a
    row blur and a column blur fused with the scale choice (``scales + 1``
    Gaussians in all, each built for its radius), the colour scale and the encoder.
    """
    if not 0 < key < math.inf:
        raise ValueError(f"key must be finite and > 0, got {key}")
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    if int(scales) < 1 or not ratio > 1:
        raise ValueError(f"need scales >= 1 and ratio > 1, got scales={scales}, ratio={ratio}")
    if not ratio ** int(scales) / 4.0 <= MAX_SIGMA_PX:  # each scale is a Gaussian of sigma ratio**i / 4
        raise ValueError(f"scales={scales} with ratio={ratio} gives a largest Gaussian of sigma "
                         f"{ratio ** int(scales) / 4.0:.3g} px; at most {MAX_SIGMA_PX} px (the paper: 8 scales, 1.6)")
    rgb = check_radiance(radiance, finite=False)  # log_average_luminance checks in its pass
    h, w = rgb.shape[:2]
    npix = h * w
    rgb_buf = in_buffer(rgb)
    lavg, _ = log_average_luminance_buf(rgb_buf, npix, delta)
    scale = np.float32(key / max(lavg, 1e-30))
    taps = [gaussian_taps(ratio**i / 4.0) for i in range(int(scales) + 1)]
    ws = -(-w // 16) * 16  # plane row stride: 16-float aligned rows (tonemap_local.cl)
    pad = (max(r for _, r in taps) // 16 + 2) * 16
    wp = pad + ws + pad
    wsi, hi, pi, wpi = np.int32(ws), np.int32(h), np.int32(pad), np.int32(wp)
    lp = device_buffer(4 * wp * h)
    _run("pad_luminance", 1, (wp, h), rgb_buf, np.int32(w), hi, pi, wpi, lp)
    tmp, small, large, chosen = (device_buffer(4 * ws * h) for _ in range(4))
    done = device_buffer(ws * h)
    q = runtime().queue
    cl.enqueue_fill_buffer(q, done, np.uint8(0), 0, ws * h)
    wbufs = [const_buffer(t) for t, _ in taps]
    rows = (ws // 16, h)
    cols = (ws // 16, -(-h // _COL_ROWS))
    _run("blur_rows", taps[0][1], rows, lp, wsi, hi, pi, wpi, wbufs[0], tmp)
    _run("blur_cols", taps[0][1], cols, tmp, wsi, hi, wbufs[0], small)
    # chosen holds V1(s_m) in Lw units (the blurs run on Lw); a pixel failing at once keeps V1(s_1)
    cl.enqueue_copy(q, chosen, small)
    for i in range(int(scales)):
        s = ratio**i
        r = taps[i + 1][1]
        _run("blur_rows", r, rows, lp, wsi, hi, pi, wpi, wbufs[i + 1], tmp)
        _run("blur_cols_step", r, cols, tmp, wsi, hi, wbufs[i + 1], small, large, chosen, done, scale,
             np.float32(2.0**phi * key / (s * s)), np.float32(epsilon))
        small, large = large, small
    k = tmp  # the row-pass scratch is free now (k has row stride w, it fits)
    _run("local_scale", 1, (w, h), lp, np.int32(w), hi, pi, wpi, wsi, chosen, scale, k)
    return encode_srgb8(rgb_buf, k, (h, w))
