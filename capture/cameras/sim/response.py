"""Camera response curves of the simulator and their ground-truth inverses.

A response curve maps the normalised, clipped sensor exposure X' ∈ [0, 1]
(1 = full well) to a display value f_c(X') ∈ [0, 1] per RGB channel; the
8-bit code is ``round(255·f_c(X'))``.  Every curve is strictly increasing
with f(0) = 0 and f(1) = 1, so the inverse response g = f⁻¹ of Debevec &
Malik (SIGGRAPH 1997) exists and :func:`inverse_response` tabulates it.

Curves:

* ``linear``  – f(x) = x.
* ``gamma``   – f(x) = x^(1/2.2).
* ``srgb``    – the IEC 61966-2-1 transfer function (linear toe below
  0.0031308, then 1.055·x^(1/2.4) − 0.055).
* ``filmic``  – J. Hable's filmic operator ("Uncharted 2", GDC 2010),
  h(x) = (x(Ax+CB)+DE)/(x(Ax+B)+DF) − E/F, normalised as
  f(x) = h(w·x)/h(w) with white point w = 11.2: toe at the bottom,
  shoulder at the top, strictly increasing.
* ``perchannel`` – different curves per channel: R gamma 1/1.8, G sRGB,
  B filmic with a softer shoulder (w = 6) — a stand-in for cameras whose
  colour channels do not share one response.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["ResponseCurve", "CURVES", "get_curve", "inverse_response", "encode_8bit"]

ChannelFn = Callable[[np.ndarray], np.ndarray]


def _linear(x: np.ndarray) -> np.ndarray:
    return np.asarray(x).copy()


def _power(gamma: float) -> ChannelFn:
    def f(x: np.ndarray) -> np.ndarray:
        return np.power(x, x.dtype.type(1.0 / gamma))

    return f


def _srgb(x: np.ndarray) -> np.ndarray:
    t = x.dtype.type
    lin = x * t(12.92)
    pw = t(1.055) * np.power(np.maximum(x, t(0.0031308)), t(1.0 / 2.4)) - t(0.055)
    return np.where(x <= t(0.0031308), lin, pw)


def _hable(white: float) -> ChannelFn:
    a, b, c, d, e, fconst = 0.15, 0.50, 0.10, 0.20, 0.02, 0.30

    def h(v: np.ndarray) -> np.ndarray:
        return (v * (a * v + c * b) + d * e) / (v * (a * v + b) + d * fconst) - e / fconst

    norm = float(h(np.float64(white)))

    def f(x: np.ndarray) -> np.ndarray:
        t = x.dtype.type
        return (h(x * t(white)) / t(norm)).astype(x.dtype, copy=False)

    return f


@dataclass(frozen=True)
class ResponseCurve:
    """A named per-channel response: ``channels[c]`` maps X' ∈ [0,1] → [0,1]."""

    name: str
    channels: tuple[ChannelFn, ChannelFn, ChannelFn]

    def forward(self, x: np.ndarray) -> np.ndarray:
        """f_c(X') for an ``…×3`` array (float32 or float64), same dtype."""
        x = np.asarray(x)
        if x.shape[-1] != 3:
            raise ValueError(f"expected an ...x3 RGB array, got shape {x.shape}")
        if x.dtype not in (np.float32, np.float64):
            x = x.astype(np.float64)
        out = np.empty_like(x)
        for c in range(3):
            out[..., c] = self.channels[c](np.clip(x[..., c], 0.0, 1.0))
        return out


CURVES: dict[str, ResponseCurve] = {
    "linear": ResponseCurve("linear", (_linear, _linear, _linear)),
    "gamma": ResponseCurve("gamma", (_power(2.2),) * 3),
    "srgb": ResponseCurve("srgb", (_srgb,) * 3),
    "filmic": ResponseCurve("filmic", (_hable(11.2),) * 3),
    "perchannel": ResponseCurve("perchannel", (_power(1.8), _srgb, _hable(6.0))),
}


def get_curve(curve: str | ResponseCurve) -> ResponseCurve:
    """Look a curve up by name (``ValueError`` listing the names if unknown)."""
    if isinstance(curve, ResponseCurve):
        return curve
    try:
        return CURVES[curve]
    except KeyError:
        raise ValueError(f"unknown response curve {curve!r} (choose from {', '.join(CURVES)})") from None


def encode_8bit(x: np.ndarray, curve: str | ResponseCurve) -> np.ndarray:
    """8-bit codes ``round(255·f_c(X'))`` of an H×W×3 normalised exposure, uint8."""
    y = get_curve(curve).forward(x)
    y *= y.dtype.type(255.0)
    np.rint(y, out=y)
    np.clip(y, 0, 255, out=y)
    return y.astype(np.uint8)


def _invert(fn: ChannelFn, targets: np.ndarray, iterations: int = 64) -> np.ndarray:
    """Vectorised bisection for f(x) = target on [0, 1] (f strictly increasing)."""
    lo = np.zeros_like(targets)
    hi = np.ones_like(targets)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = fn(mid) < targets
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def inverse_response(curve: str | ResponseCurve) -> np.ndarray:
    """Ground-truth inverse response table, shape (3, 256), float64.

    Entry ``[c, z]`` is f_c⁻¹(z/255), the normalised exposure X' whose code is
    exactly z (the centre of code z's quantisation bin in f-space).  Code 0
    has no positive pre-image, so ``[c, 0]`` is f_c⁻¹(0.5/255)/2 — the middle
    of the exposure interval that rounds to 0 — keeping the table positive
    for log-domain merging.  ``[c, 255] == 1`` (full well).
    """
    rc = get_curve(curve)
    targets = np.arange(256, dtype=np.float64) / 255.0
    table = np.empty((3, 256), dtype=np.float64)
    for c in range(3):
        table[c] = _invert(rc.channels[c], targets)
        table[c, 0] = _invert(rc.channels[c], np.array([0.5 / 255.0]))[0] / 2.0
        table[c, 255] = 1.0
    return table
