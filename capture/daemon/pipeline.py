"""The daemon's pipeline: capture → align → merge → write, one thread per stage, bounded queues.

Capturing bracket n+1 overlaps aligning, merging and writing bracket n (the
OpenCL kernels and numpy release the GIL). Queues hold at most
``pipeline.queue_size`` brackets each (:mod:`.queues`), so memory is bounded
by about (3·queue_size + 4) brackets whatever the camera's pace; when a queue
is full the stage feeding it logs ``stage_behind`` and either waits
(``on_full = "wait"``: the camera slows to the pipeline's pace) or drops the
oldest waiting bracket (``"drop_oldest"``: counted, and recorded in the
catalog as ``dropped``).

The stages, one module each: capture (:mod:`.capture_stage`: faults, re-open backoff, sources),
align and merge (:mod:`.stages`: the one bracket path), write and disk (:mod:`.disk`), the radiance
buffers (:mod:`.buffers`); the watchdog (:mod:`.watchdog`);
this module wires them: queues, bookkeeping, configuration, threads.

A stage thread (or the watchdog) that dies of an unexpected exception is
logged (``stage_died``, with the traceback), capture stops, downstream stages
finish what is queued (each stage closes the queue it feeds however it ends),
and the runner exits 1 so a supervisor restarts the daemon
(:data:`.runner.EXIT_FAILURE`).

Stop. SIGTERM/SIGINT: capture stops at once (a partly captured bracket is
discarded: ``shutdown``); the later stages finish what is queued for up to
``shutdown_grace_s`` seconds, then discard the rest; the process exits 0
(1 with ``--brackets N`` when fewer than N were written: see :mod:`.runner`).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from calib.camera_calibration import CameraCalibration

from ..bracket import plan_bracket
from ..camera import Frame
from ..pipeline import RunState
from .buffers import BufferPool
from .calibration import DriftMonitor
from .capture_stage import CaptureStage
from .catalog import Catalog, CatalogError
from .config import DaemonConfig
from .disk import DiskStage
from .faults import disk_usage
from .job import Job
from .logs import event
from .metrics import Metrics
from .queues import StageQueue
from .retention import DiskState, Retention
from .schedule import Schedule
from ..cameras.sources import BracketSource
from .stages import SUBSAMPLE_PIXELS, ProcessingStages, subsample
from .streak import FailureStreak
from .watchdog import Watchdog
from .write_health import RowBacklog, WriteHealth, out_of_space

__all__ = ["Pipeline", "Job", "BufferPool", "SUBSAMPLE_PIXELS", "subsample"]

log = logging.getLogger("hdrcap.daemon")
STAGES = ("capture", "align", "merge", "write")


class Pipeline(CaptureStage, ProcessingStages, DiskStage, Watchdog):
    """The running daemon's stages and shared state; built and driven by :mod:`.runner`."""

    def __init__(self, cfg: DaemonConfig, camera: BracketSource, calibration: CameraCalibration, catalog: Catalog,
                 drift_check: bool) -> None:
        cfg = cfg.resolved()  # absolute output folder: the catalog stores absolute paths
        self.cfg = cfg
        self.camera: BracketSource | None = camera
        self.pool = BufferPool(cfg.queue_size + 2)
        self.run = RunState(buffers=self.pool)  # the curve and noise model of the run's first bracket, the buffers
        self.identity = camera.identity
        self.supported = camera.supported_exposures_s()
        # curve, noise model, flat field and absolute scale: looked up once at start (runner)
        self.calibration = calibration
        self.catalog = catalog
        self.metrics = Metrics()
        self.schedule = Schedule(cfg)
        self.drift = DriftMonitor(cfg.drift_threshold_stops, cfg.drift_window, self.metrics) if drift_check else None
        self.retention = Retention(cfg.out_dir, catalog, cfg.max_age_days, cfg.min_free_gb, cfg.min_free_percent,
                                   disk_usage=disk_usage,
                                   on_prune=lambda n: self.metrics.inc("hdrcap_pruned_brackets_total", n),
                                   on_freed=lambda b: self.metrics.inc("hdrcap_pruned_bytes_total", b))
        self.stop = threading.Event()  # stop capturing
        self.abandon = threading.Event()  # stop finishing queued brackets
        self.paused = threading.Event()  # disk full
        self.write_health, self.backlog = WriteHealth(), RowBacklog()  # /healthz; rows a full disk refused
        self.streak = FailureStreak()  # the same failure again and again: stop retrying (.streak)
        self.queues = {name: StageQueue(name, cfg.queue_size, cfg.on_full) for name in ("align", "merge", "write")}
        self._lock = threading.Lock()
        self._busy_since: dict[str, float | None] = {s: None for s in STAGES}
        self._stalled: set[str] = set()
        self._in_flight = 0
        self._written = 0
        self._n = 0
        self._frame_shape: tuple[tuple[int, ...], str, int] | None = None
        self._last_radiance: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._plan = self._fixed_plan(cfg)
        self.warnings: dict[str, str] = {}
        self.last_bracket: dict[str, Any] | None = None
        self.latest_preview: Path | None = None
        self.camera_connected = True
        self.state = "starting"
        self.state_reason = ""
        self.disk_state: DiskState | None = None
        self.threads: list[threading.Thread] = []
        self.died: dict[str, str] = {}  # thread name → the exception that ended it
        self._stdout_ok = True
        self._plan_warned = False
        self.metrics.set("hdrcap_camera_connected", 1)
        self.metrics.set("hdrcap_capture_paused", 0)

    # -- configuration ---------------------------------------------------------
    def _fixed_plan(self, cfg: DaemonConfig) -> list[float]:
        allowed = [s for s in self.supported if cfg.min_exposure_s * 0.99 <= s <= cfg.max_exposure_s * 1.01]
        try:
            plan = plan_bracket(cfg.center_s, cfg.ev_step, cfg.frames, allowed or self.supported)
        except ValueError as exc:
            raise ValueError(f"bracket: cannot plan {cfg.frames} frames {cfg.ev_step:g} stops apart around "
                             f"{cfg.center_s:g} s: {exc}") from None
        if len(plan) < 2:
            raise ValueError(f"bracket: the plan collapsed to {len(plan)} exposure(s) within the camera's limits")
        return plan

    def apply_config(self, cfg: DaemonConfig) -> None:
        """Take over the settings a running pipeline can change (SIGHUP)."""
        cfg = cfg.resolved()
        plan = self._fixed_plan(cfg)
        cfg = self._pin_corrections(cfg)
        with self._lock:
            self.cfg = cfg
            self._plan = plan
            self.schedule = Schedule(cfg)
            for q in self.queues.values():
                q.policy = cfg.on_full
                q.resize(cfg.queue_size)  # a smaller queue drains to its new size before taking more
            self.pool.resize(cfg.queue_size + 2)
            if self.drift is not None:
                self.drift = DriftMonitor(cfg.drift_threshold_stops, cfg.drift_window, self.metrics)
            self.retention.max_age_days = cfg.max_age_days
            self.streak.clear()  # SIGHUP retries what had stopped retrying
            self.warnings.pop("retrying", None)
            self.retention.min_free_gb, self.retention.min_free_percent = cfg.min_free_gb, cfg.min_free_percent

    def _pin_corrections(self, cfg: DaemonConfig) -> DaemonConfig:
        """Keep the start's flat-field / units settings (looked up once, like the curve; a restart applies them)."""
        keys = {"flat_field": "calibration.flat_field", "calib_lens": "calibration.lens",
                "calib_aperture": "calibration.aperture", "units": "output.units"}
        changed = [dotted for name, dotted in keys.items() if getattr(cfg, name) != getattr(self.cfg, name)]
        if self.cfg.units == "cd/m2" and cfg.fmt != ".exr":
            raise ValueError(f"output.format: the running daemon writes cd/m2 (output.units), which needs "
                             f"\"exr\"; restart to change output.units")
        if changed:
            event(log, logging.WARNING, "reload_needs_restart",
                  f"SIGHUP: {', '.join(changed)} changed; the running flat field / units are kept until a restart")
        return replace(cfg, **{name: getattr(self.cfg, name) for name in keys})

    # -- bookkeeping -----------------------------------------------------------
    def _warn(self, key: str, message: str | None) -> None:
        with self._lock:
            if message is None:
                self.warnings.pop(key, None)
            else:
                self.warnings[key] = message

    def _budget(self) -> str:
        """``--brackets N``: "done" once N are written, "wait" while written + in flight reach N
        (one may still be discarded and need replacing), else "go"."""
        n = self.cfg.brackets
        if n is None:
            return "go"
        with self._lock:
            if self._written >= n:
                return "done"
            return "wait" if self._written + self._in_flight >= n else "go"

    def finished(self) -> bool:
        n = self.cfg.brackets
        with self._lock:
            return n is not None and self._written >= n

    def _record(self, status: str, reason: str, nominal: list[float], frames: list[Frame] | None,
                captured_at: datetime, error: str = "", extra: dict[str, Any] | None = None) -> None:
        row: dict[str, Any] = {
            "captured_at": captured_at.astimezone(timezone.utc).isoformat(),
            "camera": f"{self.identity.make} {self.identity.model} {self.identity.serial}",
            "status": status, "reason": reason or None, "nominal_s": [float(t) for t in nominal],
            "true_s": [f.meta.exposure_s for f in frames] if frames else None, "error": error or None,
        }
        row.update(extra or {})
        try:
            if not self.backlog.flush(self.catalog.add):  # earlier rows first
                raise CatalogError(f"{self.catalog.path}: {len(self.backlog)} row(s) held: database or disk is full")
            self.catalog.add(row)
        except CatalogError as exc:
            event(log, logging.ERROR, "catalog_error", str(exc))
            self.backlog.keep(row)  # committed before the next row, or once there is room again (probe_resume)
            self.write_health.failed(str(exc))
            if out_of_space(exc):
                self._pause(f"no space left on device writing the catalog ({len(self.backlog)} row(s) held)")

    def _discard(self, job: Job | None, reason: str, error: str = "", nominal: list[float] | None = None,
                 frames: list[Frame] | None = None, counted_in_flight: bool = True) -> None:
        label = "dropped" if reason == "dropped" else "discarded"
        self.metrics.inc("hdrcap_brackets_dropped_total" if label == "dropped" else "hdrcap_brackets_discarded_total",
                         **({} if label == "dropped" else {"reason": reason}))
        if job is not None:
            nominal, frames = job.nominal_s, job.frames
            when = job.captured_at
            self._finish(job, "shutdown" if reason == "shutdown" else ("dropped" if label == "dropped" else "failed"))
        else:
            when = datetime.now(timezone.utc)
        event(log, logging.WARNING, f"bracket_{label}", f"bracket {label}: {reason}" + (f" ({error})" if error else ""),
              reason=reason, error=error)
        self._record(label, reason, nominal or [], frames, when, error)
        self._warn("retrying", self.streak.failed(reason, error))
        if job is not None and counted_in_flight:
            with self._lock:
                self._in_flight -= 1

    def _finish(self, job: Job, outcome: str) -> None:
        """Return the job's radiance buffer and tell the source how its bracket ended."""
        buf, job.buffer = job.buffer, None
        job.radiance = job.result = None
        self.pool.release(buf)
        taken, job.taken = job.taken, None
        self._source_done(taken, outcome)

    def _busy(self, stage: str, on: bool) -> None:
        with self._lock:
            self._busy_since[stage] = time.monotonic() if on else None

    def busy(self, stage: str) -> bool:
        with self._lock:
            return self._busy_since[stage] is not None

    def _put(self, stage: str, qname: str, job: Job) -> None:
        q = self.queues[qname]
        full, dropped = q.put(job, self.abandon)
        if full:
            self.metrics.inc("hdrcap_queue_full_total", queue=qname)
        change, n = q.episode(full)
        if change == "behind":
            event(log, logging.WARNING, "stage_behind",
                  f"stage {qname} is behind: its queue is full ({q.maxsize}); policy {q.policy}",
                  stage=qname, policy=q.policy)
        elif change == "caught_up":
            event(log, logging.INFO, "stage_caught_up",
                  f"stage {qname} caught up: its queue had been full at {n} bracket(s) in a row",
                  stage=qname, full_puts=n)
        if dropped is job:  # abandoned while waiting
            self._discard(job, "shutdown")
        elif dropped is not None:
            self._discard(dropped, "dropped")
        self.metrics.set("hdrcap_queue_depth", len(q), queue=qname)

    @property
    def stalled(self) -> set[str]:
        return set(self._stalled)

    def start(self) -> None:
        for name, target in (("capture", self.capture_loop), ("align", self.align_loop),
                             ("merge", self.merge_loop), ("write", self.write_loop),
                             ("watchdog", self.watchdog_loop)):
            t = threading.Thread(target=self._guarded, args=(name, target), name=f"hdrcap-{name}", daemon=True)
            t.start()
            self.threads.append(t)

    def _guarded(self, name: str, target) -> None:
        """Run a thread's loop; an exception escaping it is logged, recorded in :attr:`died` and stops capture
        (the runner then exits non-zero so that a supervisor restarts the daemon)."""
        try:
            target()
        except BaseException as exc:
            text = f"{type(exc).__name__}: {exc}"
            with self._lock:
                self.died[name] = text
            self._warn(f"died_{name}", f"stage {name} died: {text}")
            event(log, logging.CRITICAL, "stage_died", f"stage {name} died: {text}; stopping (exit 1)",
                  exc_info=exc, stage=name, error=text)
            self.stop.set()

    def stages_alive(self) -> bool:
        return not self.died and all(t.is_alive() for t in self.threads[:4])
