"""`hdrcap calibrate-flat`: vignetting calibration from frames of a uniform target, stored per camera + lens/aperture.

Choices: frames come from a camera (``--camera URI``: ``--count`` frames at
``--exposure``) or from files (``--from``, then ``--camera-id`` is required);
16-bit frames are linear, 8-bit frames are linearised with ``--curve FILE`` or
the camera's current stored curve (none: refused).  A pixel is unusable when
its 8-bit code is ≤ 5 or ≥ 250, or a 16-bit value is 0 or at the white level
(the frame's maximum when that is 4095, 16383 or 65535); a frame with more
than :data:`MAX_UNUSABLE` of its pixels unusable is refused by name, and the
rest are masked out of the fit.  Settings stored: ``lens`` and ``aperture``
(f-number as ``%g``) when given.  ``hdrcap merge --flat-field`` looks the model up
with :func:`calib.camera_calibration.load_calibration`: with neither ``--lens`` nor
``--aperture`` the camera's newest model of any settings, else the exact match.
"""

from __future__ import annotations

import argparse

import numpy as np

from ..errors import EXIT_OK, UserError
from .options import files_camera_key, read_curve_option, settings_from, store_path

#: Largest share of unusable (clipped or black) pixels a flat-field frame may have.
MAX_UNUSABLE = 0.01
_WHITE_LEVELS = (4095, 16383, 65535)


def _usable(pixels: np.ndarray) -> np.ndarray:
    if pixels.dtype == np.uint8:
        return np.all((pixels > 5) & (pixels < 250), axis=2)
    top = int(pixels.max())
    ok = pixels > 0
    if top in _WHITE_LEVELS:
        ok &= pixels < top
    return np.all(ok, axis=2)


def linearise(pixels: np.ndarray, inverse: np.ndarray | None) -> np.ndarray:
    """Linear H×W×3 float64: 16-bit values as they are, 8-bit codes through the 3×256 inverse response."""
    if pixels.dtype != np.uint8:
        return pixels.astype(np.float64)
    assert inverse is not None
    return np.stack([np.take(inverse[c], pixels[..., c]) for c in range(3)], axis=-1)


def _curve_for(args: argparse.Namespace, key, given: np.ndarray | None = None) -> np.ndarray:
    """``given`` (the ``--curve`` read up front), else the camera's current stored curve."""
    from calib.camera_calibration import load_calibration

    if given is not None:
        return given
    stored = load_calibration(store_path(args), key, noise=False).inverse_response
    if stored is None:
        raise UserError(f"8-bit frames need a response curve: give --curve FILE or store one for {key} "
                        "with hdrcap calibrate")
    return stored


def run(args: argparse.Namespace) -> int:
    from calib.store import CalibrationStore, CameraKey
    from calib.vignetting import calibrate_vignetting

    from ..outputs import check_outputs

    check_outputs([], [("frame", f) for f in args.from_files or []] + [("--curve", args.curve)],
                  store_path(args), store_written=True)
    given = read_curve_option(args.curve).inverse if args.curve else None  # a bad file is refused before capturing
    settings = settings_from(args)
    if args.count < 1:
        raise UserError(f"--count {args.count}: need at least 1 frame")
    if args.from_files:
        from ..frames import read_bracket_files

        key = files_camera_key(args)
        files = read_bracket_files(args.from_files, min_frames=1)
        names = [f.path.name for f in files]
        pixels = [f.pixels for f in files]
    else:
        files_camera_key(args)
        from ..bracket import parse_exposure_time
        from ..cameras import open_camera

        try:
            exposure = parse_exposure_time(args.exposure)
        except ValueError as exc:
            raise UserError(f"--exposure: {exc}") from None
        with open_camera(args.camera) as cam:
            cam.set_exposure(exposure)
            shots = [cam.capture() for _ in range(args.count)]
            ident = cam.identity
        key = CameraKey.parse(args.camera_id) if args.camera_id else CameraKey(ident.make, ident.model, ident.serial)
        names = [f"{args.camera} frame {k}" for k in range(len(shots))]
        pixels = [s.pixels for s in shots]
    shape = pixels[0].shape
    valid = np.ones(shape[:2], dtype=bool)
    for name, p in zip(names, pixels):
        if p.shape != shape or p.dtype != pixels[0].dtype:
            raise UserError(f"{name}: size or bit depth differs from {names[0]}")
        ok = _usable(p)
        bad = 1.0 - np.count_nonzero(ok) / ok.size
        if bad > MAX_UNUSABLE:
            raise UserError(f"{name}: {bad:.1%} of the pixels are clipped or black; "
                            "expose the uniform target between black and white")
        valid &= ok
    inverse = _curve_for(args, key, given) if pixels[0].dtype == np.uint8 else None
    try:
        model = calibrate_vignetting([linearise(p, inverse) for p in pixels], valid=valid, kind=args.model)
    except ValueError as exc:  # what these frames cannot give; the message names them
        raise UserError(f"{', '.join(names)}: cannot calibrate vignetting: {' '.join(str(exc).split())}") from None
    with CalibrationStore(args.store) as store:
        mid = store.add_vignetting(key, model, settings)
        where = store.path
    what = f" ({', '.join(f'{k}={v}' for k, v in settings.items())})" if settings else ""
    print(f"stored vignetting model {mid} for {key}{what} in {where} from {len(pixels)} frame(s): {model.describe()}")
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("calibrate-flat", help="calibrate vignetting from frames of a uniform target and store it")
    c.add_argument("--camera", metavar="URI", help="camera to capture the uniform target with")
    c.add_argument("--from", dest="from_files", nargs="+", metavar="FRAME", help="frames of a uniform target")
    c.add_argument("--camera-id", metavar="NAME", help="identity (MAKE/MODEL/SERIAL or a name); required with --from")
    c.add_argument("--lens", metavar="L", help="lens name stored with the model")
    c.add_argument("--aperture", type=float, metavar="F", help="f-number stored with the model")
    c.add_argument("--exposure", default="1/60", metavar="T", help="exposure for --camera (default 1/60)")
    c.add_argument("--count", type=int, default=8, metavar="N", help="frames to capture with --camera (default 8)")
    c.add_argument("--curve", metavar="FILE", help="inverse response for 8-bit frames: JSON from hdrcap curves export, "
                                                   ".csv or .npy (default: the stored curve)")
    c.add_argument("--model", choices=("auto", "radial", "map"), default="auto",
                   help="radial polynomial, per-channel gain map, or auto (map from 4 frames on)")
    c.add_argument("--store", metavar="PATH", help="calibration store (default $HDRCAP_STORE, else the user data dir)")
    c.set_defaults(func=run)
