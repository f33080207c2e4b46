"""Out-of-space classification, write health and catalog rows kept across a full disk.

A full disk reaches the daemon in several forms, one per library: an
``OSError`` with ``errno`` ENOSPC or EDQUOT (Python's own writes, OpenCV's
temporaries), OpenEXR's C++ exception text (``Failed to write pixel data …
No space left on device.``: the library formats ``strerror(errno)`` into a
plain ``Exception``), and SQLite's ``SQLITE_FULL`` ("database or disk is
full", result code 13, https://www.sqlite.org/rescode.html#full).
:func:`out_of_space` recognises all of them anywhere in an exception's chain,
so every write path pauses capture the same way.

:class:`WriteHealth` keeps the outcome of the last writes: ``/healthz`` is
503 while the most recent one failed (for any reason: a full disk, too many
open files, a permission lost) and 200 again from the first write that works.
Writes are numbered; ``/healthz`` sends the number of the latest one it judged
(``X-Hdrcap-Writes``) and each change of verdict is logged once with the number
of the write that made it (``writes_failing``, ``writes_recovered``), so the
verdict of any answer can be checked against the log exactly, with no timing.

:class:`RowBacklog` holds catalog rows that SQLite refused for lack of space
and commits them, in order, once the disk has room again (before capture
resumes), so a full disk loses no record of a bracket. Rows still held when
the daemon stops are logged one JSON object each (``catalog_row_lost``),
and a written bracket whose row never reached the catalog is adopted by the
next start's sweep (:mod:`.orphans`).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import sqlite3
import threading
from collections import deque
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from .logs import event

if TYPE_CHECKING:
    import numpy as np

__all__ = ["out_of_space", "room_for", "WriteHealth", "RowBacklog", "SQLITE_FULL"]

log = logging.getLogger("hdrcap.daemon.write_health")
#: SQLite's primary result code for "database or disk is full".
SQLITE_FULL = 13
_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_FULL_TEXTS = tuple(os.strerror(e).lower() for e in _FULL_ERRNOS) + ("database or disk is full",)


def out_of_space(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or any exception in its ``__cause__`` / ``__context__`` chain) says the disk is full."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in _FULL_ERRNOS:
            return True
        if isinstance(exc, sqlite3.Error) and (getattr(exc, "sqlite_errorcode", 0) or 0) & 0xFF == SQLITE_FULL:
            return True
        if getattr(exc, "out_of_space", False):
            return True
        text = str(exc).lower()
        if any(t in text for t in _FULL_TEXTS):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def room_for(*arrays: "np.ndarray | None") -> int:
    """Bytes to keep free for one more bracket like this one: twice its arrays' uncompressed size.

    An upper bound of what its files take (EXR stores half floats, compressed; the preview is a JPEG), so
    that after a write failed for want of space, retention keeps room for the next bracket whatever the
    configured floor (:meth:`.retention.Retention.need_room`).
    """
    return 2 * sum(int(a.nbytes) for a in arrays if a is not None)


class WriteHealth:
    """The outcome of the last ``window`` writes; :attr:`failing` is the reason while the latest failed."""

    def __init__(self, window: int = 8) -> None:
        self._lock = threading.Lock()
        self._last: deque[str | None] = deque(maxlen=window)
        self._seq = 0  # writes so far: the number of the latest

    def ok(self) -> None:
        self._add(None)

    def failed(self, reason: str) -> None:
        self._add(reason.splitlines()[0] if reason else "write failed")

    def _add(self, outcome: str | None) -> None:
        with self._lock:  # the change is logged before any answer can carry the new number
            was = bool(self._last) and self._last[-1] is not None
            self._seq += 1
            self._last.append(outcome)
            if outcome is not None and not was:
                event(log, logging.WARNING, "writes_failing", f"write {self._seq} failed: {outcome}",
                      write=self._seq, error=outcome)
            elif outcome is None and was:
                event(log, logging.INFO, "writes_recovered", f"write {self._seq} succeeded", write=self._seq)

    def state(self) -> tuple[int, str | None]:
        """``(number of the latest write, failing)`` read together."""
        with self._lock:
            if not self._last or self._last[-1] is None:
                return self._seq, None
            bad = sum(1 for r in self._last if r is not None)
            return self._seq, f"{bad} of the last {len(self._last)} writes failed; last: {self._last[-1]}"

    @property
    def failing(self) -> str | None:
        """``"k of the last n writes failed; last: <reason>"`` while the latest write failed, else None."""
        return self.state()[1]


class RowBacklog:
    """Catalog rows refused for lack of space, committed in order by :meth:`flush` (at most ``limit`` held)."""

    def __init__(self, limit: int = 100_000) -> None:
        self._lock = threading.Lock()
        self._rows: deque[dict[str, Any]] = deque()
        self.limit = limit

    def __len__(self) -> int:
        with self._lock:
            return len(self._rows)

    def keep(self, row: Mapping[str, Any]) -> None:
        with self._lock:
            if len(self._rows) >= self.limit:
                lost = self._rows.popleft()
                event(log, logging.ERROR, "catalog_row_lost", "catalog backlog full: "
                      + json.dumps(lost, default=str), row=json.dumps(lost, default=str))
            self._rows.append(dict(row))

    def flush(self, add: Callable[[Mapping[str, Any]], object]) -> bool:
        """Commit held rows in order with ``add``; True once none is left (an error leaves the rest held)."""
        with self._lock:
            while self._rows:
                try:
                    add(self._rows[0])
                except Exception as exc:  # CatalogError: still full, or the catalog is gone; kept for later
                    event(log, logging.DEBUG, "catalog_backlog_retry", f"{len(self._rows)} row(s) held: {exc}")
                    return False
                self._rows.popleft()
            return True

    def drop_all(self) -> None:
        """At exit: log every row still held (one ``catalog_row_lost`` event each), then forget them."""
        with self._lock:
            rows, self._rows = list(self._rows), deque()
        for row in rows:
            text = json.dumps(row, default=str)
            event(log, logging.ERROR, "catalog_row_lost", f"catalog full at exit; row not recorded: {text}", row=text)
