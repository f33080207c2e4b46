"""The daemon's state as the HTTP API and the web page report it: the health verdict and the status document.

``health`` is ``/healthz``'s answer: 503 with the first reason that applies (a stalled or dead stage, a
failure repeated until retrying stopped, the latest write failed, capture paused on a full disk, the
camera down), else 200. ``status_document`` is ``/status``'s JSON.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .pipeline import Pipeline

__all__ = ["health", "health_and_writes", "status_document"]


def health(p: "Pipeline") -> tuple[int, str]:
    code, text, _ = health_and_writes(p)
    return code, text


def health_and_writes(p: "Pipeline") -> tuple[int, str, int]:
    """:func:`health` and the number of the latest write it judged (:class:`.write_health.WriteHealth`)."""
    seq, failing = p.write_health.state()
    code, text = _verdict(p, failing)
    return code, text, seq


def _verdict(p: "Pipeline", failing: str | None) -> tuple[int, str]:
    if p.stalled:
        return 503, "stalled: " + ", ".join(sorted(p.stalled))
    if p.died:
        return 503, "a pipeline stage has died: " + ", ".join(sorted(p.died))
    if p.threads and not p.stages_alive() and not p.stop.is_set():
        return 503, "a pipeline stage has died"
    if p.streak.stuck:
        return 503, p.streak.stuck
    if failing:
        return 503, "writes failing: " + failing
    if p.paused.is_set():
        return 503, "paused: disk full"
    if not p.camera_connected:
        return 503, "camera down: " + p.state_reason
    if p.state == "idle":
        return 200, f"idle: {p.state_reason}"
    return 200, "ok"


def status_document(p: "Pipeline") -> dict[str, Any]:
    m = p.metrics
    ident = p.identity
    return {
        "camera": {"make": ident.make, "model": ident.model, "serial": ident.serial, "connected": p.camera_connected},
        "state": p.state, "state_reason": p.state_reason,
        "last_bracket": p.last_bracket,
        "queues": {name: len(q) for name, q in p.queues.items()},
        "queue_size": p.queues["align"].maxsize, "on_full": p.queues["align"].policy,
        "rates": {"brackets_per_min": round(m.rate_per_min(), 3)},
        "counters": {
            "captured": int(m.total("hdrcap_brackets_captured_total")),
            "merged": int(m.total("hdrcap_brackets_merged_total")),
            "written": int(m.total("hdrcap_brackets_written_total")),
            "dropped": int(m.total("hdrcap_brackets_dropped_total")),
            "discarded": int(m.total("hdrcap_brackets_discarded_total")),
            "camera_errors": int(m.total("hdrcap_camera_errors_total")),
            "camera_reopens": int(m.total("hdrcap_camera_reopens_total")),
        },
        "stages": m.stage_summary(),
        "disk": None if p.disk_state is None else {"free_bytes": p.disk_state.free_bytes,
                                                   "floor_bytes": p.disk_state.floor_bytes,
                                                   "paused": p.paused.is_set()},
        "calibration": {"curve_source": "store" if p.calibration.curve is not None else "recover",
                        "curve_id": p.calibration.curve.id if p.calibration.curve is not None else None,
                        "drift": bool(p.drift.drifting) if p.drift is not None else None,
                        "rms_stops": m.get("hdrcap_calibration_rms_stops") if p.drift is not None else None,
                        "systematic_stops": (m.get("hdrcap_calibration_systematic_stops")
                                             if p.drift is not None else None)},
        "warnings": sorted(p.warnings.values()),
    }
