"""Brackets that fail the same way again and again: stop retrying and say why.

A fault that repeats identically — a camera whose metadata is wrong on every
frame, frames the merge refuses every time — would otherwise discard a
bracket every few seconds forever with nothing but a log line each. After
:data:`LIMIT` brackets in a row discarded for the same reason and message
(numbers masked, so file names and timestamps do not make them differ),
capture stops, ``/healthz`` answers 503 with the reason and ``/status``
carries it as a warning; ``SIGHUP`` (``systemctl reload``) or a restart
retries. Faults with their own recovery are not counted: a lost camera
(re-opened with backoff), timeouts, a full disk (paused until there is
room), shutdown and queue drops.
"""

from __future__ import annotations

import logging
import re
import threading

from .logs import event

__all__ = ["FailureStreak", "LIMIT"]

log = logging.getLogger("hdrcap.daemon")
#: Brackets in a row failing the same way before capture stops retrying.
LIMIT = 10
_NOT_COUNTED = frozenset({"shutdown", "dropped", "disk_full", "camera_timeout", "camera_disconnected"})
_NUMBER = re.compile(r"\d+")


class FailureStreak:
    """Counts identical consecutive failures; :attr:`stuck` is the reason once there were ``limit`` of them."""

    def __init__(self, limit: int = LIMIT) -> None:
        self.limit = limit
        self._lock = threading.Lock()
        self._key: tuple[str, str] | None = None
        self._count = 0
        self.stuck: str | None = None

    def failed(self, reason: str, error: str) -> str | None:
        """One bracket discarded; returns :attr:`stuck` (set when this failure completes a streak)."""
        if reason in _NOT_COUNTED:
            return self.stuck
        key = (reason, _NUMBER.sub("#", error or "")[:200])
        with self._lock:
            self._count = self._count + 1 if key == self._key else 1
            self._key = key
            if self._count < self.limit or self.stuck is not None:
                return self.stuck
            self.stuck = (f"stopped retrying: {self._count} brackets in a row failed the same way ({reason}: "
                          f"{(error or '').splitlines()[0] if error else 'no detail'}); reload or restart to retry")
        event(log, logging.ERROR, "stopped_retrying", self.stuck, reason=reason, error=error, count=self.limit)
        return self.stuck

    def succeeded(self) -> None:
        with self._lock:
            self._key, self._count = None, 0

    def clear(self) -> None:
        """Retry (SIGHUP): forget the streak."""
        with self._lock:
            self._key, self._count, self.stuck = None, 0, None
