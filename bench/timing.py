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
