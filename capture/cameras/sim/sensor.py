"""Photon-transfer sensor model of the simulator (EMVA 1288 linear camera model).

For a normalised exposure X = E·t (scene radiance in full wells per second
times the true exposure time; X = 1 is clipping) a pixel collects a mean of
μ = X·Q electrons, where Q = full_well·100/ISO is the charge at clipping:
raising ISO applies analog gain before the ADC, so the ADC saturates at
fewer electrons (ISO 200 clips at half the full well, with correspondingly
more relative shot noise).  X itself — and with it the radiometric
convention E = g(z)/t — does not depend on ISO.

Noise, per pixel and channel, independent:

* shot noise: Poisson(μ).  Below :data:`POISSON_MEAN_LIMIT` electrons it is
  drawn exactly; above, the normal approximation N(μ, μ) is used (the
  Poisson skewness 1/√μ is below 0.19 there), which is also what makes 12 MP
  frames fast: ``Generator.poisson`` is slow on large arrays;
* read noise: N(0, σ_r²) electrons, added to the shot-noise sample (for the
  normal branch the two are drawn as one N(μ, μ + σ_r²) sample).

No dark current or offset.  The electron count is clipped to [0, Q] and
returned as X' = e/Q ∈ [0, 1] (float32).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["POISSON_MEAN_LIMIT", "SensorModel", "noise_rng"]

#: Means (electrons) at or below this are drawn from a true Poisson distribution.
POISSON_MEAN_LIMIT = 30.0

_NOISE_STREAM = 0x5E2502


def noise_rng(seed: int, sequence: int) -> np.random.Generator:
    """The PCG64 generator of frame ``sequence`` of a camera seeded with ``seed``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(sequence), _NOISE_STREAM])))


@dataclass(frozen=True)
class SensorModel:
    """Full well (electrons at ISO 100), read noise (electrons rms) and ISO."""

    full_well: float = 20000.0
    read_noise: float = 3.0
    iso: float = 100.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.full_well) or self.full_well < 1.0:
            raise ValueError(f"full_well must be >= 1 electron, got {self.full_well!r}")
        if not np.isfinite(self.read_noise) or self.read_noise < 0.0:
            raise ValueError(f"read_noise must be >= 0 electrons, got {self.read_noise!r}")
        if not np.isfinite(self.iso) or self.iso <= 0.0:
            raise ValueError(f"iso must be > 0, got {self.iso!r}")

    @property
    def clip_electrons(self) -> float:
        """Q: electrons at clipping (X = 1) at the selected ISO."""
        return float(self.full_well) * 100.0 / float(self.iso)

    def expose(self, exposure: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy, clipped normalised exposure X' (float32, same shape) for mean exposure X."""
        x = np.asarray(exposure, dtype=np.float32)
        q = np.float32(self.clip_electrons)
        mean = x * q
        np.maximum(mean, np.float32(0.0), out=mean)
        z = rng.standard_normal(mean.shape, dtype=np.float32)
        low = mean <= np.float32(POISSON_MEAN_LIMIT)
        rn2 = np.float32(self.read_noise) ** 2
        electrons = np.sqrt(mean + rn2)
        electrons *= z
        electrons += mean
        if low.any():
            mu = mean[low]
            electrons[low] = rng.poisson(mu).astype(np.float32) + np.float32(self.read_noise) * z[low]
        np.clip(electrons, np.float32(0.0), q, out=electrons)
        electrons /= q
        return electrons
