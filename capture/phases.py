"""Wall time and memory of a command's phases (interpreter start, decoding, alignment, merge, writing …).

A command opens a recording (:func:`recording`); code anywhere on its thread then calls :func:`mark` at the
end of each phase, which charges the time since the previous mark to that phase. Without an open recording
(the daemon, the library used from Python, another thread) :func:`mark` does nothing and costs one
context-variable lookup, so the pipeline can mark its stages unconditionally.

Each phase also records the CPU time the whole process (every thread) spent in it (``os.times``), which on a
shared machine says what the phase costs better than its wall time does. Memory is the process's resident set: its current size at the mark (``/proc/self/statm``) and the
high-water mark so far (``getrusage``'s ``ru_maxrss``), the figure ``/usr/bin/time`` reports as the
command's peak. ``hdrcap -v`` logs one line per phase when the command ends.
"""

from __future__ import annotations

import contextvars
import logging
import os
import resource
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

log = logging.getLogger("hdrcap.phases")

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def rss_mb() -> float | None:
    """Current resident set of this process in MB (Linux ``/proc/self/statm``), None elsewhere."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE / 1e6
    except (OSError, ValueError, IndexError):
        return None


def peak_rss_mb() -> float:
    """High-water resident set of this process so far, in MB (``ru_maxrss`` is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6


def process_age_s() -> float | None:
    """Seconds since this process was started by the kernel (``/proc/self/stat`` field 22, in clock ticks
    since boot, against ``CLOCK_BOOTTIME``), None where that is not available. Resolution: one tick (10 ms)."""
    try:
        with open("/proc/self/stat") as f:
            stat = f.read()
        start_ticks = int(stat.rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def cpu_s() -> float:
    """CPU seconds (user + system) this process has used so far, all its threads together."""
    t = os.times()
    return t.user + t.system


@dataclass
class Phase:
    name: str
    seconds: float
    rss_mb: float | None
    peak_mb: float
    cpu_s: float = float("nan")


@dataclass
class Recording:
    """The phases marked so far, in order."""

    phases: list[Phase] = field(default_factory=list)
    last: float = field(default_factory=time.perf_counter)
    start: float = field(default_factory=time.perf_counter)
    last_cpu: float = field(default_factory=cpu_s)

    def mark(self, name: str) -> None:
        now, cpu = time.perf_counter(), cpu_s()
        seconds, self.last = now - self.last, now
        used, self.last_cpu = cpu - self.last_cpu, cpu
        if self.phases and self.phases[-1].name == name:  # the same phase again (e.g. a loop): one line
            self.phases[-1].seconds += seconds
            self.phases[-1].cpu_s += used
            self.phases[-1].rss_mb, self.phases[-1].peak_mb = rss_mb(), peak_rss_mb()
        else:
            self.phases.append(Phase(name, seconds, rss_mb(), peak_rss_mb(), used))

    def lines(self) -> list[str]:
        """One line per phase: seconds, share of the total, CPU seconds, resident set and peak after it."""
        total = sum(p.seconds for p in self.phases) or float("nan")
        total_cpu = sum(p.cpu_s for p in self.phases)
        out = []
        for p in self.phases:
            rss = "" if p.rss_mb is None else f"  RSS {p.rss_mb:6.0f} MB"
            out.append(f"phase {p.name:<22s} {p.seconds:6.3f} s {100 * p.seconds / total:5.1f} %  cpu {p.cpu_s:6.3f} s"
                       f"{rss}  peak {p.peak_mb:6.0f} MB")
        out.append(f"phase {'total':<22s} {total:6.3f} s         cpu {total_cpu:6.3f} s")
        return out


_current: contextvars.ContextVar[Recording | None] = contextvars.ContextVar("hdrcap_phases", default=None)


@contextmanager
def recording(startup: str | None = "interpreter and imports") -> Iterator[Recording]:
    """Record the phases marked on this thread until the block ends; logs them at INFO (``-v``) then.

    ``startup`` names a first phase: the time from the process's start to this call (the interpreter's
    start and the imports before it), where the platform tells it.
    """
    rec = Recording()
    age = process_age_s() if startup else None
    if age is not None:
        rec.phases.append(Phase(str(startup), max(age, 0.0), rss_mb(), peak_rss_mb(), rec.last_cpu))
    token = _current.set(rec)
    try:
        yield rec
    finally:
        _current.reset(token)
        if rec.phases:
            for line in rec.lines():
                log.info(line)


def mark(name: str) -> None:
    """End the current phase, named ``name``, of this thread's open recording; nothing when none is open."""
    rec = _current.get()
    if rec is not None:
        rec.mark(name)
