"""Counters, gauges and stage timings of the running daemon, and their Prometheus text rendering.

The exposition follows the Prometheus text format 0.0.4 (``# HELP``/``# TYPE``
lines, ``name{label="v"} value``); stage durations are summaries
(``_sum``/``_count``) plus a ``_last`` gauge. No client library is among the
project's dependencies and the format is a few lines, so it is written here.
"""

from __future__ import annotations

import threading
import time
from collections import deque

__all__ = ["Metrics", "METRIC_HELP"]

METRIC_HELP: dict[str, tuple[str, str]] = {
    "hdrcap_brackets_captured_total": ("counter", "Brackets whose frames were all captured"),
    "hdrcap_brackets_merged_total": ("counter", "Brackets merged into a radiance map"),
    "hdrcap_brackets_written_total": ("counter", "Brackets whose outputs were written"),
    "hdrcap_brackets_dropped_total": ("counter", "Brackets dropped because a stage fell behind (drop_oldest)"),
    "hdrcap_brackets_discarded_total": ("counter", "Brackets discarded (camera fault, shutdown, failure), by reason"),
    "hdrcap_camera_errors_total": ("counter", "Camera errors, by kind"),
    "hdrcap_camera_reopens_total": ("counter", "Times the camera was re-opened"),
    "hdrcap_queue_full_total": ("counter", "Times a stage found its output queue full, by queue"),
    "hdrcap_write_errors_total": ("counter", "Output writes that failed"),
    "hdrcap_exposure_mismatch_total": ("counter", "Frames whose pixels disagree with their exposure metadata"),
    "hdrcap_pruned_brackets_total": ("counter", "Brackets whose outputs retention deleted"),
    "hdrcap_pruned_bytes_total": ("counter", "Bytes retention freed by deleting outputs"),
    "hdrcap_stage_seconds": ("summary", "Time a stage spent per bracket"),
    "hdrcap_stage_last_seconds": ("gauge", "Time the stage spent on its last bracket"),
    "hdrcap_stage_stalled": ("gauge", "1 while the watchdog sees the stage busy on one bracket longer than stall_s"),
    "hdrcap_queue_depth": ("gauge", "Brackets waiting in a queue"),
    "hdrcap_disk_free_bytes": ("gauge", "Free bytes on the output filesystem"),
    "hdrcap_capture_paused": ("gauge", "1 while capture is paused (disk full)"),
    "hdrcap_calibration_rms_stops": ("gauge", "Last bracket's RMS disagreement with the curve, in stops"),
    "hdrcap_calibration_systematic_stops": ("gauge", "Last bracket's systematic disagreement with the curve "
                                            "(per exposure level; what the drift check watches), in stops"),
    "hdrcap_calibration_drift": ("gauge", "1 while a sustained calibration disagreement is detected"),
    "hdrcap_camera_connected": ("gauge", "1 while the camera is open"),
    "hdrcap_up_seconds": ("gauge", "Seconds since the daemon started"),
}


def _labels(labels: tuple[tuple[str, str], ...]) -> str:
    if not labels:
        return ""
    esc = (v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"') for _, v in labels)
    return "{" + ",".join(f'{k}="{v}"' for (k, _), v in zip(labels, esc)) + "}"


class Metrics:
    """Thread-safe metric store; stages call :meth:`inc`, :meth:`set`, :meth:`observe`."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
        self._sums: dict[tuple[tuple[str, str], ...], list[float]] = {}
        self._written_at: deque[float] = deque(maxlen=1000)
        self.started = time.monotonic()

    def inc(self, name: str, value: float = 1.0, **labels: str) -> None:
        key = tuple(sorted(labels.items()))
        with self._lock:
            d = self._values.setdefault(name, {})
            d[key] = d.get(key, 0.0) + value
            if name == "hdrcap_brackets_written_total":
                self._written_at.append(time.monotonic())

    def set(self, name: str, value: float, **labels: str) -> None:
        with self._lock:
            self._values.setdefault(name, {})[tuple(sorted(labels.items()))] = float(value)

    def get(self, name: str, **labels: str) -> float:
        with self._lock:
            return self._values.get(name, {}).get(tuple(sorted(labels.items())), 0.0)

    def total(self, name: str) -> float:
        with self._lock:
            return sum(self._values.get(name, {}).values())

    def observe(self, stage: str, seconds: float) -> None:
        key = (("stage", stage),)
        with self._lock:
            s = self._sums.setdefault(key, [0.0, 0])
            s[0] += seconds
            s[1] += 1
            self._values.setdefault("hdrcap_stage_last_seconds", {})[key] = seconds

    def stage_summary(self) -> dict[str, dict[str, float]]:
        with self._lock:
            return {dict(k)["stage"]: {"sum_s": v[0], "count": v[1], "mean_s": v[0] / v[1] if v[1] else 0.0}
                    for k, v in self._sums.items()}

    def rate_per_min(self, window_s: float = 600.0) -> float:
        """Brackets written per minute over the last ``window_s`` (or since start)."""
        now = time.monotonic()
        with self._lock:
            recent = [t for t in self._written_at if now - t <= window_s]
        span = min(window_s, now - self.started)
        return 60.0 * len(recent) / span if span > 0 else 0.0

    def render(self) -> str:
        """Prometheus text exposition."""
        self.set("hdrcap_up_seconds", time.monotonic() - self.started)
        lines: list[str] = []
        with self._lock:
            for name, (kind, text) in METRIC_HELP.items():
                if name == "hdrcap_stage_seconds":
                    if not self._sums:
                        continue
                    lines += [f"# HELP {name} {text}", f"# TYPE {name} summary"]
                    for key, (s, n) in sorted(self._sums.items()):
                        lines.append(f"{name}_sum{_labels(key)} {s:.6f}")
                        lines.append(f"{name}_count{_labels(key)} {n}")
                    continue
                series = self._values.get(name)
                if not series:
                    if kind == "counter" and not name.endswith(("discarded_total", "errors_total", "full_total")):
                        series = {(): 0.0}
                    else:
                        continue
                lines += [f"# HELP {name} {text}", f"# TYPE {name} {kind}"]
                for key, v in sorted(series.items()):
                    lines.append(f"{name}{_labels(key)} {v:.17g}")
        return "\n".join(lines) + "\n"
