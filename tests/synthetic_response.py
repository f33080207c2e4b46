"""A synthetic camera with a known response, for the response-curve tests.

A textured radiance field that is log-uniform over 1:1e4, a known per-channel
forward response with toe and shoulder (a Hill / log-logistic curve, i.e. an
S-curve in log exposure, with a different exponent per channel), Poisson shot
noise on a 30000 e- full well plus 2 e- read noise, saturation after the
noise, 8-bit quantisation ``round(255 f(x))``, and 7 exposures 2 stops apart.
The truth is ``f^{-1}(z / 255)`` normalised at code 128, compared in stops
(log2). Self-contained: nothing of the project's own simulated camera.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from calib.debevec import calibrate_debevec

K = 0.35
EXPONENTS = (0.8, 0.9, 1.0)  # R, G, B: different "gammas"
FULL_WELL = 30000.0
READ_NOISE_E = 2.0
TIMES = 4.0 ** np.arange(7)  # 7 exposures, 2 stops apart
TINT = np.array([1.0, 0.8, 0.6])
H = 384
MARGIN = 10
LO, HI = 5, 250  # codes compared against the truth


def forward(x: np.ndarray, n: float) -> np.ndarray:
    """Hill curve: f(0)=0, f(1)=1, logistic in ln x (toe + shoulder)."""
    xn = np.power(x, n)
    return xn * (1.0 + K**n) / (xn + K**n)


def inverse(y: np.ndarray, n: float) -> np.ndarray:
    return K * np.power(y / (1.0 + K**n - y), 1.0 / n)


def true_log2_inverse(exponents=EXPONENTS) -> np.ndarray:
    y = np.arange(256) / 255.0
    with np.errstate(divide="ignore"):
        g = np.stack([np.log2(inverse(y, n)) for n in exponents])
    return g - g[:, 128:129]


def radiance(size: int, seed: int) -> np.ndarray:
    """Textured field, log-uniform over 1:1e4 (rank-transformed noise), RGB tint."""
    rng = np.random.default_rng(seed)
    a = gaussian_filter(rng.standard_normal((size, size)), 1.5)
    a += 0.5 * gaussian_filter(rng.standard_normal((size, size)), 6.0)
    u = (np.argsort(np.argsort(a.ravel())) + 0.5) / a.size
    e = 10.0 ** (-4.0 * u).reshape(size, size)
    return e[..., None] * TINT


def shoot(e: np.ndarray, seed: int, exponents=EXPONENTS) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    frames = []
    for t in TIMES:
        electrons = rng.poisson(np.minimum(e * t, 2.0) * FULL_WELL)
        x = np.clip((electrons + rng.normal(0.0, READ_NOISE_E, e.shape)) / FULL_WELL, 0, 1)
        chans = [np.round(255.0 * forward(x[..., c], exponents[c])) for c in range(e.shape[2])]
        frames.append(np.stack(chans, axis=-1).astype(np.uint8))
    return frames


def stops_error(log2_curve: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    d = (log2_curve - ref)[:, LO : HI + 1]
    return float(np.sqrt(np.mean(d**2))), float(np.abs(d).max())


def opencv_log2(frames: list[np.ndarray]) -> np.ndarray:
    cal = cv2.createCalibrateDebevec()
    crv = cal.process([np.ascontiguousarray(f[..., ::-1]) for f in frames], TIMES.astype(np.float32))
    inv = crv[:, 0, ::-1].T.astype(np.float64)  # (256,1,3) BGR -> (3,256) RGB
    return np.log2(inv / inv[:, 128:129])


def make_scene() -> dict[str, object]:
    """The brackets the tests share: aligned, misaligned (every frame a different crop), half resolution,
    and the aligned bracket's Debevec curve."""
    big = radiance(H + 2 * MARGIN, seed=0)
    centre = big[MARGIN : MARGIN + H, MARGIN : MARGIN + H]
    frames = shoot(centre, seed=10)
    # Misaligned bracket: every frame a different crop (content enters/leaves).
    offsets = np.random.default_rng(0).integers(-MARGIN, MARGIN + 1, size=(len(TIMES), 2))
    big_frames = shoot(big, seed=20)
    shifted = [
        big_frames[j][MARGIN + dy : MARGIN + dy + H, MARGIN + dx : MARGIN + dx + H].copy()
        for j, (dy, dx) in enumerate(offsets)
    ]
    # Half-resolution sensor: radiance area-averaged 2x2, then shot.
    half = centre.reshape(H // 2, 2, H // 2, 2, 3).mean(axis=(1, 3))
    return {
        "frames": frames,
        "shifted": shifted,
        "offsets": offsets,
        "half": shoot(half, seed=30),
        "curve": calibrate_debevec(frames, TIMES),
    }
