"""RAW frames (DNG, CR2, CR3, NEF, ARW …) decoded to linear camera RGB with rawpy (LibRaw).

``postprocess`` with gamma (1, 1), no auto-brightening, unit white balance,
the camera's raw colour space and 16-bit output: LibRaw subtracts the black
level and scales so that the white level (saturation) maps to 65535, so the
result is linear in exposure with a known white — what the merge's 16-bit path
and :func:`capture.pipeline.linear_inverse_response` expect (no tone curve).

Choices:

- White balance is *not* applied (the file's AsShotNeutral or camera WB is
  ignored): channel c is scaled by 65535 / (white − black_c), so a merged map
  is in camera RGB and a later per-channel scale (or colour calibration) stays
  possible.
- Per-channel black levels (DNG BlackLevelRepeatDim, most Canon/Nikon
  bodies): LibRaw subtracts each channel's black but scales every channel by
  65535 / (white − min black), so a channel with a higher black would top out
  below 65535. The multipliers passed as ``user_wb`` (R, G, B, G2, applied by
  LibRaw before demosaicing) are (white − min black) / (white − black_c),
  which makes the white level 65535 in every channel; with one black level
  they are all 1.
- ``adjust_maximum_thr=0``: LibRaw's default (0.75) lowers the white level to
  a frame's brightest pixel when that lies between 75 % and 100 % of white,
  which scales each frame of a bracket differently and breaks the linear
  merge; the file's WhiteLevel is kept instead.
- Metadata (:func:`read_raw_metadata`): ExposureTime (33434), FNumber
  (33437), ISOSpeedRatings (34855), DateTimeOriginal (36867), Make, Model,
  body serial (EXIF 0xA431 or DNG CameraSerialNumber 50735) from the TIFF
  structure (IFD0, where TIFF/EP and DNG allow them, or the Exif IFD) with
  Pillow for TIFF-based files (DNG, CR2, NEF, ARW, PEF); fields it lacks come
  from LibRaw's parse (``rawpy.RawPy.other``: shutter, aperture, ISO,
  timestamp), which also covers CR3, RAF, ORF and RW2.
- A truncated file is one error line: LibRaw's data-error callback prints
  ``<file>: Unexpected end of file`` on the process's stderr (fd 2), which
  rawpy offers no way to replace, so while LibRaw runs fd 2 is redirected to a
  temporary file and everything but that line is written back afterwards
  (:func:`_libraw_stderr_filtered`; one decode at a time holds the redirect).
"""

from __future__ import annotations

import io
import math
import os
import re
import sys
import tempfile
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

__all__ = ["RawDecodeError", "RawFrame", "RawMetadata", "decode_raw", "read_raw_metadata", "is_raw_path",
           "RAW_SUFFIXES"]

RAW_SUFFIXES = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef")

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*")
_EXIF_IFD = 0x8769
_EXPOSURE_TIME, _FNUMBER, _ISO, _DATETIME_ORIGINAL = 0x829A, 0x829D, 0x8827, 0x9003
_MAKE, _MODEL, _DATETIME = 0x010F, 0x0110, 0x0132
_BODY_SERIAL, _DNG_SERIAL = 0xA431, 50735


_LIBRAW_EOF_LINE = re.compile(rb"^[^\n]*: Unexpected end of file\r?\n?$")
_STDERR_LOCK = threading.Lock()


@contextmanager
def _libraw_stderr_filtered() -> Iterator[None]:
    """Drop LibRaw's "Unexpected end of file" line from fd 2 (see the module docstring)."""
    with _STDERR_LOCK:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError, AttributeError):  # no stderr to protect
            yield
            return
        try:
            with tempfile.TemporaryFile() as tmp:
                os.dup2(tmp.fileno(), 2)
                try:
                    yield
                finally:
                    try:
                        sys.stderr.flush()
                    except (OSError, ValueError, AttributeError):
                        pass
                    os.dup2(saved, 2)
                    tmp.seek(0)
                    kept = b"".join(line for line in tmp.read().splitlines(True) if not _LIBRAW_EOF_LINE.match(line))
                    if kept:
                        os.write(2, kept)
        finally:
            os.close(saved)


class RawDecodeError(Exception):
    """LibRaw could not decode the file; the message names it."""


@dataclass(frozen=True)
class RawMetadata:
    """Capture metadata of a RAW file (see the module docstring for the sources)."""

    exposure_s: float | None = None
    iso: float | None = None
    f_number: float | None = None
    make: str | None = None
    model: str | None = None
    serial: str | None = None
    captured_at: datetime | None = None  # naive: the camera clock, as EXIF DateTimeOriginal

    def exif(self) -> dict[str, float | str | None]:
        """The fields as :mod:`capture.frames` / :mod:`capture.cameras.ptp` name them."""
        return {"exposure": self.exposure_s, "iso": self.iso, "fnumber": self.f_number,
                "make": self.make, "model": self.model, "serial": self.serial}


@dataclass(frozen=True)
class RawFrame:
    pixels: np.ndarray  # H×W×3 uint16, linear, black subtracted, white level → 65535 in every channel
    bit_depth: int
    black_level: tuple[int, ...]
    white_level: int
    exif: dict = field(default_factory=dict)  # RawMetadata.exif()
    metadata: RawMetadata = field(default_factory=RawMetadata)


