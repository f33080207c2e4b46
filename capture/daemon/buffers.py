"""The daemon's radiance buffers: a bounded pool of preallocated H×W×3 float32 maps the merge writes into.

The pool holds ``pipeline.queue_size + 2`` buffers (one being merged, a full write queue, one being
written); a buffer goes back when its bracket is written or discarded, so the largest per-bracket
array is never reallocated and memory stays bounded whatever the camera's pace.
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["BufferPool"]


class BufferPool:
    """At most ``size`` preallocated H×W×3 float32 radiance buffers, reused bracket after bracket.

    :meth:`acquire` blocks while all are out (until ``abort`` is set: None);
    a new frame size frees the pool's buffers of the old size.
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._cond = threading.Condition()
        self._free: list[np.ndarray] = []
        self._out = 0
        self._shape: tuple[int, int] | None = None

    def acquire(self, h: int, w: int, abort: threading.Event) -> np.ndarray | None:
        with self._cond:
            if self._shape != (h, w):
                self._shape, self._free = (h, w), []
            while not self._free and self._out >= self.size:
                if abort.is_set():
                    return None
                self._cond.wait(0.2)
            self._out += 1
            return self._free.pop() if self._free else np.empty((h, w, 3), np.float32)

    def resize(self, size: int) -> None:
        """A new number of buffers (SIGHUP ``pipeline.queue_size``); buffers above it are freed as they return."""
        with self._cond:
            self.size = int(size)
            del self._free[max(0, self.size - self._out):]
            self._cond.notify_all()

    def release(self, buf: np.ndarray | None) -> None:
        if buf is None:
            return
        with self._cond:
            self._out -= 1
            if buf.shape[:2] == self._shape and len(self._free) + self._out < self.size:
                self._free.append(buf)
            self._cond.notify()
