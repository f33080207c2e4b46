"""The attributes of hdrcap's radiance files: one schema for ``hdrcap merge`` and the daemon.

Every attribute is written as ``hdrcap:<name>`` (a string) in the OpenEXR header, beside the
OpenEXR standard attributes ``whiteLuminance`` and ``chromaticities`` of maps in cd/m²
(OpenEXR's "Standard Optional Attributes"); :mod:`capture.radiance_io` writes and reads them.
``hdrcap:schema`` versions the set; docs/file-schema.md lists every name and its meaning.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

from calib.camera_calibration import CameraCalibration
from merge_cl.registration import Registration

if TYPE_CHECKING:
    from merge_cl.processing import ProcessingCheck

__all__ = ["SCHEMA_VERSION", "RELATIVE_UNITS", "bracket_attributes", "times_text"]

#: ``hdrcap:schema`` of the files this version writes.
SCHEMA_VERSION = 1
#: ``hdrcap:units`` of a map in relative radiance.
RELATIVE_UNITS = "relative radiance (inverse response / exposure time)"


def times_text(times_s: Sequence[float] | np.ndarray) -> str:
    """Exposure times as comma-separated ``repr`` floats (exact round trip)."""
    return ",".join(repr(float(t)) for t in times_s)


class MergedBracket(Protocol):
    """What the schema reads of a merged bracket (:class:`capture.pipeline.BracketResult`)."""

    curve_source: str
    exposure_times_s: np.ndarray | None
    exposure_times_metadata_s: np.ndarray | None
    exposure_source: str
    weighting: str | None
    weighting_requested: str | None
    noise_misfit: float | None
    offsets: list[tuple[int, int]] | None
    reference: int
    registration: Registration | None
    ghost: np.ndarray | None
    calibration: CameraCalibration | None
    processing: ProcessingCheck | None


def bracket_attributes(
    result: MergedBracket,
    camera: str,
    curve: str | None = None,
    frames: Sequence[str] | None = None,
    captured_at: str | None = None,
    exposure_times_nominal_s: Sequence[float] | None = None,
    exposure_times_metadata_source: Sequence[str] | None = None,
) -> tuple[dict[str, str], dict[str, object] | None]:
    """(``hdrcap:`` attributes, OpenEXR standard attributes) of one merged bracket (see the module docstring)."""
    cal = result.calibration
    if curve is None:
        curve = cal.curve_label if result.curve_source == "store" and cal is not None else result.curve_source
    meta: dict[str, str] = {"schema": str(SCHEMA_VERSION), "camera": camera}
    if captured_at is not None:
        meta["captured_at"] = captured_at
    if frames is not None:
        meta["frames"] = ",".join(frames)
    meta["exposure_times_s"] = times_text(result.exposure_times_s)
    meta["exposure_times_metadata_s"] = times_text(result.exposure_times_metadata_s)
    if exposure_times_nominal_s is not None:
        meta["exposure_times_nominal_s"] = times_text(exposure_times_nominal_s)
    if exposure_times_metadata_source is not None:  # per frame: exif, property or commanded (capture.camera)
        meta["exposure_times_metadata_source"] = ",".join(exposure_times_metadata_source)
    meta["exposure_source"] = result.exposure_source
    meta["curve"] = curve
    meta["weighting"] = result.weighting or result.weighting_requested or ""
    if result.weighting_requested and result.weighting != result.weighting_requested:
        meta["weighting_requested"] = result.weighting_requested
        if result.noise_misfit is not None:
            meta["noise_model_misfit"] = f"{result.noise_misfit:.3g}"
    if cal is not None and cal.noise is not None and result.weighting_requested == "noise":
        meta["noise_model"] = cal.noise_label
    meta["units"] = RELATIVE_UNITS
    if result.offsets is not None:
        meta["reference_frame"] = str(result.reference)
        meta["offsets"] = json.dumps([list(o) for o in result.offsets])
    if result.registration is not None:
        meta["registration"] = result.registration.model
        meta["registration_warps"] = json.dumps([np.round(m, 6).tolist() for m in result.registration.warps])
    if result.ghost is not None:
        meta["ghost_pixels"] = str(int(np.count_nonzero(result.ghost)))
    check = result.exposure_check
    if check is not None and check.flagged:
        # frames whose pixels disagree with their metadata: a bracket that does not keep fixed exposure
        # ratios (a phone's per-frame gain and processing), recorded with the map, not only printed
        names = list(frames) if frames is not None else [f"frame {i}" for i in range(len(result.exposure_times_s))]
        meta["exposure_check"] = "; ".join(check.messages(names))
    if result.processing is not None and result.processing.detected:
        # not one global response and fixed exposure ratios (a phone's per-frame processing): how far, where
        meta["per_frame_processing"] = result.processing.attribute()
    standard = None
    if cal is not None and cal.has_corrections:
        extra, standard = cal.attributes()
        meta.update(extra)
    return meta, standard
