"""The noise bound of a merge on the simulated camera (shared by tests and bench/accuracy.py).

Per pixel and channel, the Cramér–Rao bound on ln E from the frames that did
not clip: ``var(ln E) >= 1 / sum_k I_k`` with, for frame k at noise-free
normalised exposure ``X = E·t_k`` (``capture.cameras.sim.sensor``: X = 1 is clipping),

    I_k = X² / (X / Q + (σ_r / Q)² + Δ_k² / 12)

Q the electrons at clipping (full well · 100 / ISO), σ_r the read noise and Δ_k
the quantisation step of X at that level: the slope of the true inverse
response at the frame's code for 8-bit frames, ``1 / (2^bits − 1)`` for raw.
Frames whose noise-free code is 0 or at the top code count as clipped.
"""

from __future__ import annotations

import numpy as np


def bound_variance(radiance: np.ndarray, times_s, sensor, inverse_response: np.ndarray | None = None,
                   raw_bits: int = 0) -> np.ndarray:
    """Per-pixel, per-channel lower bound of var(ln E) (inf where no frame is unclipped)."""
    q_e = float(sensor.clip_electrons)
    read = float(sensor.read_noise) / q_e
    info = np.zeros(radiance.shape)
    if raw_bits:
        top = 2**raw_bits - 1
    else:
        inv = np.asarray(inverse_response, np.float64)
        slope = np.gradient(inv, axis=1)
    for t in np.asarray(times_s, np.float64):
        x = radiance * t
        if raw_bits:
            code = np.rint(x * top)
            ok = (code >= 1) & (code < top)
            dq = np.full(x.shape, 1.0 / top)
        else:
            ok = np.zeros(x.shape, bool)
            dq = np.ones(x.shape)
            for c in range(3):
                code = np.searchsorted(0.5 * (inv[c, 1:] + inv[c, :-1]), x[..., c])  # nearest code
                ok[..., c] = (code >= 1) & (code < 255) & (x[..., c] < 1.0)
                dq[..., c] = slope[c][np.clip(code, 0, 255)]
        var = x / q_e + read**2 + dq**2 / 12.0
        info += np.where(ok, x**2 / var, 0.0)
    with np.errstate(divide="ignore"):
        return 1.0 / info


def bound_rms_stops(radiance: np.ndarray, mask: np.ndarray, times_s, sensor,
                    inverse_response: np.ndarray | None = None, raw_bits: int = 0) -> float:
    """RMS (over ``mask``) of the bound's standard deviation of log2 E, in stops."""
    v = bound_variance(radiance, times_s, sensor, inverse_response, raw_bits)[mask]
    return float(np.sqrt(np.mean(v)) / np.log(2.0))
