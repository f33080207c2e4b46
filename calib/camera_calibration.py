"""One camera's calibration as the merge uses it: response curve, noise model, flat field, absolute scale.

:func:`load_calibration` is the one lookup of a camera's records in the calibration store
(:class:`calib.store.CalibrationStore`, opened read-only): the current curve and noise model (pinned,
else newest, any settings) and, when asked for, the current vignetting model and absolute scale for
the given settings (``lens``, ``aperture``; the absolute scale also ``iso``). With no settings the
camera's newest record of any settings is taken, as ``hdrcap calibrate-flat`` stores them.

The flat field and the absolute scale fold into one per-pixel factor k / V (Goldman 2010's
vignetting gain V, the photometric scale k of :mod:`calib.absolute`), applied to a relative radiance
map in place (:meth:`CameraCalibration.apply_corrections`). An absolute scale holds only for the
response curve and flat-field state it was measured with; :meth:`CameraCalibration.provenance_warnings`
says where a merge differs.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from merge_cl.noise import NoiseModel

from .store import CalibrationStore, CameraKey, StoredCurve, StoredModel

__all__ = ["CameraCalibration", "load_calibration"]

#: ``hdrcap:units`` of a map in cd/m² (the luminance formula is Rec. 709's).
UNITS_CD_M2_TEXT = "(linear sRGB/Rec.709 primaries; luminance Y = 0.2126R + 0.7152G + 0.0722B)"


@dataclass(frozen=True)
class CameraCalibration:
    """The stored records of one camera the merge uses; any of them may be None (not stored, not asked for)."""

    camera: CameraKey | None = None
    store_path: Path | None = None
    curve: StoredCurve | None = None
    noise: StoredModel | None = None
    flat_field: StoredModel | None = None
    absolute: StoredModel | None = None

    @property
    def inverse_response(self) -> np.ndarray | None:
        """The stored 3×256 inverse response (float64), or None."""
        return None if self.curve is None else np.asarray(self.curve.curve.inverse, dtype=np.float64)

    @property
    def curve_label(self) -> str | None:
        """``store:PATH#ID`` of the stored curve (the EXR's ``hdrcap:curve``), or None."""
        return None if self.curve is None else f"store:{self.store_path}#{self.curve.id}"

    @property
    def noise_model(self) -> NoiseModel | None:
        return None if self.noise is None else NoiseModel(**self.noise.value)

    @property
    def noise_label(self) -> str | None:
        """``store:PATH#ID (gain G, read R)`` of the stored noise model, or None."""
        if self.noise is None:
            return None
        m = self.noise_model
        return f"store:{self.store_path}#{self.noise.id} (gain {m.gain:.4g}, read {m.read:.4g})"

    @property
    def has_corrections(self) -> bool:
        return self.flat_field is not None or self.absolute is not None

    @cached_property
    def correction_factor(self) -> np.ndarray | float:
        """k / V: H×W×1 (radial model) or H×W×3 float32, or the scalar k without a flat field (computed once)."""
        k = float(self.absolute.value.factor) if self.absolute is not None else 1.0
        if self.flat_field is None:
            return k
        gain = self.flat_field.value.gain()
        if self.flat_field.value.kind == "radial":  # one plane repeated over the channels: keep one
            gain = gain[..., :1]
        return np.ascontiguousarray(np.float32(k) / gain, dtype=np.float32)

    def check_size(self, width: int, height: int) -> None:
        """ValueError naming the vignetting record when it is for another frame size."""
        if self.flat_field is None:
            return
        m = self.flat_field.value
        if (m.width, m.height) != (width, height):
            raise ValueError(f"vignetting record {self.flat_field.id} is for {m.width}x{m.height} frames, "
                             f"this bracket is {width}x{height}")

    def apply_corrections(self, radiance: np.ndarray) -> None:
        """Multiply ``radiance`` (H×W×3 float32) by k / V in place; ValueError on a frame-size mismatch."""
        if not self.has_corrections:
            return
        self.check_size(radiance.shape[1], radiance.shape[0])
        np.multiply(radiance, self.correction_factor, out=radiance)

    def provenance_warnings(self, curve_label: str) -> list[str]:
        """Where this merge (``curve_label``, flat field on or off) differs from the absolute scale's own."""
        if self.absolute is None:
            return []
        info, rid, flat = self.absolute.value.info, self.absolute.id, self.flat_field is not None
        out = []
        if info.get("flat_field") is not None and bool(info["flat_field"]) != flat:
            out.append(f"absolute scale {rid} was measured {'with' if info['flat_field'] else 'without'} "
                       f"flat-field correction, this merge is {'with' if flat else 'without'} it")
        if info.get("curve") and info["curve"] != curve_label:
            out.append(f"absolute scale {rid} was measured with curve {info['curve']}, this merge uses {curve_label}")
        return out

    def attributes(self) -> tuple[dict[str, str], dict[str, object] | None]:
        """(``hdrcap:`` attributes, OpenEXR standard attributes) of the corrections (docs/file-schema.md)."""
        from .absolute import REC709_CHROMATICITIES, UNITS_CD_M2

        meta: dict[str, str] = {}
        if self.flat_field is not None:
            meta["flat_field"] = f"store#{self.flat_field.id} ({self.flat_field.value.describe()})"
        if self.absolute is None:
            return meta, None
        meta["units"] = f"{UNITS_CD_M2} {UNITS_CD_M2_TEXT}"
        meta["absolute_scale"] = f"{self.absolute.value.factor!r} (store#{self.absolute.id})"
        return meta, {"whiteLuminance": 1.0, "chromaticities": REC709_CHROMATICITIES}


def load_calibration(
    store: CalibrationStore | str | os.PathLike[str],
    camera: CameraKey,
    settings: Mapping[str, str] | None = None,
    *,
    iso: str | None = None,
    curve: bool = True,
    noise: bool = True,
    flat_field: bool = False,
    absolute: bool = False,
) -> CameraCalibration:
    """The camera's current records: curve and noise model (unless turned off), vignetting model
    (``flat_field``) and absolute scale (``absolute``) for ``settings`` (plus ``iso`` for the scale).

    ``store``: an open store, or the path of one (opened read-only; a path with no file gives an
    empty calibration). Records not stored are None; :class:`calib.store.StoreError` propagates.
    """
    if not isinstance(store, CalibrationStore):
        path = Path(store)
        if not path.is_file():
            return CameraCalibration(camera, path)
        with CalibrationStore(path, readonly=True) as opened:
            return load_calibration(opened, camera, settings, iso=iso, curve=curve, noise=noise,
                                    flat_field=flat_field, absolute=absolute)
    wanted = dict(settings or {})
    scale_settings = {**wanted, "iso": iso} if iso is not None else wanted
    return CameraCalibration(
        camera=camera,
        store_path=Path(store.path),
        curve=store.current_curve(camera) if curve else None,
        noise=store.current_noise_model(camera) if noise else None,
        flat_field=store.current_vignetting(camera, wanted or None) if flat_field else None,
        absolute=store.current_absolute_scale(camera, scale_settings or None) if absolute else None,
    )
