"""When the next bracket may start: continuous, every S seconds, or inside daily time windows.

* ``continuous`` — the next bracket starts as soon as the capture stage is free.
* ``interval`` — bracket *starts* are ``interval_s`` apart (a slow bracket is
  not followed by a burst: the next start is ``max(now, last + interval)``).
  The pipeline measures the time since the last start on the monotonic clock,
  so a step of the wall clock (NTP, RTC correction) never stretches the wait;
  measured on the wall clock the wait is clamped to ``interval_s``.
* ``windows`` — like ``interval`` (``interval_s = 0``: continuous) but only
  inside one of the daily windows. A window edge is a local clock time in
  ``schedule.timezone`` or ``sunrise``/``sunset`` (:mod:`.solar`, NOAA) at
  ``schedule.latitude``/``longitude``, each plus its offset in minutes. A
  window whose end is before its start wraps past midnight (22:00–04:00).
  Windows are evaluated on the local calendar date.

Polar day and night (the Sun does not set or rise that date). A *night*
window — one that starts at ``sunset`` or ends at ``sunrise`` (sunset→sunrise,
sunset→04:00, 22:00→sunrise) — lasts the whole day in polar night and is empty
in polar day; every other window with a solar edge (sunrise→sunset,
sunrise→12:00, 12:00→sunset) lasts the whole day in polar day and is empty in
polar night. Offsets do not apply on polar dates.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import date, datetime, timedelta, timezone
from zoneinfo import ZoneInfo

from .config import DaemonConfig, Window, clock_time
from .solar import sun_events

__all__ = ["Schedule", "Decision"]


@dataclass(frozen=True)
class Decision:
    wait_s: float  # 0: start now
    reason: str  # "now", "interval", "outside window (next at …)"


class Schedule:
    """Stateless given (now, last start); rebuilt from the config on SIGHUP."""

    def __init__(self, cfg: DaemonConfig) -> None:
        self.mode = cfg.schedule_mode
        self.interval_s = cfg.interval_s
        self.tz = ZoneInfo(cfg.timezone)
        self.lat, self.lon = cfg.latitude, cfg.longitude
        self.windows = cfg.windows

    def _edge(self, day: date, edge: str, offset_min: float) -> datetime | str:
        if edge in ("sunrise", "sunset"):
            assert self.lat is not None and self.lon is not None
            # The local date's solar events: use the UTC date of local noon.
            noon = datetime(day.year, day.month, day.day, 12, tzinfo=self.tz).astimezone(timezone.utc)
            ev = sun_events(noon.date(), self.lat, self.lon)
            if ev.polar is not None:
                return ev.polar
            t = ev.sunrise if edge == "sunrise" else ev.sunset
            assert t is not None
        else:
            t = datetime.combine(day, clock_time(edge), tzinfo=self.tz)
        return t + timedelta(minutes=offset_min)

    def intervals(self, day: date, w: Window) -> list[tuple[datetime, datetime]]:
        """The window on local date ``day`` as aware (start, end) pairs; see the module docstring for polar dates."""
        s, e = self._edge(day, w.start, w.start_offset_min), self._edge(day, w.end, w.end_offset_min)
        day_start = datetime.combine(day, datetime.min.time(), tzinfo=self.tz)
        polar = s if isinstance(s, str) else e if isinstance(e, str) else None
        if polar is not None:
            night_window = w.start == "sunset" or w.end == "sunrise"
            # a night window is open while the Sun is down: all of a polar night, none of a polar day
            open_all_day = (polar == "night") if night_window else (polar == "day")
            return [(day_start, day_start + timedelta(days=1))] if open_all_day else []
        assert isinstance(s, datetime) and isinstance(e, datetime)
        if e <= s:
            e = e + timedelta(days=1)
        return [(s, e)]

    def _window_at(self, now: datetime) -> tuple[bool, datetime | None]:
        """(inside a window now, start of the next window if not)."""
        local = now.astimezone(self.tz).date()
        nxt: datetime | None = None
        for d in range(-1, 3):
            day = local + timedelta(days=d)
            for w in self.windows:
                for s, e in self.intervals(day, w):
                    if s <= now < e:
                        return True, None
                    if s > now and (nxt is None or s < nxt):
                        nxt = s
        return False, nxt

    def decide(self, now: datetime, last_start: datetime | None, since_last_s: float | None = None) -> Decision:
        """How long to wait before the next bracket may start.

        ``since_last_s``: seconds since the last start on a monotonic clock (the pipeline passes it);
        when given it is used for the interval instead of ``now - last_start``.
        """
        if self.mode == "windows":
            inside, nxt = self._window_at(now)
            if not inside:
                if nxt is None:
                    return Decision(3600.0, "outside window (none in the next 2 days)")
                return Decision(max(0.0, (nxt - now).total_seconds()), f"outside window (next at {nxt.isoformat()})")
        if self.mode in ("interval", "windows") and (last_start is not None or since_last_s is not None) \
                and self.interval_s > 0:
            if since_last_s is not None:
                wait = self.interval_s - since_last_s
            else:
                assert last_start is not None
                wait = (last_start + timedelta(seconds=self.interval_s) - now).total_seconds()
            wait = min(wait, self.interval_s)  # the wall clock stepped back: never more than one interval
            if wait > 0:
                return Decision(wait, "interval")
        return Decision(0.0, "now")
