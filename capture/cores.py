"""How many threads this process's CPU-bound pools use (decoding, EXR encoding, lookups).

``$HDRCAP_THREADS`` when set: a batch worker's share of the machine (:mod:`capture.batch.plugin` sets it
with PoCL's and OpenCV's own limits, so two workers on two cores run one thread each instead of two
each, fighting); else the cores this process may run on (its CPU affinity: ``taskset``, a batch job's
cgroup), which ``os.cpu_count`` ignores.
"""

from __future__ import annotations

import os

__all__ = ["THREADS_VARIABLE", "thread_count", "usable_cores"]

THREADS_VARIABLE = "HDRCAP_THREADS"


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity: ``taskset``, a batch job's allocation)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # no affinity API (macOS)
        return os.cpu_count() or 1


def thread_count() -> int:
    """Threads for this process's pools: ``$HDRCAP_THREADS`` (a positive integer), else its usable cores."""
    value = os.environ.get(THREADS_VARIABLE, "").strip()
    if value.isdigit() and int(value) > 0:
        return int(value)
    return usable_cores()
