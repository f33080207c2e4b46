"""EXIF values checked for their TIFF type before they are trusted.

EXIF 2.32 (CIPA DC-008) §4.6.5 defines ExposureTime (tag 0x829A) as one
RATIONAL. A camera that writes it as another type — two SHORTs, say — would
otherwise be read as its first number (``1`` for 1/1000 s) and merged with a
time 1000× wrong; such a tag is an error naming it, not a number. One
floating-point value (FLOAT or DOUBLE, which some writers — Pillow among them —
use for a Python float) is accepted too: it cannot be misread. Pillow decodes a
RATIONAL as :class:`PIL.TiffImagePlugin.IFDRational`, FLOAT/DOUBLE as ``float``
and the integer types as ``int`` (tuples where the count is above one), so the
check is on the decoded value's type.
"""

from __future__ import annotations

import math

__all__ = ["EXIF_EXPOSURE_TIME", "ExifTypeError", "exposure_time"]

EXIF_EXPOSURE_TIME = 0x829A


class ExifTypeError(ValueError):
    """An EXIF tag of the wrong TIFF type or count; the message names the tag."""


def _describe(value: object) -> str:
    if isinstance(value, tuple):
        kinds = sorted({type(v).__name__ for v in value})
        return f"{len(value)} value(s) of type {'/'.join(kinds) or 'none'} {value[:4]!r}"
    return f"one value of type {type(value).__name__} ({value!r:.40})"


def exposure_time(value: object) -> float | None:
    """ExposureTime from Pillow's decoded EXIF: seconds, None when absent or not a positive finite time.

    :class:`ExifTypeError` when the tag is not one RATIONAL (EXIF 2.32 §4.6.5) or one floating-point value.
    """
    if value is None:
        return None
    from PIL.TiffImagePlugin import IFDRational

    if isinstance(value, tuple) and len(value) == 1:
        value = value[0]
    if not isinstance(value, (IFDRational, float)):
        raise ExifTypeError(f"EXIF ExposureTime (tag 0x829A) is {_describe(value)}, not one RATIONAL")
    try:
        f = float(value)
    except (ZeroDivisionError, ValueError, OverflowError):
        return None
    return f if math.isfinite(f) and f > 0 else None
