"""`hdrcap calibrate-absolute`: the cd/m² scale of a camera from a reference reading on a merged map.

Choices: the input is a relative radiance map written by ``hdrcap merge``
(``.exr``/``.hdr``/``.pfm``; a map already in cd/m² is refused); the
reference is ``--luminance`` (a luminance meter's cd/m² over ``--region``) or
``--reflectance`` with ``--illuminance`` (a grey card, L = ρ·E_v/π); settings
stored: ``lens``, ``aperture``, ``iso`` when given.  The record keeps the map's
curve and flat-field provenance; ``hdrcap merge --units cd/m2`` and the daemon
warn when theirs differ (:meth:`calib.camera_calibration.CameraCalibration.provenance_warnings`),
since the scale holds only for the same response curve and flat-field state.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np

from ..errors import EXIT_OK, UserError
from .options import settings_from, store_path

log = logging.getLogger("hdrcap.calibrate_absolute")


#: Largest and smallest value a map in cd/m² may reach: float32's range with 1000× to spare on either
#: side, so that brighter scenes or other exposures of the camera stay representable.
_MAX_SCALED = float(np.finfo(np.float32).max) / 1000.0
_MIN_SCALE = float(np.finfo(np.float32).tiny) * 1000.0


def _check_scale(factor: float, radiance, reference: float, option: str) -> None:
    """Refuse a scale that would make ``hdrcap merge --units cd/m2`` write infinities or zeros."""
    peak = float(np.nanmax(radiance)) if radiance.size else 0.0
    peak = peak if math.isfinite(peak) and peak > 0 else 1.0
    if not (math.isfinite(factor) and _MIN_SCALE <= factor and factor * peak <= _MAX_SCALED):
        raise UserError(
            f"{option}: a reference of {reference:g} cd/m² gives a scale of {factor:g} cd/m² per unit, "
            f"which would take this map's brightest value {peak:g} to {factor * peak:g} cd/m², beyond what a "
            "float32 map can hold; check the reading and its units"
        )


def run(args: argparse.Namespace) -> int:
    from calib.absolute import UNITS_CD_M2, calibrate_absolute, grey_card_luminance, parse_region
    from calib.store import CalibrationStore, CameraKey

    from ..radiance_io import read_radiance

    from ..outputs import check_outputs

    check_outputs([], [("map", args.from_file)], store_path(args), store_written=True)
    settings = settings_from(args, iso=True)
    if args.luminance is not None and (args.reflectance is not None or args.illuminance is not None):
        raise UserError("give either --luminance or --reflectance with --illuminance, not both")
    if args.luminance is not None:
        reference, method = float(args.luminance), "meter"
        if not (math.isfinite(reference) and reference > 0):
            raise UserError(f"--luminance {args.luminance}: must be a positive number of cd/m²")
    elif args.reflectance is not None and args.illuminance is not None:
        try:
            reference = grey_card_luminance(float(args.reflectance), float(args.illuminance))
        except ValueError as exc:
            raise UserError(f"--reflectance/--illuminance: {exc}") from None
        method = "grey card"
    else:
        raise UserError("give --luminance CD_M2, or --reflectance R with --illuminance LUX")
    try:
        region = parse_region(args.region)
    except ValueError as exc:
        raise UserError(f"--region: {exc}") from None
    key = CameraKey.parse(args.camera_id)
    src = Path(args.from_file)
    radiance, meta = read_radiance(src)
    if meta.get("units", "").startswith(UNITS_CD_M2):
        raise UserError(f"{src}: already in {UNITS_CD_M2}; calibrate on a relative map")
    info = {"source": src.name, "curve": meta.get("curve", ""), "flat_field": "flat_field" in meta}
    if method == "grey card":
        info.update(reflectance=float(args.reflectance), illuminance_lux=float(args.illuminance))
    try:
        scale = calibrate_absolute(radiance, region, reference, method=method, info=info)
    except ValueError as exc:
        raise UserError(f"{src}: --region {args.region}: {exc}") from None
    _check_scale(scale.factor, radiance, reference, "--luminance" if method == "meter" else "--reflectance/--illuminance")
    with CalibrationStore(args.store) as store:
        sid = store.add_absolute_scale(key, scale, settings)
        where = store.path
    print(f"stored absolute scale {sid} for {key} in {where}: {scale.factor:.6g} cd/m² per unit "
          f"(region mean {scale.measured_relative:.6g} relative = {reference:.6g} cd/m², {method})")
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("calibrate-absolute", help="store a camera's cd/m² scale from a reference luminance reading")
    c.add_argument("--from", dest="from_file", required=True, metavar="HDR", help="relative radiance map (.exr/.hdr/.pfm)")
    c.add_argument("--region", required=True, metavar="x,y,w,h", help="the metered region, pixels")
    c.add_argument("--luminance", type=float, metavar="CD_M2", help="luminance meter reading of the region")
    c.add_argument("--reflectance", type=float, metavar="R", help="grey card reflectance (0..1) in the region")
    c.add_argument("--illuminance", type=float, metavar="LUX", help="illuminance on the grey card")
    c.add_argument("--camera-id", required=True, metavar="NAME", help="MAKE/MODEL/SERIAL or a free name")
    c.add_argument("--lens", metavar="L", help="lens name stored with the scale")
    c.add_argument("--aperture", type=float, metavar="F", help="f-number stored with the scale")
    c.add_argument("--iso", type=float, metavar="ISO", help="ISO stored with the scale")
    c.add_argument("--store", metavar="PATH", help="calibration store (default $HDRCAP_STORE, else the user data dir)")
    c.set_defaults(func=run)
