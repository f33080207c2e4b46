"""The exposure a camera reports back, compared with the one it was commanded.

A camera rounds a commanded time to its own series (third stops: 1/60 is
really 2⁻⁶, :func:`capture.bracket.true_time_for_nominal`), and reports what it
did in the frame's EXIF ExposureTime. The two may differ by that rounding;
beyond :data:`TOLERANCE_STOPS` the camera did something else (a dial not in
manual, a firmware that writes the tag wrong) and the frame's time is
unknown: the bracket is refused with all three values — commanded, the
camera's series value for it, and the read-back — rather than merged with
either. Where they agree, the merge uses the read-back (the catalog's
``true_s``) and the commanded times are kept as ``nominal_s``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..shutter import true_time_for_nominal
from ..camera import Frame

__all__ = ["TOLERANCE_STOPS", "readback_mismatch"]

#: Largest disagreement accepted between the read-back time and the camera's series value, stops.
TOLERANCE_STOPS = 0.5


def readback_mismatch(frames: Sequence[Frame], tolerance_stops: float = TOLERANCE_STOPS) -> str | None:
    """Why the read-back exposure of a frame cannot be trusted (the first such frame), or None."""
    for i, f in enumerate(frames):
        commanded, read = f.meta.nominal_exposure_s, f.meta.true_exposure_s
        if read is None or not commanded or commanded <= 0:
            continue
        series = true_time_for_nominal(float(commanded))
        stops = abs(math.log2(float(read) / series)) if read > 0 else math.inf
        if stops > tolerance_stops:
            return (f"frame {i}: exposure read back {float(read):.6g} s, commanded {float(commanded):.6g} s "
                    f"(the camera's series value {series:.6g} s): {stops:.2f} stops apart, beyond the "
                    f"camera's rounding ({tolerance_stops:g} stops); the frame's time is unknown")
    return None
