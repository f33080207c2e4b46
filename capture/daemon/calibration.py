"""Which response curve the daemon merges with, and the per-bracket calibration-drift check.

Curve: the camera's current curve in the calibration store
(:class:`calib.store.CalibrationStore.current_curve`, pinned else newest; the
daemon opens the store read-only, any settings). Without one the daemon says
so and, per ``calibration.on_missing_curve``, either recovers a curve from the
first bracket (Debevec & Malik 1997) and reuses it for the rest of the run —
every map of a run on one radiometric scale; the recovered curve is not
written to the store, that is the calibration command's job — or refuses to
start (exit code 2). 16-bit (raw) frames are linear and need no curve.

Drift: every merged bracket is checked with
:func:`calib.consistency.bracket_consistency` (RMS disagreement, in stops,
between exposure-normalised radiance estimates of co-located well-exposed
pixels across frame pairs). When the last ``drift_window`` brackets all
exceed ``drift_threshold_stops`` a "calibration drift" warning is logged once
and the ``hdrcap_calibration_drift`` gauge goes to 1, back to 0 (with a log
line) when a bracket agrees again.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import CameraIdentity
from .config import ConfigError
from .logs import event

__all__ = ["CurveChoice", "choose_curve", "DriftMonitor"]

log = logging.getLogger("hdrcap.daemon.calibration")


@dataclass(frozen=True)
class CurveChoice:
    inverse: np.ndarray | None  # 3×256, or None: recover from the first bracket / linear
    curve_id: int | None
    source: str  # "store" | "recover"
    store_path: Path | None
    noise: object | None = None  # merge_cl.noise.NoiseModel stored by `hdrcap calibrate`, else fitted per bracket


def choose_curve(identity: CameraIdentity, store_path: Path | None, on_missing: str) -> CurveChoice:
    """Look the camera's current curve up in the store (read-only); apply ``on_missing`` without one."""
    from calib.store import CalibrationStore, CameraKey, StoreError, default_store_path

    path = Path(store_path) if store_path is not None else default_store_path()
    key = CameraKey(identity.make, identity.model, identity.serial)
    from merge_cl.noise import NoiseModel

    stored = noise_record = None
    if path.exists():
        try:
            with CalibrationStore(path, readonly=True) as store:
                stored = store.current_curve(key)
                noise_record = store.current_noise_model(key)
        except StoreError as exc:
            raise ConfigError(f"calibration.store: {exc}") from None
    who = f"{identity.make} {identity.model} {identity.serial}"
    noise = None
    if noise_record is not None:
        noise = NoiseModel(**noise_record.value)
        event(log, logging.INFO, "noise_from_store", f"using noise model {noise_record.id} from {path} for {who}",
              noise_id=noise_record.id, store=str(path))
    if stored is not None:
        event(log, logging.INFO, "curve_from_store", f"using curve {stored.id} from {path} for {who}",
              curve_id=stored.id, store=str(path))
        return CurveChoice(np.asarray(stored.curve.inverse, dtype=np.float64), stored.id, "store", path, noise)
    if on_missing == "refuse":
        raise ConfigError(f"calibration.on_missing_curve: no curve for camera {who} in {path} "
                          f"(calibrate it first, or set on_missing_curve = \"recover\")")
    event(log, logging.WARNING, "no_stored_curve", f"no curve for camera {who} in {path}: "
          "recovering one from the first bracket", store=str(path))
    return CurveChoice(None, None, "recover", path, noise)


class DriftMonitor:
    def __init__(self, threshold_stops: float, window: int, metrics) -> None:
        self.threshold, self.window, self.metrics = threshold_stops, window, metrics
        self._recent: deque[float] = deque(maxlen=window)
        self.drifting = False

    def check(self, frames: Sequence[np.ndarray], times_s: np.ndarray, inverse: np.ndarray,
              offsets: Sequence[tuple[int, int]] | None) -> float | None:
        """RMS disagreement (stops) of this bracket with ``inverse``; updates the drift state."""
        from calib.consistency import bracket_consistency

        if frames[0].dtype != np.uint8:
            return None
        try:
            rep = bracket_consistency(list(frames), np.asarray(times_s, dtype=np.float64), inverse, offsets)
        except ValueError as exc:  # e.g. no well-exposed co-located pixels in any pair
            event(log, logging.DEBUG, "consistency_skipped", f"calibration check skipped: {exc}")
            return None
        rms = float(rep.rms_stops)
        if not np.isfinite(rms) or rep.n_samples == 0:
            return None
        self.metrics.set("hdrcap_calibration_rms_stops", rms)
        self._recent.append(rms)
        sustained = len(self._recent) == self.window and min(self._recent) > self.threshold
        if sustained and not self.drifting:
            event(log, logging.WARNING, "calibration_drift",
                  f"calibration drift: the last {self.window} brackets disagree with the curve by "
                  f">{self.threshold:g} stops RMS (latest {rms:.3f}); recalibrate the camera",
                  rms_stops=rms, window=self.window)
        elif self.drifting and rms <= self.threshold:
            event(log, logging.INFO, "calibration_drift_cleared", f"bracket agrees with the curve again ({rms:.3f} stops)")
        self.drifting = sustained or (self.drifting and rms > self.threshold)
        self.metrics.set("hdrcap_calibration_drift", 1.0 if self.drifting else 0.0)
        return rms
