"""Shutter speeds: the marked series, the true times behind the marks, and exposure-time text.

Marked shutter speeds are rounded labels for a geometric series of true
times: full stops are powers of two (1/60 is really 1/64 s, 1/125 is 1/128 s,
1/15 is 1/16 s) and third stops insert 2**(1/3) steps (1/80 ≈ 2**(-19/3) s).
This is the series of ISO 12232 / CIPA DC-004 era cameras; it covers
1/8000 s … 30 s.  A bracket is planned in nominal values (what a camera
accepts) while radiometry uses the true times (:attr:`FrameMeta.exposure_s`).

Backends take their supported speeds from here (:func:`nominal_shutter_speeds`,
:func:`snap_to_supported`); :mod:`capture.bracket` plans brackets over them.
"""

from __future__ import annotations

import math
import re
from fractions import Fraction
from typing import Sequence

__all__ = ["parse_exposure_time", "nominal_shutter_speeds", "true_time_for_nominal", "snap_to_supported"]

# Marked speeds, one per third stop, 1/8000 s … 30 s.  Index i of this table
# is the third-stop exponent k = i - 39, i.e. true time 2**(k/3) s.
_THIRD_STOP_MARKS: tuple[str, ...] = (
    "1/8000", "1/6400", "1/5000", "1/4000", "1/3200", "1/2500", "1/2000",
    "1/1600", "1/1250", "1/1000", "1/800", "1/640", "1/500", "1/400",
    "1/320", "1/250", "1/200", "1/160", "1/125", "1/100", "1/80", "1/60",
    "1/50", "1/40", "1/30", "1/25", "1/20", "1/15", "1/13", "1/10", "1/8",
    "1/6", "1/5", "1/4", "0.3", "0.4", "0.5", "0.6", "0.8", "1", "1.3",
    "1.6", "2", "2.5", "3.2", "4", "5", "6", "8", "10", "13", "15", "20",
    "25", "30",
)
# Half-stop marks, 1/8000 s … 30 s (exponent j = index - 26 in half stops).
_HALF_STOP_MARKS: tuple[str, ...] = (
    "1/8000", "1/6000", "1/4000", "1/3000", "1/2000", "1/1500", "1/1000",
    "1/750", "1/500", "1/350", "1/250", "1/180", "1/125", "1/90", "1/60",
    "1/45", "1/30", "1/20", "1/15", "1/10", "1/8", "1/6", "1/4", "0.3",
    "1/2", "0.7", "1", "1.5", "2", "3", "4", "6", "8", "10", "15", "20",
    "30",
)

_NUMBER = r"[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?"
_TIME_RE = re.compile(rf"^\s*({_NUMBER})\s*(?:/\s*({_NUMBER}))?\s*s?\s*$")


def parse_exposure_time(text: str) -> float:
    """Parse ``"1/60"``, ``"0.5"``, ``"2"`` (an optional trailing ``s``) into seconds.

    Raises :class:`ValueError` for anything else, and for zero, negative,
    infinite or NaN times.
    """
    if not isinstance(text, str):
        raise ValueError(f"exposure time must be a string like '1/60', got {text!r}")
    m = _TIME_RE.match(text)
    if m is None:
        raise ValueError(f"invalid exposure time {text!r}: expected seconds like '1/60', '0.5' or '2'")
    num = float(m.group(1))
    den = float(m.group(2)) if m.group(2) is not None else 1.0
    if den == 0.0:
        raise ValueError(f"invalid exposure time {text!r}: division by zero")
    value = num / den
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"invalid exposure time {text!r}: must be a finite time > 0 s")
    return value


def _mark_value(mark: str) -> float:
    return float(Fraction(mark))


def nominal_shutter_speeds(min_s: float = 1 / 8000, max_s: float = 30.0, stops_fraction: int = 3) -> list[float]:
    """The conventional marked shutter speeds within ``[min_s, max_s]``, ascending.

    ``stops_fraction`` is 3 (third stops: …1/60, 1/80, 1/100, 1/125…),
    2 (half stops) or 1 (full stops: …1/30, 1/60, 1/125…).  The marked series
    spans 1/8000 s … 30 s; bounds are compared with a 1 % tolerance so that
    ``1/8000`` and ``30`` are included when passed.
    """
    if not (math.isfinite(min_s) and math.isfinite(max_s)) or min_s <= 0 or max_s < min_s:
        raise ValueError(f"invalid shutter range {min_s!r} … {max_s!r} s")
    if stops_fraction == 3:
        marks = [_mark_value(m) for m in _THIRD_STOP_MARKS]
    elif stops_fraction == 2:
        marks = [_mark_value(m) for m in _HALF_STOP_MARKS]
    elif stops_fraction == 1:
        marks = [_mark_value(m) for m in _THIRD_STOP_MARKS[::3]]
    else:
        raise ValueError(f"stops_fraction must be 1, 2 or 3, got {stops_fraction!r}")
    lo, hi = min_s * (1 - 0.01), max_s * (1 + 0.01)
    return [m for m in marks if lo <= m <= hi]


def true_time_for_nominal(nominal_s: float, stops_fraction: int = 3) -> float:
    """The exact geometric time behind a marked speed: ``2**(round(n*log2(t))/n)``.

    With the default ``n = 3`` every third- and full-stop mark maps to its
    true value (1/60 → 1/64, 1/125 → 1/128, 1/15 → 1/16, 1/80 → 2**(-19/3));
    pass ``stops_fraction=2`` for half-stop marks (1/90 → 2**-6.5).
    """
    if not math.isfinite(nominal_s) or nominal_s <= 0:
        raise ValueError(f"exposure time must be finite and > 0, got {nominal_s!r}")
    if stops_fraction not in (1, 2, 3):
        raise ValueError(f"stops_fraction must be 1, 2 or 3, got {stops_fraction!r}")
    n = stops_fraction
    return float(2.0 ** (round(n * math.log2(nominal_s)) / n))


def snap_to_supported(time_s: float, supported: Sequence[float]) -> float:
    """The supported time nearest to ``time_s`` in log2 (ties go to the shorter)."""
    if not math.isfinite(time_s) or time_s <= 0:
        raise ValueError(f"exposure time must be finite and > 0, got {time_s!r}")
    values = sorted(float(s) for s in supported)
    if not values:
        raise ValueError("no supported exposure times to snap to")
    if values[0] <= 0:
        raise ValueError(f"supported exposure times must be > 0, got {values[0]!r}")
    target = math.log2(time_s)
    return min(values, key=lambda s: abs(math.log2(s) - target))
