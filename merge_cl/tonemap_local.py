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

import numpy as np
import pyopencl as cl

from .context import runtime
from .tonemap_common import (
    check_radiance, const_buffer, device_buffer, encode_srgb8, gaussian_taps, in_buffer, launch,
    log_average_luminance_buf, luminance_buf,
)

_CL = "tonemap_local.cl"


def _blur(src: cl.Buffer, dst: cl.Buffer, tmp: cl.Buffer, w: int, h: int, sigma: float) -> None:
    taps, r = gaussian_taps(sigma)
    wbuf = const_buffer(taps)
    launch(_CL, "blur_rows", (w, h), src, tmp, np.int32(w), np.int32(h), wbuf, np.int32(r))
    launch(_CL, "blur_cols", (w, h), tmp, dst, np.int32(w), np.int32(h), wbuf, np.int32(r))


def reinhard_local(
    radiance: np.ndarray, key: float = 0.18, phi: float = 8.0, epsilon: float = 0.05,
    scales: int = 8, ratio: float = 1.6, delta: float = 1e-6,
) -> np.ndarray:
    """8-bit sRGB preview (H×W×3 uint8) of a linear radiance map, Reinhard et al. 2002 local operator."""
    if not key > 0:
        raise ValueError(f"key must be > 0, got {key}")
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    if int(scales) < 1 or not ratio > 1:
        raise ValueError(f"need scales >= 1 and ratio > 1, got scales={scales}, ratio={ratio}")
    rgb = check_radiance(radiance)
    h, w = rgb.shape[:2]
    npix = h * w
    rgb_buf = in_buffer(rgb)
    lum = luminance_buf(rgb_buf, npix)
    lavg, _ = log_average_luminance_buf(rgb_buf, npix, delta)
    scale = np.float32(key / max(lavg, 1e-30))
    tmp, small, large = (device_buffer(4 * npix) for _ in range(3))
    chosen = device_buffer(4 * npix)
    done = device_buffer(npix)
    q = runtime().queue
    _blur(lum, small, tmp, w, h, ratio**0 / 4.0)
    # chosen holds V1(s_m) in Lw units (the blurs run on Lw); a pixel failing at once keeps V1(s_1)
    cl.enqueue_copy(q, chosen, small)
    cl.enqueue_fill_buffer(q, done, np.uint8(0), 0, npix)
    for i in range(int(scales)):
        s = ratio**i
        _blur(lum, large, tmp, w, h, ratio ** (i + 1) / 4.0)
        launch(_CL, "activity_step", (npix,), small, large, chosen, done, np.int32(npix), scale,
               np.float32(2.0**phi * key / (s * s)), np.float32(epsilon))
        small, large = large, small
    k = device_buffer(4 * npix)
    launch(_CL, "local_scale", (npix,), lum, chosen, np.int32(npix), scale, k)
    return encode_srgb8(rgb_buf, k, (h, w))
