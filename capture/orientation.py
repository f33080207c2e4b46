"""EXIF orientation (TIFF/EXIF tag 0x0112): the transform that turns stored pixels into the displayed image.

A camera that is held in portrait, or a phone, often stores the sensor's rows as read out and records in
this tag how a viewer must turn them (CIPA DC-008 / EXIF 2.32, sec. 4.6.4 A, "Orientation").  Every viewer,
Pillow's ``ImageOps.exif_transpose`` and OpenCV's ``imread`` apply it, so a merged map that ignored it would
come out turned against what the user sees.  The values and their transforms (the stored image's row 0 and
column 0 as the viewer sees them):

====  ======================================  =====================================
1     top, left: as stored                    nothing
2     top, right                              mirrored left-right
3     bottom, right                           turned 180°
4     bottom, left                            mirrored top-bottom
5     left, top                               transposed (mirrored about the main diagonal)
6     right, top                              turned 90° clockwise
7     right, bottom                           transversed (mirrored about the anti-diagonal)
8     left, bottom                            turned 90° counter-clockwise
====  ======================================  =====================================
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["EXIF_ORIENTATION", "ORIENTATION_NAMES", "apply_orientation", "orientation_of"]

EXIF_ORIENTATION = 0x0112

ORIENTATION_NAMES = {
    1: "as stored",
    2: "mirrored left-right",
    3: "turned 180°",
    4: "mirrored top-bottom",
    5: "transposed",
    6: "turned 90° clockwise",
    7: "transversed",
    8: "turned 90° counter-clockwise",
}


def orientation_of(value: object) -> int:
    """The orientation a tag value asks for: 1..8, and 1 for a missing or out-of-range value (as viewers do)."""
    try:
        v = int(value)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return 1
    return v if v in ORIENTATION_NAMES else 1


def apply_orientation(pixels: NDArray, orientation: int) -> NDArray:
    """``pixels`` (H×W or H×W×C) as displayed under EXIF ``orientation`` (module table); a contiguous array."""
    if orientation == 2:
        out = pixels[:, ::-1]
    elif orientation == 3:
        out = pixels[::-1, ::-1]
    elif orientation == 4:
        out = pixels[::-1]
    elif orientation == 5:
        out = np.swapaxes(pixels, 0, 1)
    elif orientation == 6:
        out = np.rot90(pixels, k=-1)
    elif orientation == 7:
        out = np.swapaxes(pixels[::-1, ::-1], 0, 1)
    elif orientation == 8:
        out = np.rot90(pixels, k=1)
    else:
        out = pixels
    return np.ascontiguousarray(out)
