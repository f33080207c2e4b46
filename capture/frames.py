"""Reading bracket frames from files: 8/16-bit PNG, TIFF and JPEG, RAW, and their EXIF exposure.

Pixels are decoded by OpenCV (``IMREAD_UNCHANGED``, so 16-bit stays 16-bit),
returned as H×W×3 RGB (grey frames are replicated to three channels, alpha is
dropped). The exposure time comes from EXIF ExposureTime (tag 0x829A in the
Exif IFD, CIPA DC-008 / JEITA CP-3451), read with Pillow.
RAW files (:data:`capture.raw.RAW_SUFFIXES`, chosen by the file name) are
decoded by :func:`capture.raw.decode_raw` to linear 16-bit camera RGB, with
the exposure time, ISO, f-number and camera from their TIFF/EXIF tags or LibRaw.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capture.raw import RawDecodeError, decode_raw, is_raw_path

EXIF_IFD = 0x8769
EXIF_EXPOSURE_TIME = 0x829A
EXIF_ISO = 0x8827
EXIF_FNUMBER = 0x829D
TIFF_MAKE = 0x010F
TIFF_MODEL = 0x0110
EXIF_BODY_SERIAL = 0xA431


class FrameReadError(Exception):
    """A frame file cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class FileFrame:
    """A frame read from a file."""

    path: Path
    pixels: np.ndarray  # H×W×3 RGB, uint8 or uint16
    exif_exposure_s: float | None
    make: str | None = None
    model: str | None = None
    serial: str | None = None
    iso: float | None = None
    f_number: float | None = None


def _exif(path: Path) -> dict[str, object]:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow is a dependency
        return {}
    try:
        with Image.open(path) as im:
            ex = im.getexif()
            sub = ex.get_ifd(EXIF_IFD)
    except Exception:
        return {}

    def num(v: object) -> float | None:
        try:
            f = float(v)  # IFDRational and ints both convert
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return f if math.isfinite(f) and f > 0 else None

    def text(v: object) -> str | None:
        return str(v).strip("\x00 ").strip() or None if v is not None else None

    iso = sub.get(EXIF_ISO)
    if isinstance(iso, (tuple, list)):
        iso = iso[0] if iso else None
    return {
        "exposure": num(sub.get(EXIF_EXPOSURE_TIME)),
        "iso": num(iso),
        "fnumber": num(sub.get(EXIF_FNUMBER)),
        "make": text(ex.get(TIFF_MAKE)),
        "model": text(ex.get(TIFF_MODEL)),
        "serial": text(sub.get(EXIF_BODY_SERIAL)),
    }


def read_frame(path: str | os.PathLike[str]) -> FileFrame:
    """Read one frame (PNG/TIFF/JPEG, 8 or 16 bit, or RAW → linear 16 bit) as RGB with its EXIF exposure."""
    path = Path(path)
    if not path.is_file():
        raise FrameReadError(f"{path}: no such file")
    if is_raw_path(path):
        return _read_raw_frame(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FrameReadError(f"{path}: not a readable image (PNG, TIFF or JPEG expected)")
    if img.dtype not in (np.uint8, np.uint16):
        raise FrameReadError(f"{path}: {img.dtype} pixels; frames must be 8- or 16-bit integers")
    if img.ndim == 2:
        rgb = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 3:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.shape[2] == 4:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        raise FrameReadError(f"{path}: {img.shape[2]} channels; expected grey, RGB or RGBA")
    ex = _exif(path)
    return FileFrame(
        path=path,
        pixels=np.ascontiguousarray(rgb),
        exif_exposure_s=ex.get("exposure"),  # type: ignore[arg-type]
        make=ex.get("make"),  # type: ignore[arg-type]
        model=ex.get("model"),  # type: ignore[arg-type]
        serial=ex.get("serial"),  # type: ignore[arg-type]
        iso=ex.get("iso"),  # type: ignore[arg-type]
        f_number=ex.get("fnumber"),  # type: ignore[arg-type]
    )


def _read_raw_frame(path: Path) -> FileFrame:
    try:
        raw = decode_raw(path, str(path))
    except RawDecodeError as exc:
        raise FrameReadError(str(exc)) from None
    m = raw.metadata
    return FileFrame(path=path, pixels=raw.pixels, exif_exposure_s=m.exposure_s, make=m.make, model=m.model,
                     serial=m.serial, iso=m.iso, f_number=m.f_number)


def read_bracket_files(paths: Sequence[str | os.PathLike[str]], min_frames: int = 2) -> list[FileFrame]:
    """Read several frames and check they form a bracket (count, size, bit depth)."""
    if len(paths) < min_frames:
        raise FrameReadError(
            f"{len(paths)} frame given; a bracket needs at least {min_frames} frames"
            if len(paths) == 1
            else f"a bracket needs at least {min_frames} frames, got {len(paths)}"
        )
    # decoded on a thread per core (OpenCV's and LibRaw's decoders release the GIL; five 12 MP JPEGs
    # 0.47 s one by one); map() hands back results and the first error in the order given
    workers = min(len(paths), os.cpu_count() or 1)
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            frames = list(pool.map(read_frame, paths))
    else:
        frames = [read_frame(p) for p in paths]
    first = frames[0]
    for f in frames[1:]:
        if f.pixels.shape != first.pixels.shape:
            h0, w0 = first.pixels.shape[:2]
            h, w = f.pixels.shape[:2]
            raise FrameReadError(f"{f.path}: size {w}×{h} differs from {first.path.name}'s {w0}×{h0}")
        if f.pixels.dtype != first.pixels.dtype:
            raise FrameReadError(
                f"{f.path}: {f.pixels.dtype.itemsize * 8}-bit, but {first.path.name} is "
                f"{first.pixels.dtype.itemsize * 8}-bit; all frames must have one bit depth"
            )
    return frames


def check_times(times_s: Sequence[float], names: Sequence[str]) -> np.ndarray:
    """Validate exposure times: positive, finite, no duplicates; errors name the frame."""
    times = np.asarray(times_s, dtype=np.float64)
    for t, n in zip(times, names):
        if not math.isfinite(t) or t <= 0:
            raise FrameReadError(f"{n}: exposure time {t} s is not positive")
    order = np.argsort(times)
    for a, b in zip(order[:-1], order[1:]):
        if math.isclose(times[a], times[b], rel_tol=1e-6):
            raise FrameReadError(
                f"{names[b]}: exposure time {times[b]:g} s duplicates {names[a]}'s; "
                "a bracket needs distinct exposures"
            )
    return times
