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

Flat field and absolute luminance (issue 6, as ``hdrcap merge --flat-field
--units cd/m2``): with ``calibration.flat_field = true`` the radiance is
divided by the camera's current stored vignetting model
(:func:`calib.vignetting.correct_vignetting`'s gain); with ``output.units =
"cd/m2"`` it is multiplied by the stored absolute scale k
(:func:`calib.absolute.to_luminance_units`), so Y = 0.2126R + 0.7152G +
0.0722B is in cd/m². Both are looked up once at start, like the curve
(:func:`choose_corrections`), and folded into one per-pixel factor k / V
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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import CameraIdentity
from .config import ConfigError
from .logs import event

__all__ = ["CurveChoice", "choose_curve", "recover_curve", "recover_measured_curve", "Corrections", "choose_corrections",
           "DriftMonitor"]

log = logging.getLogger("hdrcap.daemon.calibration")


@dataclass(frozen=True)
class CurveChoice:
    inverse: np.ndarray | None  # 3×256, or None: recover from the first bracket / linear
    curve_id: int | None
    source: str  # "store" | "recover"
    store_path: Path | None
    noise: object | None = None  # merge_cl.noise.NoiseModel stored by `hdrcap calibrate`, else fitted per bracket
    measured: np.ndarray | None = None  # 3×2 codes the stored curve was measured on (ResponseCurve.measured)


def recover_curve(pixels: Sequence[np.ndarray], times_s: np.ndarray, jpeg: bool = False,
                  offsets: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
    """The inverse response recovered from a run's first (8-bit) bracket (Debevec & Malik 1997,
    :func:`calib.debevec.calibrate_debevec`), from every pixel of every frame.

    Not from a strided subsample: in a shaken bracket each frame's subsample sees other scene points,
    and where the scene has structure at the step's period the frames' histograms stop describing
    the same scene (12 MP, shake ±8 px: 0.06–0.13 stops RMS off the true curve at steps 2 and 4,
    against 0.005 from every pixel; bench/NOTES.md item 37, which corrects item 29's explanation).
    Every pixel costs ~40–70 ms at 12 MP × 5 (the OpenCL histograms), once per run. Frames decoded
    from JPEG (``FrameMeta.jpeg``: a folder's JPEG files, a PTP camera's JPEGs, an MJPEG webcam) are
    sampled per exposure pair on the bracket's MTB ``offsets`` instead
    (:func:`capture.pipeline.recover_response`, bench/NOTES.md item 43).
    """
    from ..pipeline import recover_response

    return recover_response(pixels, times_s, jpeg, offsets)


def recover_measured_curve(pixels: Sequence[np.ndarray], times_s: np.ndarray, jpeg: bool = False,
                           offsets: Sequence[tuple[int, int]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`recover_curve` with the curve's measured code range (:attr:`calib.curve.ResponseCurve.measured`):
    ``(inverse, measured)``; the merge treats codes outside the range like clipped codes."""
    from ..pipeline import recover_curve as recover_response_curve

    curve = recover_response_curve(pixels, times_s, jpeg, offsets)
    return curve.inverse, curve.measured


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
        return CurveChoice(np.asarray(stored.curve.inverse, dtype=np.float64), stored.id, "store", path, noise,
                           stored.curve.measured)
    if on_missing == "refuse":
        raise ConfigError(f"calibration.on_missing_curve: no curve for camera {who} in {path} "
                          f"(calibrate it first, or set on_missing_curve = \"recover\")")
    event(log, logging.WARNING, "no_stored_curve", f"no curve for camera {who} in {path}: "
          "recovering one from the first bracket", store=str(path))
    return CurveChoice(None, None, "recover", path, noise)


@dataclass(frozen=True)
class Corrections:
    """The stored flat field and absolute scale the daemon applies after every merge.

    ``flat`` and ``absolute`` are :class:`calib.store.StoredModel` records
    (value :class:`calib.vignetting.VignettingModel` / :class:`calib.absolute.AbsoluteScale`)
    or None; ``factor`` is k / V — H×W×1 (radial model) or H×W×3 float32 — or the scalar k.
    """

    flat: object | None
    absolute: object | None
    factor: np.ndarray | float

    def apply(self, radiance: np.ndarray) -> None:
        """Multiply ``radiance`` (H×W×3 float32) by k / V in place; ValueError naming the key on a size mismatch."""
        if self.flat is not None:
            m = self.flat.value
            if radiance.shape[:2] != (m.height, m.width):
                raise ValueError(f"calibration.flat_field: vignetting record {self.flat.id} is for "
                                 f"{m.width}x{m.height} frames, this bracket is "
                                 f"{radiance.shape[1]}x{radiance.shape[0]}")
        np.multiply(radiance, self.factor, out=radiance)

    def metadata(self) -> tuple[dict[str, str], dict[str, object] | None]:
        """(``hdrcap:`` attributes, OpenEXR standard attributes) as ``hdrcap merge`` writes them."""
        from calib.absolute import REC709_CHROMATICITIES, UNITS_CD_M2

        meta: dict[str, str] = {}
        if self.flat is not None:
            meta["flat_field"] = f"store#{self.flat.id} ({self.flat.value.describe()})"
        if self.absolute is None:
            return meta, None
        meta["units"] = f"{UNITS_CD_M2} (linear sRGB/Rec.709 primaries; luminance Y = 0.2126R + 0.7152G + 0.0722B)"
        meta["absolute_scale"] = f"{self.absolute.value.factor!r} (store#{self.absolute.id})"
        return meta, {"whiteLuminance": 1.0, "chromaticities": REC709_CHROMATICITIES}


def choose_corrections(identity: CameraIdentity, store_path: Path | None, flat_field: bool, units: str,
                       lens: str | None, aperture: float | None, curve: CurveChoice) -> Corrections | None:
    """Look the camera's vignetting model / absolute scale up (read-only) once at start; None when neither is on.

    ConfigError naming ``calibration.flat_field`` or ``output.units`` when the record (or the store) is missing.
    """
    if not flat_field and units != "cd/m2":
        return None
    from calib.store import CalibrationStore, CameraKey, StoreError, default_store_path

    from ..commands.calibrate_absolute import check_provenance

    path = Path(store_path) if store_path is not None else default_store_path()
    key = CameraKey(identity.make, identity.model, identity.serial)
    settings: dict[str, str] = {}
    if lens is not None:
        settings["lens"] = lens
    if aperture is not None:
        settings["aperture"] = f"{float(aperture):g}"
    which = f" with {settings}" if settings else ""
    wanted = [k for k, on in (("calibration.flat_field", flat_field), ("output.units", units == "cd/m2")) if on]
    if not path.is_file():
        raise ConfigError(f"{wanted[0]}: calibration store {path} does not exist "
                          f"(run hdrcap calibrate-flat / calibrate-absolute)")
    try:
        with CalibrationStore(path, readonly=True) as store:
            flat = store.current_vignetting(key, settings or None) if flat_field else None
            absolute = store.current_absolute_scale(key, settings or None) if units == "cd/m2" else None
    except StoreError as exc:
        raise ConfigError(f"calibration.store: {exc}") from None
    if flat_field and flat is None:
        raise ConfigError(f"calibration.flat_field: no vignetting model stored for {key}{which} in {path} "
                          "(run hdrcap calibrate-flat)")
    if units == "cd/m2" and absolute is None:
        raise ConfigError(f"output.units: \"cd/m2\" but no absolute scale stored for {key}{which} in {path} "
                          "(run hdrcap calibrate-absolute)")
    k = float(absolute.value.factor) if absolute is not None else 1.0
    factor: np.ndarray | float = k
    if flat is not None:
        gain = flat.value.gain()
        if flat.value.kind == "radial":  # one plane repeated over the channels: keep one
            gain = gain[..., :1]
        factor = np.ascontiguousarray(np.float32(k) / gain, dtype=np.float32)
        event(log, logging.INFO, "flat_field_from_store", f"flat field: vignetting model {flat.id} from {path} "
              f"({flat.value.describe()})", vignetting_id=flat.id, store=str(path))
    if absolute is not None:
        event(log, logging.INFO, "absolute_from_store", f"units cd/m2: absolute scale {absolute.id} from {path} "
              f"({k:.6g} cd/m² per unit)", absolute_id=absolute.id, store=str(path))
        curve_desc = f"store:{path}#{curve.curve_id}" if curve.curve_id is not None else curve.source
        check_provenance(absolute, curve_desc, flat is not None)
    return Corrections(flat, absolute, factor)


class DriftMonitor:
    def __init__(self, threshold_stops: float, window: int, metrics) -> None:
        self.threshold, self.window, self.metrics = threshold_stops, window, metrics
        self._recent: deque[float] = deque(maxlen=window)
        self.drifting = False

    def check(self, frames: Sequence[np.ndarray], times_s: np.ndarray, inverse: np.ndarray,
              offsets: Sequence[tuple[int, int]] | None) -> float | None:
        """RMS disagreement (stops) of this bracket with ``inverse`` (for the catalog); updates the
        drift state from its systematic part."""
        from calib.consistency import bracket_consistency

        if frames[0].dtype != np.uint8:
            return None
        try:
            rep = bracket_consistency(list(frames), np.asarray(times_s, dtype=np.float64), inverse, offsets)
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
