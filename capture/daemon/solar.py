"""Sunrise and sunset from latitude/longitude: the NOAA solar position equations.

Implemented here because none of the project's dependencies (numpy, scipy,
OpenCV, OpenEXR, rawpy, pyusb, Pillow) computes solar positions. The equations
are those of the NOAA Global Monitoring Laboratory's Solar Calculator
spreadsheet (after Jean Meeus, *Astronomical Algorithms*, 2nd ed., 1998,
chapters 25 and 28): geometric mean longitude and anomaly of the Sun, equation
of centre, apparent longitude, obliquity of the ecliptic, declination and the
equation of time. Sunrise/sunset are the times the Sun's centre is 0.833°
below the horizon (refraction 34′ plus the semi-diameter 16′), as NOAA uses.
Each event is solved twice, the second time with the Sun's position at the
first estimate, which brings the result within a few seconds of NOAA's tables
at non-polar latitudes (the spreadsheet itself claims about a minute).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import date, datetime, timedelta, timezone

__all__ = ["SunEvents", "sun_events", "solar_declination_eqtime"]

_ZENITH_DEG = 90.833


@dataclass(frozen=True)
class SunEvents:
    """Sunrise and sunset (UTC) of one civil date at a place; both None in polar day or night."""

    sunrise: datetime | None
    sunset: datetime | None
    polar: str | None  # None, "day" (Sun never sets) or "night" (never rises)


def _julian_day(t: datetime) -> float:
    return t.timestamp() / 86400.0 + 2440587.5


def solar_declination_eqtime(t: datetime) -> tuple[float, float]:
    """Solar declination (degrees) and equation of time (minutes) at UTC time ``t`` (NOAA/Meeus)."""
    jc = (_julian_day(t) - 2451545.0) / 36525.0
    l0 = (280.46646 + jc * (36000.76983 + jc * 0.0003032)) % 360.0
    m = 357.52911 + jc * (35999.05029 - 0.0001537 * jc)
    e = 0.016708634 - jc * (0.000042037 + 0.0000001267 * jc)
    mr = math.radians(m)
    c = (math.sin(mr) * (1.914602 - jc * (0.004817 + 0.000014 * jc))
         + math.sin(2 * mr) * (0.019993 - 0.000101 * jc) + math.sin(3 * mr) * 0.000289)
    omega = math.radians(125.04 - 1934.136 * jc)
    app_long = math.radians(l0 + c - 0.00569 - 0.00478 * math.sin(omega))
    eps0 = 23.0 + (26.0 + (21.448 - jc * (46.815 + jc * (0.00059 - jc * 0.001813))) / 60.0) / 60.0
    eps = math.radians(eps0 + 0.00256 * math.cos(omega))
    decl = math.degrees(math.asin(math.sin(eps) * math.sin(app_long)))
    y = math.tan(eps / 2) ** 2
    l0r = math.radians(l0)
    eqt = 4.0 * math.degrees(
        y * math.sin(2 * l0r) - 2 * e * math.sin(mr) + 4 * e * y * math.sin(mr) * math.cos(2 * l0r)
        - 0.5 * y * y * math.sin(4 * l0r) - 1.25 * e * e * math.sin(2 * mr)
    )
    return decl, eqt


def _event_minutes(day: date, lat: float, lon: float, rising: bool, at: datetime) -> float | str:
    """Minutes after 00:00 UTC of ``day`` of the event, with the Sun's position taken at ``at``."""
    decl, eqt = solar_declination_eqtime(at)
    latr, declr = math.radians(lat), math.radians(decl)
    cos_ha = math.cos(math.radians(_ZENITH_DEG)) / (math.cos(latr) * math.cos(declr)) - math.tan(latr) * math.tan(declr)
    if cos_ha > 1.0:
        return "night"
    if cos_ha < -1.0:
        return "day"
    ha = math.degrees(math.acos(cos_ha))
    noon = 720.0 - 4.0 * lon - eqt
    return noon - 4.0 * ha if rising else noon + 4.0 * ha


def sun_events(day: date, latitude: float, longitude: float) -> SunEvents:
    """Sunrise and sunset for the UTC date ``day`` at ``latitude`` (north +) / ``longitude`` (east +).

    The events are those around the place's solar noon of that date, so at
    large longitudes one of them may fall on the neighbouring UTC date.
    """
    if not -90.0 <= latitude <= 90.0 or not -180.0 <= longitude <= 180.0:
        raise ValueError(f"latitude/longitude out of range: {latitude}, {longitude}")
    midnight = datetime(day.year, day.month, day.day, tzinfo=timezone.utc)
    out: list[datetime | None] = []
    polar: str | None = None
    for rising in (True, False):
        guess = midnight + timedelta(minutes=720.0 - 4.0 * longitude)
        result: float | str = 0.0
        for _ in range(2):
            result = _event_minutes(day, latitude, longitude, rising, guess)
            if isinstance(result, str):
                break
            guess = midnight + timedelta(minutes=result)
        if isinstance(result, str):
            polar = result
            out.append(None)
        else:
            out.append(guess)
    if polar is not None:
        return SunEvents(None, None, polar)
    return SunEvents(out[0], out[1], None)
