"""The daemon's watchdog thread: stalled stages, the periodic disk check and the queue gauges.

A stage busy on one bracket for more than ``stall_s`` is flagged (log, metric, ``/healthz`` 503)
until it moves again; every ``retention.check_interval_s`` the disk is checked, and while capture
is paused on a full disk the probe runs every 2 s at most (:mod:`.disk`).
"""

from __future__ import annotations

import logging
import time

from .logs import event

__all__ = ["Watchdog"]

log = logging.getLogger("hdrcap.daemon")


class Watchdog:
    """The watchdog thread's loop of :class:`.pipeline.Pipeline`."""

    def watchdog_loop(self) -> None:
        last_disk = -1e18
        while not self.abandon.is_set():
            now = time.monotonic()
            with self._lock:
                busy = dict(self._busy_since)
            for stage, since in busy.items():
                stalled = since is not None and now - since > self.cfg.stall_s
                self.metrics.set("hdrcap_stage_stalled", 1 if stalled else 0, stage=stage)
                if stalled and stage not in self._stalled:
                    self._stalled.add(stage)
                    self._warn(f"stalled_{stage}", f"stage {stage} stalled for {now - since:.0f} s")
                    event(log, logging.ERROR, "stage_stalled",
                          f"watchdog: stage {stage} busy on one bracket for {now - since:.0f} s", stage=stage)
                elif not stalled and stage in self._stalled:
                    self._stalled.discard(stage)
                    self._warn(f"stalled_{stage}", None)
                    event(log, logging.INFO, "stage_recovered", f"watchdog: stage {stage} is moving again")
            # while paused the probe runs every ≤ 2 s from the moment of the pause on, not one full interval later
            if now - last_disk >= (min(self.cfg.check_interval_s, 2.0) if self.paused.is_set()
                                   else self.cfg.check_interval_s):
                last_disk = now
                try:
                    if self.paused.is_set():
                        self.probe_resume()
                    else:
                        self.check_disk()
                except Exception as exc:  # OSError, CatalogError, …: checked again next time
                    event(log, logging.WARNING, "disk_check_failed", f"{type(exc).__name__}: {exc}")
            for name, q in self.queues.items():
                self.metrics.set("hdrcap_queue_depth", len(q), queue=name)
            self.abandon.wait(0.25)

