"""RAW frames (DNG, CR2, CR3, NEF, ARW …) decoded to linear camera RGB with rawpy (LibRaw).

``postprocess`` with gamma (1, 1), no auto-brightening, unit white balance,
the camera's raw colour space and 16-bit output: LibRaw subtracts the black
level and scales so that the white level (saturation) maps to 65535, so the
result is linear in exposure with a known white — what the merge's 16-bit path
and :func:`capture.pipeline.linear_inverse_response` expect (no tone curve).
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field

import numpy as np

__all__ = ["RawDecodeError", "RawFrame", "decode_raw", "RAW_SUFFIXES"]

RAW_SUFFIXES = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef")


class RawDecodeError(Exception):
    """LibRaw could not decode the file; the message names it."""


@dataclass(frozen=True)
class RawFrame:
    pixels: np.ndarray  # H×W×3 uint16, linear, black subtracted, white level → 65535
    bit_depth: int
    black_level: tuple[int, ...]
    white_level: int
    exif: dict = field(default_factory=dict)


def decode_raw(source: bytes | str | os.PathLike[str], name: str | None = None) -> RawFrame:
    """Decode RAW bytes or a RAW file to linear camera RGB (see the module docstring)."""
    import rawpy

    label = name or (str(source) if not isinstance(source, bytes) else "RAW data")
    try:
        handle = rawpy.imread(io.BytesIO(source)) if isinstance(source, bytes) else rawpy.imread(os.fspath(source))
        with handle as raw:
            black = tuple(int(b) for b in raw.black_level_per_channel)
            white = int(raw.white_level)
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=False,
                                  use_auto_wb=False, user_wb=[1.0, 1.0, 1.0, 1.0],
                                  output_color=rawpy.ColorSpace.raw, user_flip=0)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise RawDecodeError(f"{label}: not a decodable RAW file ({type(exc).__name__})") from None
    return RawFrame(np.ascontiguousarray(rgb, dtype=np.uint16), 16, black, white)
