"""Input limits checked before any work: image dimensions from the file header, frame counts.

A compressed image may claim any size: a 1 MB PNG can decode to 20000×20000
pixels (1.2 GB of 8-bit RGB, more while converting), and a damaged or hostile
JPEG's SOF may claim 65500×65500. The dimensions are therefore read from the
header — PNG's IHDR (ISO/IEC 15948 §11.2.2), the JPEG frame header SOFn
(ITU-T T.81 §B.2.2), TIFF's ImageWidth/ImageLength in the first IFD (TIFF 6.0
§8) — and an image larger than :func:`max_pixels` is refused before a byte is
decoded. The limit is ``HDRCAP_MAX_PIXELS`` (pixels; default
:data:`DEFAULT_MAX_PIXELS`, above today's largest sensors), so an operator with
a larger camera raises it, and a shared machine lowers it.
"""

from __future__ import annotations

import os
import struct

__all__ = ["DEFAULT_MAX_PIXELS", "max_pixels", "header_size", "pixels_refused"]

#: Default of ``HDRCAP_MAX_PIXELS``: 200 MP (medium-format sensors reach 150 MP).
DEFAULT_MAX_PIXELS = 200_000_000
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # SOF0..SOF15 less DHT, JPG, DAC


def max_pixels() -> int:
    """``HDRCAP_MAX_PIXELS`` as an integer ≥ 1 (the default where unset; a bad value is a ValueError)."""
    raw = os.environ.get("HDRCAP_MAX_PIXELS", "").strip()
    if not raw:
        return DEFAULT_MAX_PIXELS
    try:
        n = int(float(raw))
    except ValueError:
        raise ValueError(f"HDRCAP_MAX_PIXELS: {raw!r} is not a number of pixels") from None
    if n < 1:
        raise ValueError(f"HDRCAP_MAX_PIXELS: {raw!r} must be at least 1")
    return n


def header_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` claimed by a PNG, JPEG or TIFF header, or None for other formats / no header found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff_size(data, "<" if data[:2] == b"II" else ">")
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    pos, size = 2, len(data)
    while pos + 4 <= size:
        if data[pos] != 0xFF:
            pos += 1
            continue
        marker = data[pos + 1]
        if marker == 0xFF or marker == 0x01 or 0xD0 <= marker <= 0xD8:  # fill byte, TEM, RSTn, SOI: no length
            pos += 1 if marker == 0xFF else 2
            continue
        if marker in (0xD9, 0xDA):  # EOI, or SOS before any frame header
            return None
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if marker in _SOF_MARKERS and pos + 9 <= size:
            h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
            return int(w), int(h)
        pos += 2 + length
    return None


def _tiff_size(data: bytes, bo: str) -> tuple[int, int] | None:
    try:
        (ifd,) = struct.unpack(bo + "I", data[4:8])
        (n,) = struct.unpack(bo + "H", data[ifd:ifd + 2])
        dims: dict[int, int] = {}
        for k in range(min(n, 4096)):
            tag, typ, _count, value = struct.unpack(bo + "HHI4s", data[ifd + 2 + 12 * k:ifd + 14 + 12 * k])
            if tag in (256, 257):  # ImageWidth, ImageLength: SHORT or LONG
                dims[tag] = struct.unpack(bo + ("H" if typ == 3 else "I"), value[:2] if typ == 3 else value)[0]
    except struct.error:
        return None
    if 256 in dims and 257 in dims:
        return int(dims[256]), int(dims[257])
    return None


def pixels_refused(data: bytes) -> str | None:
    """Why an encoded image is too large to decode (its header's size against :func:`max_pixels`), or None."""
    dims = header_size(data)
    if dims is None:
        return None
    w, h = dims
    limit = max_pixels()
    if w * h > limit:
        return (f"its header claims {w}×{h} pixels ({w * h / 1e6:.1f} MP), more than HDRCAP_MAX_PIXELS "
                f"({limit / 1e6:g} MP); refused before decoding")
    return None
