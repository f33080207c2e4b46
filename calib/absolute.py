"""Absolute (photometric) calibration: one scale factor from relative radiance to cd/m²; pure numpy.

A merged radiance map is relative: E = g(z)/Δt in the units of the response
curve.  For a fixed camera, lens, aperture and ISO the map is proportional to
scene radiance, so one factor k turns it into absolute units (the approach of
Inanici, "Evaluation of high dynamic range photography as a luminance data
acquisition system", Lighting Res. Technol. 38(2), 2006: a luminance-meter
reading of a grey target fixes the scale).

* Photometric luminance of linear RGB in linear sRGB / ITU-R BT.709 primaries
  with a D65 white (IEC 61966-2-1): Y = 0.2126 R + 0.7152 G + 0.0722 B
  (:data:`LUMINANCE_WEIGHTS`, :func:`luminance`).
* Reference: a luminance meter's reading L (cd/m²) over a marked region
  (x, y, w, h) of the map, or a grey card of reflectance ρ under illuminance
  E_v (lux), whose luminance is L = ρ·E_v/π (a Lambertian reflector;
  :func:`grey_card_luminance`).
* k = L / mean_region(Y(E)): the meter integrates luminance over its field,
  so the region's *mean* luminance is compared, not a median.
* Applying: every channel is multiplied by k (:func:`to_luminance_units`), so
  the map's RGB stays in the same primaries and its Y is in cd/m²; an EXR
  then carries OpenEXR's ``whiteLuminance`` = 1.0 (the luminance, in cd/m², of
  RGB (1, 1, 1)) and ``chromaticities`` = :data:`REC709_CHROMATICITIES`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "AbsoluteScale",
    "LUMINANCE_WEIGHTS",
    "REC709_CHROMATICITIES",
    "UNITS_CD_M2",
    "calibrate_absolute",
    "grey_card_luminance",
    "luminance",
    "parse_region",
    "region_mean_luminance",
    "to_luminance_units",
]

#: Rec. 709 / sRGB luminance weights of linear R, G, B.
LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])
#: OpenEXR ``chromaticities`` (red x, y, green x, y, blue x, y, white x, y): Rec. 709 primaries, D65.
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)
#: The units string hdrcap writes for absolute maps.
UNITS_CD_M2 = "cd/m2"


@dataclass(frozen=True)
class AbsoluteScale:
    """k such that k·Y(relative map) is luminance in cd/m², and how it was measured."""

    factor: float
    reference_cd_m2: float
    region: tuple[int, int, int, int]
    measured_relative: float
    method: str = "meter"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.factor) and self.factor > 0):
            raise ValueError(f"absolute scale: factor must be finite and > 0, got {self.factor!r}")

    def as_dict(self) -> dict[str, Any]:
        return {"factor": float(self.factor), "reference_cd_m2": float(self.reference_cd_m2),
                "region": [int(v) for v in self.region], "measured_relative": float(self.measured_relative),
                "method": self.method, "info": self.info}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AbsoluteScale":
        try:
            return cls(factor=float(d["factor"]), reference_cd_m2=float(d["reference_cd_m2"]),
                       region=tuple(int(v) for v in d["region"]),  # type: ignore[arg-type]
                       measured_relative=float(d["measured_relative"]), method=str(d.get("method", "meter")),
                       info=dict(d.get("info") or {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"absolute scale record: missing or malformed field {exc}") from None


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Y = 0.2126 R + 0.7152 G + 0.0722 B of an H×W×3 (or N×3) linear RGB array, float64."""
    a = np.asarray(rgb, dtype=np.float64)
    if a.shape[-1] != 3:
        raise ValueError(f"expected RGB in the last axis, got shape {a.shape}")
    return a @ LUMINANCE_WEIGHTS


def grey_card_luminance(reflectance: float, illuminance_lux: float) -> float:
    """Luminance (cd/m²) of a Lambertian card: L = ρ·E_v/π."""
    if not (math.isfinite(reflectance) and 0 < reflectance <= 1):
        raise ValueError(f"reflectance must be in (0, 1], got {reflectance!r}")
    if not (math.isfinite(illuminance_lux) and illuminance_lux > 0):
        raise ValueError(f"illuminance must be > 0 lux, got {illuminance_lux!r}")
    return float(reflectance) * float(illuminance_lux) / math.pi


def parse_region(text: str) -> tuple[int, int, int, int]:
    """``"x,y,w,h"`` (pixels, integers) → tuple; ValueError naming the problem."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 4:
        raise ValueError(f"region {text!r}: expected x,y,w,h (four integers)")
    try:
        x, y, w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"region {text!r}: expected x,y,w,h (four integers)") from None
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise ValueError(f"region {text!r}: x, y must be >= 0 and w, h > 0")
    return x, y, w, h


def region_mean_luminance(radiance: np.ndarray, region: Sequence[int]) -> float:
    """Mean Y over the region (x, y, w, h) of an H×W×3 map; ValueError if it leaves the map or is not > 0."""
    r = np.asarray(radiance)
    if r.ndim != 3 or r.shape[2] != 3:
        raise ValueError(f"radiance must be H×W×3, got {r.shape}")
    x, y, w, h = (int(v) for v in region)
    height, width = r.shape[:2]
    if x < 0 or y < 0 or w <= 0 or h <= 0 or x + w > width or y + h > height:
        raise ValueError(f"region {x},{y},{w},{h} is not inside the {width}x{height} map")
    y_mean = float(luminance(r[y:y + h, x:x + w]).mean())
    if not (math.isfinite(y_mean) and y_mean > 0):
        raise ValueError(f"region {x},{y},{w},{h}: mean luminance {y_mean!r} is not positive")
    return y_mean


def calibrate_absolute(
    radiance: np.ndarray,
    region: Sequence[int],
    luminance_cd_m2: float,
    method: str = "meter",
    info: dict[str, Any] | None = None,
) -> AbsoluteScale:
    """The factor k = L / mean Y over ``region`` of a relative map (see the module docstring)."""
    if not (math.isfinite(luminance_cd_m2) and luminance_cd_m2 > 0):
        raise ValueError(f"reference luminance must be > 0 cd/m², got {luminance_cd_m2!r}")
    measured = region_mean_luminance(radiance, region)
    return AbsoluteScale(factor=float(luminance_cd_m2) / measured, reference_cd_m2=float(luminance_cd_m2),
                         region=tuple(int(v) for v in region), measured_relative=measured,  # type: ignore[arg-type]
                         method=method, info=dict(info or {}))


def to_luminance_units(radiance: np.ndarray, scale: AbsoluteScale | float) -> np.ndarray:
    """The map times k (H×W×3 float32): RGB in the same primaries whose Y is cd/m²."""
    k = scale.factor if isinstance(scale, AbsoluteScale) else float(scale)
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"absolute scale must be finite and > 0, got {k!r}")
    return (np.asarray(radiance, dtype=np.float32) * np.float32(k)).astype(np.float32)