def is_raw_path(path: str | os.PathLike[str]) -> bool:
    """Whether the file name has one of :data:`RAW_SUFFIXES` (case-insensitive)."""
    return Path(path).suffix.lower() in RAW_SUFFIXES


def _positive(v: object) -> float | None:
    if isinstance(v, (tuple, list)):
        v = v[0] if v else None
    try:
        f = float(v)  # type: ignore[arg-type]  # IFDRational and ints both convert
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) and f > 0 else None


def _text(v: object) -> str | None:
    if v is None:
        return None
    if isinstance(v, bytes):
        v = v.decode("latin-1")
    return str(v).strip("\x00 ").strip() or None


def _exif_time(v: object) -> datetime | None:
    s = _text(v)
    try:
        return datetime.strptime(s[:19], "%Y:%m:%d %H:%M:%S") if s else None
    except ValueError:
        return None


def _tiff_tags(data: bytes) -> dict[str, object]:
    """Metadata tags of a TIFF-based RAW (IFD0, then the Exif IFD) via Pillow; {} otherwise."""
    if data[:4] not in _TIFF_MAGIC:
        return {}
    try:
        from PIL import Image

        with warnings.catch_warnings():  # "Truncated File Read": the decode reports a truncated file
            warnings.simplefilter("ignore")
            ex = Image.Exif()
            ex.load(data)
            ifd0 = dict(ex)
            sub = ex.get_ifd(_EXIF_IFD)
    except Exception:  # a malformed IFD: LibRaw's fields remain
        return {}

    def tag(t: int) -> object:
        return sub.get(t, ifd0.get(t))

    return {
        "exposure": _positive(tag(_EXPOSURE_TIME)),
        "iso": _positive(tag(_ISO)),
        "fnumber": _positive(tag(_FNUMBER)),
        "make": _text(ifd0.get(_MAKE)),
        "model": _text(ifd0.get(_MODEL)),
        "serial": _text(sub.get(_BODY_SERIAL)) or _text(ifd0.get(_DNG_SERIAL)),
        "time": _exif_time(tag(_DATETIME_ORIGINAL)) or _exif_time(ifd0.get(_DATETIME)),
    }


def _metadata(data: bytes, raw: object) -> RawMetadata:
    t = _tiff_tags(data)
    other = raw.other  # type: ignore[attr-defined]
    stamp = getattr(other, "timestamp", None)
    return RawMetadata(
        exposure_s=t.get("exposure") or _positive(other.shutter_speed),  # type: ignore[arg-type]
        iso=t.get("iso") or _positive(other.iso_speed),  # type: ignore[arg-type]
        f_number=t.get("fnumber") or _positive(other.aperture),  # type: ignore[arg-type]
        make=t.get("make"),  # type: ignore[arg-type]
        model=t.get("model"),  # type: ignore[arg-type]
        serial=t.get("serial"),  # type: ignore[arg-type]
        captured_at=t.get("time") or (stamp if isinstance(stamp, datetime) and stamp.year > 1970 else None),  # type: ignore[arg-type]
    )


def _load(source: bytes | str | os.PathLike[str], name: str | None) -> tuple[bytes, str]:
    label = name or (os.fspath(source) if not isinstance(source, bytes) else "RAW data")
    if isinstance(source, bytes):
        return source, label
    try:
        return Path(source).read_bytes(), label
    except OSError as exc:
        raise RawDecodeError(f"{label}: cannot read ({exc.strerror or type(exc).__name__})") from None


def read_raw_metadata(source: bytes | str | os.PathLike[str], name: str | None = None) -> RawMetadata:
    """Exposure time, ISO, f-number, camera and capture time of a RAW file, without decoding its pixels."""
    import rawpy

    data, label = _load(source, name)
    try:
        with _libraw_stderr_filtered(), rawpy.imread(io.BytesIO(data)) as raw:
            return _metadata(data, raw)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise RawDecodeError(f"{label}: not a decodable RAW file ({type(exc).__name__})") from None


def _black_compensation(black: tuple[int, ...], white: int) -> list[float]:
    """LibRaw multipliers (R, G, B, G2) that map ``white`` to 65535 in every channel (module docstring).

    Unit multipliers when the channels share one black level, or when the levels make no sense
    (white at or below a black, not four channels): LibRaw's own scaling is left as it is then.
    """
    if len(black) != 4 or len(set(black)) == 1 or white <= max(black):
        return [1.0, 1.0, 1.0, 1.0]
    low = min(black)
    return [(white - low) / (white - b) for b in black]


def decode_raw(source: bytes | str | os.PathLike[str], name: str | None = None) -> RawFrame:
    """Decode RAW bytes or a RAW file to linear camera RGB (see the module docstring)."""
    import rawpy

    data, label = _load(source, name)
    try:
        with _libraw_stderr_filtered(), rawpy.imread(io.BytesIO(data)) as raw:
            meta = _metadata(data, raw)
            black = tuple(int(b) for b in raw.black_level_per_channel)
            white = int(raw.white_level)
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=False,
                                  use_auto_wb=False, user_wb=_black_compensation(black, white),
                                  output_color=rawpy.ColorSpace.raw, user_flip=0, adjust_maximum_thr=0.0)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise RawDecodeError(f"{label}: not a decodable RAW file ({type(exc).__name__})") from None
    return RawFrame(np.ascontiguousarray(rgb, dtype=np.uint16), 16, black, white, meta.exif(), meta)
