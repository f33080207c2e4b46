"""The exposure a camera reports back, compared with the one it was commanded.

A frame's time is known up to three ways (:class:`capture.camera.FrameMeta`):
the time commanded, the camera's own exposure property read back once set
(PTP ExposureTime 0x500D through GetDevicePropValue, ISO 15740 §13.5.3;
V4L2 ``exposure_time_absolute`` through VIDIOC_G_CTRL, in 100 µs units) and
the frame's EXIF ExposureTime. A camera rounds: the commanded entry of its
shutter table is a marking whose shutter really runs the power-of-two time
behind it (1/60 is 2⁻⁶, :func:`capture.shutter.true_time_for_nominal`), and a
property in device units holds a whole number of them. A report is therefore
accepted when it lies within half the table's step (log2) of the commanded
marking or of its series value — nearer to the commanded entry than to
either neighbour — or within one device unit of either. Any report beyond
that means the camera did something else (a dial not in manual, a firmware
that writes the tag wrong, a control the driver ignored) and the frame's
time is unknown: the bracket is refused with all three values rather than
merged with any of them. Where they agree, the merge uses the EXIF time,
else the property, else the commanded series value
(:attr:`~capture.camera.FrameMeta.exposure_source`, recorded per frame in
the radiance file's ``exposure_times_metadata_source``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..camera import Frame
from ..shutter import true_time_for_nominal

__all__ = ["DEFAULT_STEP_STOPS", "table_step_stops", "readback_mismatch"]

#: The table step assumed where a camera lists fewer than two shutter speeds, stops.
DEFAULT_STEP_STOPS = 1.0


def table_step_stops(supported_s: Sequence[float]) -> float:
    """The shutter table's step: the median log2 gap between neighbouring entries (a third-stop table of
    markings has gaps of 0.26 to 0.42 stops, as 1/50, 1/60, 1/80 are rounded labels; its median is 1/3)."""
    logs = sorted({math.log2(t) for t in supported_s if t > 0 and math.isfinite(t)})
    gaps = sorted(b - a for a, b in zip(logs, logs[1:]))
    return gaps[len(gaps) // 2] if gaps else DEFAULT_STEP_STOPS


def _stops(a: float, b: float) -> float:
    return abs(math.log2(a / b)) if a > 0 and b > 0 else math.inf


def _agrees(report: float, commanded: float, series: float, half_step: float, quantum_s: float) -> bool:
    return any(_stops(report, ref) <= half_step + 1e-9 or abs(report - ref) <= quantum_s + 1e-12
               for ref in (commanded, series))


def readback_mismatch(frames: Sequence[Frame], supported_s: Sequence[float] = (),
                      quantum_s: float = 0.0) -> str | None:
    """Why a frame's reported exposure cannot be trusted (the first such frame, all three values), or None.

    ``supported_s``: the camera's shutter table (its step sets the rounding allowed); ``quantum_s``: the
    device unit of its exposure property (0.1 ms for PTP, ``units`` for V4L2; 0 where it reports seconds).
    """
    half = table_step_stops(supported_s) / 2
    for i, f in enumerate(frames):
        commanded = f.meta.nominal_exposure_s
        if not commanded or commanded <= 0:
            continue
        commanded = float(commanded)
        series = true_time_for_nominal(commanded)
        reports = {"property": f.meta.property_exposure_s, "EXIF": f.meta.true_exposure_s}
        wrong = [k for k, v in reports.items() if v is not None and not _agrees(float(v), commanded, series, half,
                                                                                quantum_s)]
        if not wrong:
            continue
        shown = ", ".join(f"{k} {float(v):.6g} s" if v is not None else f"{k} not reported" for k, v in reports.items())
        worst = max(min(_stops(float(reports[k]), commanded), _stops(float(reports[k]), series))  # type: ignore[arg-type]
                    for k in wrong)
        return (f"frame {i}: exposure read back disagrees: commanded {commanded:.6g} s (the camera's series value "
                f"{series:.6g} s), {shown}; the {' and '.join(wrong)} {'is' if len(wrong) == 1 else 'are'} "
                f"{worst:.2f} stops off, beyond the camera's rounding (half its {2 * half:.2g}-stop table step"
                f"{f' or {quantum_s:g} s' if quantum_s else ''}); the frame's time is unknown")
    return None
