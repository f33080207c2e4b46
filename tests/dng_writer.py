"""A small Bayer (RGGB) DNG writer for tests only, on top of ``tifffile``.

Product code never writes DNG; tests need real RAW files that LibRaw (rawpy)
decodes, and none ship with the project. The file follows the DNG
Specification 1.4 (Adobe, 2012), chapter 4 ("Tags"), for a single
uncompressed CFA raw IFD0:

- NewSubFileType 0 (main image), PhotometricInterpretation 32803 (CFA),
  BitsPerSample 16, SamplesPerPixel 1, uncompressed strips;
- CFARepeatPatternDim (2, 2), CFAPattern (0, 1, 1, 2) = R G / G B,
  CFAPlaneColor (0, 1, 2);
- DNGVersion / DNGBackwardVersion 1.4.0.0, UniqueCameraModel, Make, Model,
  CameraSerialNumber;
- BlackLevel, WhiteLevel (in stored DN);
- ColorMatrix1 (XYZ → camera) with CalibrationIlluminant1 21 (D65) and
  AsShotNeutral: the simulated camera's channels *are* linear sRGB / Rec. 709
  primaries, so the matrix is the XYZ → linear sRGB matrix (IEC 61966-2-1)
  and a D65 white is neutral (1, 1, 1) in camera space;
- ExposureTime (33434), FNumber (33437), ISOSpeedRatings (34855) and
  DateTimeOriginal (36867) in IFD0: tifffile cannot write an Exif sub-IFD
  with tags, and TIFF/EP (ISO 12234-2), on which DNG builds, defines these
  tags in IFD0 (LibRaw reads them there).

Choices: pixels are written as ``code + black`` (codes are the simulated
camera's raw-mode DN, 0 … 2^bits − 1) and WhiteLevel is ``2^bits − 1 + black``,
so a decoder that subtracts the black level and scales by
(white − black) recovers the sim's normalised exposure.
"""

from __future__ import annotations

import os
from datetime import datetime
from fractions import Fraction

import numpy as np
import tifffile

from capture.camera import Frame

__all__ = ["mosaic_rggb", "write_dng", "write_frame_dng", "XYZ_TO_LINEAR_SRGB"]

#: XYZ (D65) → linear sRGB, IEC 61966-2-1:1999 — ColorMatrix1 of a camera whose channels are sRGB primaries.
XYZ_TO_LINEAR_SRGB = np.array(
    [[3.2406, -1.5372, -0.4986],
     [-0.9689, 1.8758, 0.0415],
     [0.0557, -0.2040, 1.0570]]
)

_D65 = 21  # EXIF LightSource / DNG CalibrationIlluminant code


