"""Accuracy measures against the simulated camera's ground truth (shared by tests and bench)."""

from __future__ import annotations

import numpy as np


def seen_mask(radiance_true: np.ndarray, times_s, inverse_response: np.ndarray, lo: int = 5, hi: int = 250) -> np.ndarray:
    """Pixels (per channel) that some frame recorded between codes ``lo`` and ``hi``.

    Decided from the noise-free truth: E·t_k lies between the true inverse
    response's values at ``lo`` and ``hi`` for at least one exposure.
    """
    x_lo = inverse_response[:, lo][None, None, :]
    x_hi = inverse_response[:, hi][None, None, :]
    seen = np.zeros(radiance_true.shape, bool)
    for t in np.asarray(times_s, dtype=np.float64):
        x = radiance_true * t
        seen |= (x >= x_lo) & (x <= x_hi)
    return seen


def log2_errors_after_scale(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """log2(estimate/truth) over ``mask`` after the best single scale per channel (mean log ratio)."""
    est = np.asarray(estimate, dtype=np.float64)
    out = []
    for c in range(3):
        m = mask[..., c]
        d = np.log2(np.maximum(est[..., c][m], 1e-30)) - np.log2(truth[..., c][m])
        out.append(d - d.mean())
    return np.concatenate(out)


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))
