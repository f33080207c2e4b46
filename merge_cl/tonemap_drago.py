"""Drago et al. 2003 adaptive logarithmic mapping, on OpenCL.

Drago, Myszkowski, Annen & Chiba 2003, "Adaptive Logarithmic Mapping For
Displaying High Contrast Scenes", Eurographics, eq. (4):

    Ld = (Ldmax / 100) / log10(Lwmax + 1) · ln(Lw + 1) / ln(2 + 8 (Lw / Lwmax)^(ln b / ln 0.5))

with bias ``b = 0.85`` and ``Ldmax = 100`` cd/m² (the paper's defaults). Lw is
the world luminance (Rec. 709) divided by its log-average, the paper's world
adaptation luminance (its exposure factor is 1); Lwmax is the largest such
value. Choices where the paper is silent or device-specific: colours keep their
ratios (scaled by Ld / Lw) and are encoded with the sRGB transfer function
instead of the paper's Rec. 709 gamma, like the other hdrcap operators.

Passes over the map: the log-average/maximum reduction, ``drago_scale`` (luminance
and k = Ld / Lw from the RGB, in log2/exp2 form) and the sRGB encoder.
"""

from __future__ import annotations

import math

import numpy as np

from .tonemap_common import check_radiance, device_buffer, encode_srgb8, in_buffer, launch, log_average_luminance_buf


def drago(radiance: np.ndarray, bias: float = 0.85, ld_max: float = 100.0, delta: float = 1e-6) -> np.ndarray:
    """8-bit sRGB preview (H×W×3 uint8) of a linear radiance map, Drago et al. 2003."""
    if not 0 < bias < 1:
        raise ValueError(f"bias must be between 0 and 1 (exclusive), got {bias}")
    if not ld_max > 0:
        raise ValueError(f"ld_max must be > 0, got {ld_max}")
    rgb = check_radiance(radiance, finite=False)  # log_average_luminance checks in its pass
    h, w = rgb.shape[:2]
    npix = h * w
    rgb_buf = in_buffer(rgb)
    lwa, ymax = log_average_luminance_buf(rgb_buf, npix, delta)
    lwmax = ymax / max(lwa, 1e-30)
    den = math.log1p(lwmax) / math.log(10.0)  # log10(1 + Lwmax), exact for tiny Lwmax
    if not (lwmax > 0 and den > 0):  # an all-black map stays black
        return np.zeros((h, w, 3), np.uint8)
    norm = (ld_max / 100.0) / den
    k = device_buffer(4 * npix)
    launch("tonemap_drago.cl", "drago_scale", (npix,), rgb_buf, np.int32(npix), np.float32(1.0 / lwa),
           np.float32(1.0 / lwmax), np.float32(norm), np.float32(math.log(bias) / math.log(0.5)), k)
    return encode_srgb8(rgb_buf, k, (h, w))