def mosaic_rggb(rgb: np.ndarray) -> np.ndarray:
    """Sample an H×W×3 image through an RGGB Bayer filter: H×W, R at (0, 0), B at (1, 1)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] % 2 or rgb.shape[1] % 2:
        raise ValueError(f"mosaic_rggb needs an H×W×3 image with even H and W, got {rgb.shape}")
    cfa = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    cfa[0::2, 0::2] = rgb[0::2, 0::2, 0]
    cfa[0::2, 1::2] = rgb[0::2, 1::2, 1]
    cfa[1::2, 0::2] = rgb[1::2, 0::2, 1]
    cfa[1::2, 1::2] = rgb[1::2, 1::2, 2]
    return cfa


def _rational(x: float, max_den: int = 1_000_000) -> tuple[int, int]:
    f = Fraction(x).limit_denominator(max_den)
    return (f.numerator, f.denominator)


def _srationals(values: np.ndarray, den: int = 10_000) -> tuple[int, ...]:
    out: list[int] = []
    for v in np.asarray(values, dtype=np.float64).ravel():
        out += [int(round(v * den)), den]
    return tuple(out)


def write_dng(
    path: str | os.PathLike[str],
    cfa: np.ndarray,
    *,
    black_level: int,
    white_level: int,
    exposure_s: float | None,
    iso: float | None = None,
    f_number: float | None = None,
    captured_at: datetime | None = None,
    make: str = "hdrcap",
    model: str = "SimCamera",
    serial: str = "0",
    as_shot_neutral: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> None:
    """Write one uncompressed 16-bit RGGB CFA DNG (tags as in the module docstring)."""
    cfa = np.asarray(cfa)
    if cfa.ndim != 2 or cfa.dtype != np.uint16:
        raise ValueError(f"write_dng needs an H×W uint16 CFA, got {cfa.dtype} {cfa.shape}")
    ascii_ = lambda s: s  # noqa: E731 - tifffile appends the NUL itself
    tags: list[tuple[int, str, int, object, bool]] = [
        (254, "I", 1, 0, True),  # NewSubFileType: main image
        (271, "s", 0, ascii_(make), True),
        (272, "s", 0, ascii_(model), True),
        (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
        (33422, "B", 4, (0, 1, 1, 2), True),  # CFAPattern RGGB
        (50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
        (50707, "B", 4, (1, 4, 0, 0), True),  # DNGBackwardVersion
        (50708, "s", 0, ascii_(f"{make} {model}"), True),  # UniqueCameraModel
        (50710, "B", 3, (0, 1, 2), True),  # CFAPlaneColor
        (50711, "H", 1, 1, True),  # CFALayout: rectangular
        (50714, "I", 1, int(black_level), True),  # BlackLevel
        (50717, "I", 1, int(white_level), True),  # WhiteLevel
        (50721, "2i", 9, _srationals(XYZ_TO_LINEAR_SRGB), True),  # ColorMatrix1
        (50728, "2I", 3, sum((_rational(v, 10_000) for v in as_shot_neutral), ()), True),  # AsShotNeutral
        (50735, "s", 0, ascii_(serial), True),  # CameraSerialNumber
        (50778, "H", 1, _D65, True),  # CalibrationIlluminant1
    ]
    if exposure_s is not None:
        tags.append((33434, "2I", 1, _rational(exposure_s), True))  # ExposureTime
    if f_number is not None:
        tags.append((33437, "2I", 1, _rational(f_number, 1000), True))  # FNumber
    if iso is not None:
        tags.append((34855, "H", 1, int(round(iso)), True))  # ISOSpeedRatings
    if captured_at is not None:
        tags.append((36867, "s", 0, captured_at.strftime("%Y:%m:%d %H:%M:%S"), True))  # DateTimeOriginal
    tifffile.imwrite(
        os.fspath(path), cfa, photometric="cfa", planarconfig=None, compression=None,
        software="hdrcap tests/dng_writer.py", metadata=None, extratags=tags,
        datetime=captured_at.strftime("%Y:%m:%d %H:%M:%S") if captured_at else None,
    )


def write_frame_dng(
    path: str | os.PathLike[str],
    frame: Frame,
    black_level: int = 256,
    f_number: float | None = 4.0,
    captured_at: datetime | None = None,
    **tags: object,
) -> None:
    """Write a raw-mode simulated frame (``SimCamera(raw_bits=N)``) as a DNG with its exposure metadata.

    The exposure written is ``frame.meta.exposure_s`` (the true time when the
    sim knows it), as a camera that records what it really did. ``captured_at``
    replaces the frame's capture time (DateTimeOriginal); other keywords go to
    :func:`write_dng` (e.g. ``as_shot_neutral``).
    """
    bits = int(frame.meta.bit_depth)
    if frame.pixels.dtype != np.uint16 or bits not in (12, 14):
        raise ValueError(f"write_frame_dng needs a raw-mode (12/14-bit uint16) frame, got {bits}-bit {frame.pixels.dtype}")
    cfa = mosaic_rggb(frame.pixels).astype(np.uint32) + black_level
    ident = frame.meta.camera
    write_dng(
        path, cfa.astype(np.uint16), black_level=black_level, white_level=(1 << bits) - 1 + black_level,
        exposure_s=frame.meta.exposure_s, iso=frame.meta.iso, f_number=f_number,
        captured_at=captured_at or frame.meta.captured_at, make=ident.make, model=ident.model, serial=ident.serial,
        **tags,  # type: ignore[arg-type]
    )
