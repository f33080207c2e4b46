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
:func:`calib.consistency.bracket_consistency` (disagreement, in stops,
between exposure-normalised radiance estimates of co-located well-exposed
pixels across frame pairs). The drift figure is its *systematic* part (the
RMS of the mean disagreement per half-stop exposure level), not the RMS of
every sample: noise, film grain and JPEG edges average out of it, a changed
curve or a wrong shutter does not — on real brackets with fresh curves the
RMS is 0.21–0.25 stops, above any useful threshold, the systematic part
0.08–0.13. When the last ``drift_window`` brackets all exceed
``drift_threshold_stops`` a "calibration drift" warning is logged once and
the ``hdrcap_calibration_drift`` gauge goes to 1, back to 0 (with a log line)
when a bracket agrees again. The catalog keeps the RMS (``consistency_rms``).

Flat field and absolute luminance (as ``hdrcap merge --flat-field
--units cd/m2``): with ``calibration.flat_field = true`` the radiance is
divided by the camera's current stored vignetting model
(:func:`calib.vignetting.correct_vignetting`'s gain); with ``output.units =
"cd/m2"`` it is multiplied by the stored absolute scale k
(:func:`calib.absolute.to_luminance_units`), so Y = 0.2126R + 0.7152G +
0.0722B is in cd/m². Both are looked up once at start, like the curve
(:func:`choose_calibration`), and folded into one per-pixel factor k / V
applied in place to the merged buffer. Choices: ``calibration.lens`` /
``calibration.aperture`` pick the exact stored settings of both records
(neither given: the camera's newest record of any settings, as
``hdrcap calibrate-flat``'s lookup); the absolute scale is looked up with
those same settings and no ISO key; a missing record or store is a
:class:`ConfigError` naming the key (exit 2), and a vignetting model for
another frame size discards each bracket with a message naming the key.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from calib.camera_calibration import CameraCalibration

from ..camera import CameraIdentity
from .config import ConfigError
from .logs import event

__all__ = ["choose_calibration", "DriftMonitor"]

log = logging.getLogger("hdrcap.daemon.calibration")


def choose_calibration(identity: CameraIdentity, store_path: Path | None, on_missing: str, flat_field: bool = False,
                       units: str = "relative", lens: str | None = None,
                       aperture: float | None = None) -> CameraCalibration:
    """The camera's records, looked up once at start (:func:`calib.camera_calibration.load_calibration`,
    read-only): curve and noise model, and the flat field / absolute scale when
    ``calibration.flat_field`` / ``output.units = "cd/m2"`` ask for them. Without a curve
    ``on_missing`` decides ("recover": from the first bracket; "refuse": ConfigError); a missing
    flat field or absolute scale is a ConfigError naming the key."""
    from calib.store import CameraKey, StoreError, default_store_path

    path = Path(store_path) if store_path is not None else default_store_path()
    key = CameraKey(identity.make, identity.model, identity.serial)
    settings: dict[str, str] = {}
    if lens is not None:
        settings["lens"] = lens
    if aperture is not None:
        settings["aperture"] = f"{float(aperture):g}"
    absolute = units == "cd/m2"
    wanted = [k for k, on in (("calibration.flat_field", flat_field), ("output.units", absolute)) if on]
    if wanted and not path.is_file():
        raise ConfigError(f"{wanted[0]}: calibration store {path} does not exist "
                          f"(run hdrcap calibrate-flat / calibrate-absolute)")
    try:
        cal = _load(path, key, settings, flat_field, absolute)
    except StoreError as exc:
        raise ConfigError(f"calibration.store: {exc}") from None
    _check_corrections(cal, key, settings, path, flat_field, absolute)
    _announce(cal, identity, path, on_missing)
    return cal


def _load(path: Path, key, settings: dict[str, str], flat_field: bool, absolute: bool) -> CameraCalibration:
    """The records, read from a damaged store too: the daemon runs on with what it can still read and says
    so (``store_damaged``); records that name a missing row are reported (``store_dangling``)."""
    from calib.camera_calibration import load_calibration
    from calib.store import CalibrationStore, StoreDamaged

    if not path.is_file():
        return load_calibration(path, key, settings, flat_field=flat_field, absolute=absolute)
    try:
        with CalibrationStore(path, readonly=True, allow_damaged=True) as store:
            if store.damage is not None:
                event(log, logging.ERROR, "store_damaged", f"calibration store {path} is damaged "
                      f"(quick_check: {store.damage}); using what it can still read", store=str(path))
            for text in store.dangling():
                event(log, logging.WARNING, "store_dangling", f"{path}: {text}; not used", store=str(path))
            return load_calibration(store, key, settings, flat_field=flat_field, absolute=absolute)
    except StoreDamaged as exc:
        event(log, logging.ERROR, "store_damaged", f"{exc}; no record could be read from it", store=str(path))
        return CameraCalibration(key, path)


def _check_corrections(cal: CameraCalibration, key, settings: dict[str, str], path: Path, flat_field: bool,
                       absolute: bool) -> None:
    which = f" with {settings}" if settings else ""
    if flat_field and cal.flat_field is None:
        raise ConfigError(f"calibration.flat_field: no vignetting model stored for {key}{which} in {path} "
                          "(run hdrcap calibrate-flat)")
    if absolute and cal.absolute is None:
        raise ConfigError(f"output.units: \"cd/m2\" but no absolute scale stored for {key}{which} in {path} "
                          "(run hdrcap calibrate-absolute)")


def _announce(cal: CameraCalibration, identity: CameraIdentity, path: Path, on_missing: str) -> None:
    """Log what was found (and refuse a missing curve when ``on_missing`` says so)."""
    who = f"{identity.make} {identity.model} {identity.serial}"
    if cal.noise is not None:
        event(log, logging.INFO, "noise_from_store", f"using noise model {cal.noise.id} from {path} for {who}",
              noise_id=cal.noise.id, store=str(path))
    if cal.curve is not None:
        event(log, logging.INFO, "curve_from_store", f"using curve {cal.curve.id} from {path} for {who}",
              curve_id=cal.curve.id, store=str(path))
    elif on_missing == "refuse":
        raise ConfigError(f"calibration.on_missing_curve: no curve for camera {who} in {path} "
                          f"(calibrate it first, or set on_missing_curve = \"recover\")")
    else:
        event(log, logging.WARNING, "no_stored_curve", f"no curve for camera {who} in {path}: "
              "recovering one from the first bracket", store=str(path))
    if cal.flat_field is not None:
        event(log, logging.INFO, "flat_field_from_store", f"flat field: vignetting model {cal.flat_field.id} from "
              f"{path} ({cal.flat_field.value.describe()})", vignetting_id=cal.flat_field.id, store=str(path))
    if cal.absolute is not None:
        k = float(cal.absolute.value.factor)
        event(log, logging.INFO, "absolute_from_store", f"units cd/m2: absolute scale {cal.absolute.id} from {path} "
              f"({k:.6g} cd/m² per unit)", absolute_id=cal.absolute.id, store=str(path))
        for line in cal.provenance_warnings(cal.curve_label or "recovered"):
            event(log, logging.WARNING, "absolute_provenance", line)


class DriftMonitor:
    def __init__(self, threshold_stops: float, window: int, metrics) -> None:
        self.threshold, self.window, self.metrics = threshold_stops, window, metrics
        self._recent: deque[float] = deque(maxlen=window)
        self.drifting = False

    def check(self, frames: Sequence[np.ndarray], times_s: np.ndarray, inverse_response: np.ndarray,
              offsets: Sequence[tuple[int, int]] | None) -> float | None:
        """RMS disagreement (stops) of this bracket with ``inverse_response`` (for the catalog); updates the
        drift state from its systematic part."""
        from calib.consistency import bracket_consistency

        if frames[0].dtype != np.uint8:
            return None
        try:
            rep = bracket_consistency(list(frames), np.asarray(times_s, dtype=np.float64), inverse_response, offsets)
        except ValueError as exc:  # e.g. no well-exposed co-located pixels in any pair
            event(log, logging.DEBUG, "consistency_skipped", f"calibration check skipped: {exc}")
            return None
        rms, sys_ = float(rep.rms_stops), float(rep.systematic_stops)
        if not (np.isfinite(rms) and np.isfinite(sys_)) or rep.n_samples == 0:
            return None
        self.metrics.set("hdrcap_calibration_rms_stops", rms)
        self.metrics.set("hdrcap_calibration_systematic_stops", sys_)
        self._recent.append(sys_)
        sustained = len(self._recent) == self.window and min(self._recent) > self.threshold
        if sustained and not self.drifting:
            event(log, logging.WARNING, "calibration_drift",
                  f"calibration drift: the last {self.window} brackets disagree with the curve by "
                  f">{self.threshold:g} stops (systematic part; latest {sys_:.3f}, RMS {rms:.3f}); "
                  "recalibrate the camera", systematic_stops=sys_, rms_stops=rms, window=self.window)
        elif self.drifting and sys_ <= self.threshold:
            event(log, logging.INFO, "calibration_drift_cleared",
                  f"bracket agrees with the curve again ({sys_:.3f} stops systematic)")
        self.drifting = sustained or (self.drifting and sys_ > self.threshold)
        self.metrics.set("hdrcap_calibration_drift", 1.0 if self.drifting else 0.0)
        return rms
