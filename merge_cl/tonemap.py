"""Tone mapping of radiance maps for display previews, on OpenCL; :func:`tonemap` dispatches.

Operators (``OPERATORS``; each returns H×W×3 uint8 sRGB, colours keeping their
ratios, negative values taken as 0, NaN/Inf refused with a ValueError):

* ``reinhard``       — Reinhard et al. 2002 global (this module);
* ``reinhard-local`` — Reinhard et al. 2002 dodging and burning (:mod:`.tonemap_local`);
* ``drago``          — Drago et al. 2003 adaptive logarithmic (:mod:`.tonemap_drago`);
* ``durand``         — Durand & Dorsey 2002 bilateral, bilateral-grid filter (:mod:`.tonemap_durand`).

The global operator:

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

import inspect
import math

import numpy as np
import pyopencl as cl

from .context import kernel, runtime
from .tonemap_common import check_radiance, log_average_luminance, srgb8_tables
from .tonemap_drago import drago
from .tonemap_durand import durand
from .tonemap_local import reinhard_local

__all__ = ["OPERATORS", "tonemap", "reinhard_global", "reinhard_local", "drago", "durand", "log_average_luminance"]


def reinhard_global(
    radiance: np.ndarray, key: float = 0.18, white: float | None = None, delta: float = 1e-6
) -> np.ndarray:
    """8-bit sRGB preview (H×W×3 uint8) of a linear radiance map, Reinhard et al. 2002 global.

    ``white`` is the smallest luminance mapped to pure white, in the map's own
    units; ``None`` uses the map's maximum.
    """
    if not 0 < key < math.inf:
        raise ValueError(f"key must be finite and > 0, got {key}")
    if white is not None and not white > 0:
        raise ValueError(f"white must be > 0, got {white}")
    rgb = check_radiance(radiance, finite=False)  # log_average_luminance checks in its pass
    rt = runtime()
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
    # zero-copy output on CPU devices (the map below only makes the host view coherent)
    obuf = cl.Buffer(rt.context, mf.WRITE_ONLY | (mf.USE_HOST_PTR if rt.is_cpu else 0),
                     **({"hostbuf": out} if rt.is_cpu else {"size": out.nbytes}))
    knl = kernel("tonemap.cl", "reinhard_global")  # 16 pixels per work-item
    knl.set_args(ibuf, np.int32(npix), np.float32(scale), np.float32(inv_white2), *srgb8_tables(), obuf)
    cl.enqueue_nd_range_kernel(rt.queue, knl, (-(-npix // 16),), None)
    if rt.is_cpu:
        mapped, evt = cl.enqueue_map_buffer(rt.queue, obuf, cl.map_flags.READ, 0, out.shape, out.dtype)
        evt.wait()
        mapped.base.release()
    else:
        cl.enqueue_copy(rt.queue, out, obuf).wait()
    return out


OPERATORS = {
    "reinhard": reinhard_global,
    "reinhard-local": reinhard_local,
    "drago": drago,
    "durand": durand,
}


def tonemap(radiance: np.ndarray, operator: str = "reinhard", **params) -> np.ndarray:
    """H×W×3 uint8 sRGB preview of a linear radiance map with the named operator.

    ``params`` are the operator's keyword options (e.g. ``key``, ``phi``,
    ``epsilon`` for ``reinhard-local``; ``bias`` for ``drago``; ``contrast``,
    ``sigma_space``, ``sigma_range`` for ``durand``); ``None`` values mean the
    operator's default. Unknown operators or options raise ValueError.
    """
    fn = OPERATORS.get(operator)
    if fn is None:
        raise ValueError(f"unknown tone-mapping operator {operator!r} (use {', '.join(OPERATORS)})")
    given = {k: v for k, v in params.items() if v is not None}
    accepted = set(inspect.signature(fn).parameters) - {"radiance"}
    unknown = sorted(set(given) - accepted)
    if unknown:
        raise ValueError(f"operator {operator!r} has no option {unknown[0]!r} (options: {', '.join(sorted(accepted))})")
    return fn(radiance, **given)
