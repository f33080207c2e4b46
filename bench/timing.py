"""Timing helper shared by the benchmarks (run as scripts from bench/)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def best_of(fn: Callable[[], T], repeats: int, warmup: bool = False) -> tuple[float, T]:
    """Best wall time of ``repeats`` calls (after one untimed call when ``warmup``) and the last result."""
    if warmup:
        fn()
    best, out = float("inf"), None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out  # type: ignore[return-value]


def interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> tuple[dict[str, float], dict[str, object]]:
    """Best wall time of each function over ``repeats`` rounds that call them in turn (a, b, c, a, b, c, …),
    so that load from other tenants of the machine hits all of them alike; and each one's last result."""
    best = {k: float("inf") for k in fns}
    last: dict[str, object] = {}
    for _ in range(max(1, repeats)):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            last[k] = fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best, last
