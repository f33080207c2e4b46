"""Bounded queues between pipeline stages with the two back-pressure policies.

``wait``: a full queue blocks the producing stage (ultimately the camera
waits; nothing is lost). ``drop_oldest``: a full queue discards its oldest
bracket to make room, and the caller counts and records it. Either way memory
is bounded by ``queue_size`` brackets per queue whatever the camera's pace.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

__all__ = ["StageQueue", "Closed"]

T = TypeVar("T")


class Closed(Exception):
    """The queue was closed and is empty: the stage reading it is done."""


class StageQueue(Generic[T]):
    def __init__(self, name: str, maxsize: int, policy: str) -> None:
        if policy not in ("wait", "drop_oldest"):
            raise ValueError(f"unknown queue policy {policy!r}")
        self.name, self.maxsize, self.policy = name, maxsize, policy
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._full_puts = 0  # full puts since the last one that found room (:meth:`episode`)

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(self, item: T, abort: threading.Event) -> tuple[bool, T | None]:
        """Enqueue; returns (was the queue full, the bracket dropped to make room or None).

        Under ``wait`` blocks while full; gives up (returning the item itself as
        dropped) when ``abort`` is set.
        """
        with self._cond:
            full = len(self._items) >= self.maxsize
            dropped: T | None = None
            if full and self.policy == "drop_oldest":
                dropped = self._items.popleft()
            while len(self._items) >= self.maxsize:
                if abort.is_set():
                    return True, item
                self._cond.wait(0.1)
            self._items.append(item)
            self._cond.notify_all()
            return full, dropped

    def episode(self, full: bool) -> tuple[str | None, int]:
        """One put's ``full`` as part of an episode of back-pressure, for the log: ``("behind", 1)`` on the
        first full put after one with room, ``("caught_up", n)`` on the first put with room after ``n`` full
        ones, else ``(None, n)``. A queue that stays full (a flat-out camera under ``wait``: every put) is
        then logged twice per episode instead of once per bracket, month after month. Called by the queue's
        one producer after each :meth:`put`."""
        if full:
            self._full_puts += 1
            return ("behind" if self._full_puts == 1 else None), self._full_puts
        n, self._full_puts = self._full_puts, 0
        return ("caught_up" if n else None), n

    def get(self, timeout: float = 0.2) -> T | None:
        """Next item, None on timeout; raises :class:`Closed` once closed and drained."""
        with self._cond:
            if not self._items:
                if self._closed:
                    raise Closed
                self._cond.wait(timeout)
                if not self._items:
                    if self._closed:
                        raise Closed
                    return None
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def resize(self, maxsize: int) -> None:
        """A new bound (SIGHUP ``pipeline.queue_size``); a queue above it takes no more until drained below it."""
        with self._cond:
            self.maxsize = int(maxsize)
            self._cond.notify_all()

    def drain(self) -> list[T]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            self._cond.notify_all()
            return items

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
