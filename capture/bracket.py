"""Bracket planning: a series of exposures around a centre, snapped to the camera's speeds.

A bracket is planned in nominal values (the marked speeds of :mod:`capture.shutter`, what a
camera accepts) while radiometry uses the true times (:attr:`FrameMeta.exposure_s`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from capture.camera import Camera, Frame
from capture.shutter import nominal_shutter_speeds, parse_exposure_time, snap_to_supported, true_time_for_nominal

__all__ = [
    "parse_exposure_time",
    "nominal_shutter_speeds",
    "true_time_for_nominal",
    "snap_to_supported",
    "plan_bracket",
    "Bracket",
    "capture_bracket",
]

def plan_bracket(center_s: float, ev_step: float, count: int, supported: Sequence[float]) -> list[float]:
    """Nominal times ``center·2**(ev_step·(i − (count−1)/2))``, each snapped, ascending.

    Speeds that collapse onto the same supported value at the camera's limits
    are returned once, so the result may be shorter than ``count``; callers
    check ``len()``.  Raises :class:`ValueError` for ``count < 1``,
    ``ev_step <= 0`` or ``center_s <= 0``.
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"bracket count must be an integer >= 1, got {count!r}")
    if not math.isfinite(ev_step) or ev_step <= 0:
        raise ValueError(f"bracket EV step must be > 0, got {ev_step!r}")
    if not math.isfinite(center_s) or center_s <= 0:
        raise ValueError(f"bracket centre exposure must be > 0 s, got {center_s!r}")
    half = (count - 1) / 2
    snapped = {snap_to_supported(center_s * 2.0 ** (ev_step * (i - half)), supported) for i in range(count)}
    return sorted(snapped)


@dataclass
class Bracket:
    """Frames of one exposure series, sorted by exposure time ascending."""

    frames: list[Frame]

    def __post_init__(self) -> None:
        self.frames = sorted(self.frames, key=lambda f: f.meta.exposure_s)

    @property
    def times_s(self) -> np.ndarray:
        """Per-frame exposure times in seconds (true when known), float64."""
        return np.array([f.meta.exposure_s for f in self.frames], dtype=np.float64)

    @property
    def pixels(self) -> list[np.ndarray]:
        """Per-frame pixel arrays, in the same order as :attr:`times_s`."""
        return [f.pixels for f in self.frames]

    def __len__(self) -> int:
        return len(self.frames)


def capture_bracket(camera: Camera, nominal_times_s: Sequence[float]) -> Bracket:
    """Capture one frame per requested nominal time (snapped by the camera)."""
    times = list(nominal_times_s)
    if not times:
        raise ValueError("capture_bracket needs at least one exposure time")
    frames: list[Frame] = []
    for t in times:
        camera.set_exposure(float(t))
        frames.append(camera.capture())
    return Bracket(frames)
