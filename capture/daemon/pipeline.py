"""The daemon's pipeline: capture → align → merge → write, one thread per stage, bounded queues.

Capturing bracket n+1 overlaps aligning, merging and writing bracket n (the
OpenCL kernels and numpy release the GIL). Queues hold at most
``pipeline.queue_size`` brackets each (:mod:`.queues`), so memory is bounded
by about (3·queue_size + 4) brackets whatever the camera's pace; when a queue
is full the stage feeding it logs ``stage_behind`` and either waits
(``on_full = "wait"``: the camera slows to the pipeline's pace) or drops the
oldest waiting bracket (``"drop_oldest"``: counted, and recorded in the
catalog as ``dropped``).

Faults. A camera error discards the bracket in flight — a bracket is never
merged from a partial set of frames — and is counted by kind;
:class:`~capture.camera.CameraDisconnected` (or ``max_consecutive_errors``
errors in a row) closes the camera and re-opens it with exponential backoff
(``reopen_backoff_s`` doubling up to ``reopen_backoff_max_s``, for as long as it
takes: the exponent is capped, so days unplugged cannot overflow it). Any other
exception while taking a bracket is handled like a camera error (kind
``other``; logged with its traceback). Frames are
checked before they count: all frames of a bracket, and of consecutive
brackets, must have one shape, dtype and bit depth (a truncated transfer is a
:class:`~capture.camera.BadFrame`). A watchdog thread flags a stage busy on one
bracket for more than ``stall_s`` (log, metric, ``/healthz`` 503).

A stage thread (or the watchdog) that dies of an unexpected exception is
logged (``stage_died``, with the traceback), capture stops, downstream stages
finish what is queued (each stage closes the queue it feeds however it ends),
and the runner exits 1 so a supervisor restarts the daemon
(:data:`.runner.EXIT_FAILURE`).

Disk. Before each write and every ``retention.check_interval_s`` the
retention policy runs (:mod:`.retention`); if free space stays under the
floor, or a write fails with ENOSPC, the bracket is discarded (its partial
outputs removed; files are written to temporary names and renamed, so none is
ever broken), capture pauses with a warning, and resumes once retention or the
operator has made room and a probe write succeeds.

Stages. Align, merge and preview are :mod:`capture.pipeline`'s stage
functions — the same code as ``hdrcap merge``: :func:`~capture.pipeline.align_frames`,
:func:`~capture.pipeline.resolve_exposures` (``merge.exposure_source``,
``merge.verify_exposures``: frames whose pixels disagree with their metadata
are logged as ``exposure_check`` events), :func:`merge_cl.merge.merge_debevec`
(``merge.weighting``, ``merge.deghost``) and :func:`merge_cl.tonemap.tonemap`
(``preview.operator``). The merge writes into a radiance buffer from a pool
of ``queue_size + 2`` (one being merged, a full write queue, one being
written), returned when the bracket is written or discarded, so the largest
per-bracket array is never reallocated. A response curve recovered from the
first bracket (no stored curve) is solved from every pixel
(:func:`.calibration.recover_curve`; a strided subsample of a shaken bracket
sees other scene points in each frame) and reused.
With ``calibration.flat_field`` / ``output.units = "cd/m2"`` the merged
buffer is multiplied in place by k / V (:class:`.calibration.Corrections`)
before the statistics and the preview, and the EXR carries the same
attributes as ``hdrcap merge --flat-field --units cd/m2``.

Sources (:mod:`.sources`): a camera the capture stage drives, or a watched
folder (``folder://``) whose brackets arrive as grouped.

``--brackets N``: a new bracket starts only while fewer than N are written
or in flight; capture ends once N are *written* (a bracket discarded on the
way is replaced), so exit 0 means N brackets written.

Reporting a written bracket (the stdout line, the log event) happens after its
catalog row is committed and can never undo it: a closed stdout (``| head``)
is logged once and further lines go to /dev/null.

Stop. SIGTERM/SIGINT: capture stops at once (a partly captured bracket is
discarded: ``shutdown``); the later stages finish what is queued for up to
``shutdown_grace_s`` seconds, then discard the rest; the process exits 0
(1 with ``--brackets N`` when fewer than N were written: see :mod:`.runner`).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from merge_cl.merge import CLIPPED_HIGH, merge_debevec, radiance_stats
from merge_cl.registration import refine_registration, warp_coverage, warp_frames
from merge_cl.tonemap import tonemap

from ..bracket import plan_bracket, true_time_for_nominal
from ..camera import BadFrame, CameraDisconnected, CameraError, CameraTimeout, Frame
from ..outputs import BracketPaths, bracket_paths, write_preview
from ..pipeline import align_frames, linear_inverse_response, resolve_exposures
from ..radiance_io import RadianceFileError, atomic_temp, unlink_quietly, write_radiance
from .autobracket import plan_auto_bracket
from .calibration import CurveChoice, DriftMonitor, choose_corrections, recover_measured_curve
from .catalog import Catalog, CatalogError
from .config import DaemonConfig
from .faults import check_write, disk_usage
from .logs import event
from .metrics import Metrics
from .queues import Closed, StageQueue
from .retention import DiskState, Retention
from .schedule import Schedule
from .sources import BracketSource, Interrupted, Taken, open_source

__all__ = ["Pipeline", "Job"]

log = logging.getLogger("hdrcap.daemon")
STAGES = ("capture", "align", "merge", "write")
#: Pixels kept of a radiance map for auto-bracketing (strided subsample).
SUBSAMPLE_PIXELS = 1 << 20
#: Largest exponent of the re-open backoff (2**64 · reopen_backoff_s is far beyond any cap).
_MAX_BACKOFF_EXPONENT = 64


def subsample(a: np.ndarray, max_pixels: int = SUBSAMPLE_PIXELS) -> np.ndarray:
    """A strided copy of ``a`` (H×W[×C]) with at most about ``max_pixels`` pixels."""
    step = max(1, int(np.ceil(np.sqrt(a.shape[0] * a.shape[1] / max_pixels))))
    return np.ascontiguousarray(a[::step, ::step])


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


@dataclass
class Job:
    """One bracket on its way through the stages."""

    n: int
    nominal_s: list[float]
    frames: list[Frame]
    captured_at: datetime
    stage_s: dict[str, float] = field(default_factory=dict)
    offsets: list[tuple[int, int]] | None = None
    confidence: list[float] | None = None
    reference: int = 0
    radiance: np.ndarray | None = None
    clipped: np.ndarray | None = None
    preview: np.ndarray | None = None
    inverse: np.ndarray | None = None
    curve_source: str = ""
    curve_id: int | None = None
    stats: dict[str, float] | None = None
    clipped_share: float | None = None
    consistency_rms: float | None = None
    taken: Taken | None = None
    buffer: np.ndarray | None = None  # from the pipeline's BufferPool (radiance is a view of it)
    times_used: np.ndarray | None = None  # what the merge used (exposure_source = "pixels": from the pixels)
    weighting: str = ""  # the merge's weighting (merge.weighting, or hat_dt when the noise model misfits)
    registration: list | None = None  # 3×3 warps per frame when merge.registration refined the offsets
    exposure_flagged: list[int] | None = None

    @property
    def times_s(self) -> np.ndarray:
        return np.array([f.meta.exposure_s for f in self.frames], dtype=np.float64)


class DiskFull(Exception):
    pass


def _is_enospc(exc: BaseException | None) -> bool:
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


class Pipeline:
    """The running daemon's stages and shared state; built and driven by :mod:`.runner`."""

    def __init__(self, cfg: DaemonConfig, camera: BracketSource, curve: CurveChoice, catalog: Catalog,
                 drift_check: bool) -> None:
        cfg = cfg.resolved()  # absolute output folder: the catalog stores absolute paths
        self.cfg = cfg
        self.camera: BracketSource | None = camera
        self.pool = BufferPool(cfg.queue_size + 2)
        self.identity = camera.identity
        self.supported = camera.supported_exposures_s()
        self.curve = curve
        # Flat field / absolute scale (calibration.flat_field, output.units): looked up once, like the curve.
        self.corrections = choose_corrections(camera.identity, cfg.store_path, cfg.flat_field, cfg.units,
                                              cfg.calib_lens, cfg.calib_aperture, curve)
        self._run_noise = None  # noise model fitted on the first bracket when none is stored
        self._run_weighting: str | None = None  # that bracket's weighting (noise, or hat_dt when the model misfits)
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
        self.queues = {name: StageQueue(name, cfg.queue_size, cfg.on_full) for name in ("align", "merge", "write")}
        self._lock = threading.Lock()
        self._busy_since: dict[str, float | None] = {s: None for s in STAGES}
        self._stalled: set[str] = set()
        self._in_flight = 0
        self._written = 0
        self._n = 0
        self._frame_shape: tuple[tuple[int, ...], str, int] | None = None
        self._recovered: np.ndarray | None = None
        self._recovered_measured: np.ndarray | None = None  # the recovered curve's measured code range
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

    def current_plan(self) -> list[float]:
        """The next bracket's nominal times: auto-bracketed from the last map, else (and whenever the
        auto plan fails or has fewer than two exposures, which cannot be merged) the fixed plan."""
        with self._lock:
            fixed = list(self._plan)
            if self.cfg.bracket_mode != "auto" or self._last_radiance is None:
                return fixed
            rad, inv, clipped = self._last_radiance
            cfg = self.cfg
        try:
            plan = plan_auto_bracket(rad, inv, self.supported, clipped, cfg.auto_max_ev_step, cfg.auto_min_frames,
                                     cfg.auto_max_frames, cfg.min_exposure_s, cfg.max_exposure_s,
                                     true_time_for_nominal)
            why = "" if len(plan) >= 2 else f"it has {len(plan)} exposure(s)"
        except ValueError as exc:
            plan, why = [], str(exc)
        if why:
            if not self._plan_warned:
                self._plan_warned = True
                event(log, logging.WARNING, "auto_plan_fallback",
                      f"auto-bracketing: plan unusable ({why}); using the fixed plan", reason=why)
            return fixed
        self._plan_warned = False
        return plan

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
            self.catalog.add(row)
        except CatalogError as exc:
            event(log, logging.ERROR, "catalog_error", str(exc))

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
        if job is not None and counted_in_flight:
            with self._lock:
                self._in_flight -= 1

    def _finish(self, job: Job, outcome: str) -> None:
        """Return the job's radiance buffer and tell the source how its bracket ended."""
        buf, job.buffer = job.buffer, None
        job.radiance = None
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
            event(log, logging.WARNING, "stage_behind",
                  f"stage {qname} is behind: its queue is full ({q.maxsize}); policy {q.policy}",
                  stage=qname, policy=q.policy)
        if dropped is job:  # abandoned while waiting
            self._discard(job, "shutdown")
        elif dropped is not None:
            self._discard(dropped, "dropped")
        self.metrics.set("hdrcap_queue_depth", len(q), queue=qname)

    # -- camera ------------------------------------------------------------------
    def _validate(self, frames: list[Frame]) -> None:
        # A camera keeps one format; a folder may hold brackets of several cameras: check within the bracket.
        ref = self._frame_shape if self.camera is None or self.camera.commands_exposure else None
        for i, f in enumerate(frames):
            px = f.pixels
            sig = (tuple(px.shape), str(px.dtype), int(f.meta.bit_depth))
            if px.ndim != 3 or px.shape[2] != 3 or px.size == 0:
                raise BadFrame(f"frame {i} of the bracket: pixels {px.shape} are not H×W×3")
            if (px.dtype == np.uint8) != (f.meta.bit_depth == 8):
                raise BadFrame(f"frame {i} of the bracket: {px.dtype} pixels but bit depth {f.meta.bit_depth}")
            if ref is None:
                ref = sig
            elif sig != ref:
                raise BadFrame(f"frame {i} of the bracket: {px.shape[1]}x{px.shape[0]} {px.dtype} "
                               f"{f.meta.bit_depth}-bit, expected {ref[0][1]}x{ref[0][0]} {ref[1]} {ref[2]}-bit "
                               "(truncated or damaged)")
        self._frame_shape = ref

    def _reopen(self, attempt: int) -> BracketSource | None:
        delay = min(self.cfg.reopen_backoff_s * 2.0 ** min(attempt, _MAX_BACKOFF_EXPONENT),
                    self.cfg.reopen_backoff_max_s)
        self.state, self.state_reason = "camera_down", f"re-opening the camera in {delay:.1f} s"
        if self.stop.wait(delay):
            return None
        try:
            cam = open_source(self.cfg.camera_uri)
        except Exception as exc:  # CameraError, or whatever else a driver raises: retried with backoff
            self.metrics.inc("hdrcap_camera_errors_total", kind="open_failed")
            text = str(exc) if isinstance(exc, CameraError) else f"{type(exc).__name__}: {exc}"
            event(log, logging.WARNING, "camera_open_failed", f"cannot re-open the camera (attempt {attempt + 1}): "
                  f"{text}", attempt=attempt + 1, error=text)
            return None
        self.metrics.inc("hdrcap_camera_reopens_total")
        self.metrics.set("hdrcap_camera_connected", 1)
        self.camera_connected = True
        self._warn("camera", None)
        event(log, logging.INFO, "camera_reopened", f"camera re-opened after {attempt + 1} attempt(s)")
        return cam

    def _close_camera(self) -> None:
        cam, self.camera = self.camera, None
        self.camera_connected = False
        self.metrics.set("hdrcap_camera_connected", 0)
        if cam is not None:
            try:
                cam.close()
            except Exception as exc:  # a dead device may fail to close; it is dropped either way
                event(log, logging.DEBUG, "camera_close_failed", str(exc))

    def _source_done(self, taken: Taken | None, outcome: str) -> None:
        """Tell the source how a bracket ended; a failure to do so (a folder's file move) is only logged."""
        if taken is None or self.camera is None:
            return
        try:
            self.camera.done(taken, outcome)
        except Exception as exc:
            event(log, logging.WARNING, "source_done_failed", f"cannot finish the source's files: "
                  f"{type(exc).__name__}: {exc}")

    def capture_loop(self) -> None:
        try:
            self._capture()
        finally:  # however capture ends, align sees the end of its input (and then closes merge's, …)
            self.queues["align"].close()

    def _capture(self) -> None:
        consecutive = 0
        attempts = 0
        last_start: datetime | None = None
        last_start_mono: float | None = None
        while not self.stop.is_set():
            budget = self._budget()
            if budget == "done":
                break
            if budget == "wait":  # N written or in flight: wait for them, replace any that is discarded
                self.state, self.state_reason = "running", "finishing the last brackets"
                self.stop.wait(0.05)
                continue
            if self.paused.is_set():
                self.state, self.state_reason = "paused", "disk full"
                self.stop.wait(0.2)
                continue
            if self.camera is None:
                self.camera = self._reopen(attempts)
                attempts = 0 if self.camera is not None else attempts + 1
                continue
            since = None if last_start_mono is None else time.monotonic() - last_start_mono
            d = self.schedule.decide(datetime.now(timezone.utc), last_start, since)
            if d.wait_s > 0:
                self.state, self.state_reason = "idle", d.reason
                self.stop.wait(min(d.wait_s, 0.5))
                continue
            self.state, self.state_reason = "running", ""
            plan = self.current_plan() if self.camera.commands_exposure else []
            started = datetime.now(timezone.utc)
            t0 = time.monotonic()
            frames: list[Frame] = []
            taken: Taken | None = None
            if self.camera.commands_exposure:
                event(log, logging.DEBUG, "capture_started", f"capturing {len(plan)} frames",
                      nominal_s=[float(t) for t in plan])
            self._busy("capture", True)
            try:
                taken = self.camera.take(plan, self.stop, frames)
                if taken is None:  # a folder with no complete bracket yet
                    self.state, self.state_reason = "idle", "waiting for a complete bracket in the folder"
                    self._busy("capture", False)
                    self.stop.wait(0.25)
                    continue
                plan = taken.nominal_s
                self._validate(frames)
            except Interrupted:
                self._discard(None, "shutdown", "stopped mid-bracket", plan, frames)
                break
            except Exception as exc:
                # A camera error, or anything else a driver raised: this bracket is lost, the camera is kept
                # (or, when lost or failing repeatedly, re-opened with backoff) and capture goes on.
                self._source_done(taken, "failed")
                if isinstance(exc, CameraError):
                    kind = {CameraDisconnected: "disconnected", CameraTimeout: "timeout", BadFrame: "bad_frame"}.get(
                        type(exc), "other")
                    text = str(exc)
                else:
                    kind, text = "other", f"{type(exc).__name__}: {exc}"
                    event(log, logging.ERROR, "capture_failed", f"unexpected error taking a bracket: {text}",
                          exc_info=exc, error=text)
                self.metrics.inc("hdrcap_camera_errors_total", kind=kind)
                self._discard(None, f"camera_{kind}", text, plan, frames)
                consecutive += 1
                if isinstance(exc, CameraDisconnected) or consecutive >= self.cfg.max_consecutive_errors:
                    self._warn("camera", f"camera lost: {text}")
                    self._close_camera()
                    consecutive = 0
                continue
            finally:
                self._busy("capture", False)
            consecutive = 0
            last_start, last_start_mono = started, t0
            dt = time.monotonic() - t0
            self.metrics.observe("capture", dt)
            self.metrics.inc("hdrcap_brackets_captured_total")
            with self._lock:
                self._n += 1
                self._in_flight += 1
                n = self._n
            job = Job(n, list(plan), frames, frames[len(frames) // 2].meta.captured_at, {"capture": dt},
                      taken=taken)
            self._put("capture", "align", job)

    # -- processing stages -------------------------------------------------------
    def _stage_loop(self, stage: str, inq: str, outq: str | None, work) -> None:
        try:
            self._stage(stage, inq, outq, work)
        finally:  # however this stage ends, the next one sees the end of its input
            if outq is not None:
                self.queues[outq].close()

    def _stage(self, stage: str, inq: str, outq: str | None, work) -> None:
        q = self.queues[inq]
        while True:
            try:
                job = q.get()
            except Closed:
                break
            self.metrics.set("hdrcap_queue_depth", len(q), queue=inq)
            if job is None:
                continue
            if self.abandon.is_set():
                self._discard(job, "shutdown", f"not {stage}d before the shutdown grace ran out")
                continue
            t0 = time.monotonic()
            self._busy(stage, True)
            try:
                ok = work(job)
            except Exception as exc:  # one bad bracket must not kill the daemon
                log.debug("stage %s failed", stage, exc_info=True)
                self._discard(job, f"{stage}_failed", f"{type(exc).__name__}: {exc}")
                ok = False
            finally:
                self._busy(stage, False)
            dt = time.monotonic() - t0
            job.stage_s[stage] = dt
            self.metrics.observe(stage, dt)
            if ok and outq is not None:
                self._put(stage, outq, job)

    def align_loop(self) -> None:
        self._stage_loop("align", "align", "merge", self._align)

    def merge_loop(self) -> None:
        self._stage_loop("merge", "merge", "write", self._merge)

    def write_loop(self) -> None:
        self._stage_loop("write", "write", None, self._write)

    def _align(self, job: Job) -> bool:
        alignment, job.offsets, job.reference = align_frames([f.pixels for f in job.frames], job.times_s,
                                                             self.cfg.align, names=self._frame_names(job))
        if alignment is not None:
            job.confidence = [float(c) for c in alignment.confidence]
        return True

    @staticmethod
    def _frame_names(job: Job) -> list[str]:
        """What warnings call the bracket's frames: a watched folder's file names, else the camera's
        frame sequence numbers."""
        paths = getattr(job.taken.token, "paths", None) if job.taken is not None else None
        if paths is not None and len(paths) == len(job.frames):
            return [p.name for p in paths]
        return [f"camera frame {f.meta.sequence}" for f in job.frames]

    @staticmethod
    def _jpeg(job: Job) -> bool:
        """Whether every frame of the bracket was decoded from a JPEG (how a recovered curve samples them)."""
        return all(f.meta.jpeg for f in job.frames)

    def _curve_for(self, job: Job, pixels: list[np.ndarray], times: np.ndarray) -> tuple[np.ndarray, str, bool]:
        """(inverse response, source, recovered from this very bracket)."""
        if pixels[0].dtype != np.uint8:
            return linear_inverse_response(), "linear", False
        if self.curve.inverse is not None:
            job.curve_id = self.curve.curve_id
            return self.curve.inverse, "store", False
        if self._recovered is not None:
            return self._recovered, "recovered", False
        inv, self._recovered_measured = recover_measured_curve(pixels, times, self._jpeg(job), job.offsets)
        self._recovered = inv
        event(log, logging.INFO, "curve_recovered", "response curve recovered from the first bracket")
        return inv, "recovered", True

    def _merge(self, job: Job) -> bool:
        cfg = self.cfg
        pixels = [f.pixels for f in job.frames]
        times = job.times_s
        inv, source, fresh = self._curve_for(job, pixels, times)
        check, times, inv = resolve_exposures(pixels, times, inv, job.offsets, cfg.exposure_source,
                                              cfg.verify_exposures, recalibrate=fresh,
                                              warn=lambda m: event(log, logging.WARNING, "exposure_check", m),
                                              names=self._frame_names(job),
                                              jpeg=self._jpeg(job))
        if fresh and cfg.exposure_source == "pixels":
            self._recovered = inv  # the curve re-solved with the measured times
        if check is not None and check.flagged:
            job.exposure_flagged = list(check.flagged)
            self.metrics.inc("hdrcap_exposure_mismatch_total", len(check.flagged))
        h, w = pixels[0].shape[:2]
        job.buffer = self.pool.acquire(h, w, self.abandon)
        if job.buffer is None:
            self._discard(job, "shutdown", "no radiance buffer before the shutdown grace ran out")
            return False
        offsets, coverage = job.offsets, None
        if cfg.registration != "mtb" and offsets is not None and pixels[0].dtype != np.uint8:
            msg = (f"merge.registration = {cfg.registration!r} needs 8-bit frames: this camera's linear "
                   "frames are merged with the integer MTB offsets")
            if "registration" not in self.warnings:
                event(log, logging.WARNING, "registration", msg)
            self._warn("registration", msg)
        if cfg.registration != "mtb" and offsets is not None and pixels[0].dtype == np.uint8:
            # hand-held: the MTB offsets refined into sub-pixel / rotation / perspective warps, and the
            # frames resampled onto the reference (merge_cl.registration); a fit that fails keeps its offset
            reg = refine_registration(pixels, times, inv, offsets, job.reference, cfg.registration)
            pixels, offsets, coverage = warp_frames(pixels, reg), None, warp_coverage(pixels[0].shape[:2], reg)
            job.registration = [np.round(m, 6).tolist() for m in reg.warps]
        # Noise model: the stored calibration, else fitted on the first bracket and kept for the run --
        # and so is that fit's verdict: a camera whose frames the model does not describe (JPEG
        # processing) is merged with hat × Δt weights for the rest of the run (merge_cl.merge).
        noise = self.curve.noise if self.curve.noise is not None else self._run_noise
        # (the verdict applies to noise weighting only: a reload that asks for hat or hat_dt gets it)
        weighting = self._run_weighting if cfg.weighting == "noise" and self._run_weighting else cfg.weighting
        res = merge_debevec(pixels, times, inv, offsets, weighting=weighting, out=job.buffer,
                            deghost=cfg.deghost, noise=noise, coverage=coverage,
                            measured=self.curve.measured if source == "store" else
                            self._recovered_measured if source == "recovered" else None)
        if noise is None and weighting == "noise":
            self._run_noise = res.noise
            self._run_weighting = res.weighting
            if res.weighting != weighting:
                event(log, logging.WARNING, "noise_model",
                      f"the frames' noise does not follow the sensor model (median misfit {res.noise_misfit:.2f}): "
                      f"merging with {res.weighting} weights for this run")
        job.weighting = res.weighting
        job.times_used = np.asarray(times, dtype=np.float64)
        # Auto-bracketing predicts codes from relative radiance: keep a copy taken before the corrections.
        relative_small = np.array(subsample(res.radiance), copy=True)
        if self.corrections is not None:
            self.corrections.apply(res.radiance)  # in place on the pooled buffer, before stats and preview
        job.radiance, job.clipped, job.inverse, job.curve_source = res.radiance, res.clipped, inv, source
        job.preview = tonemap(res.radiance, cfg.preview_operator)
        job.stats = radiance_stats(res.radiance)
        job.clipped_share = float(np.count_nonzero(res.clipped) / res.clipped.size)
        if self.drift is not None and source in ("store", "recovered"):
            job.consistency_rms = self.drift.check(pixels, times, inv, job.offsets)
            self._warn("calibration_drift", "calibration drift: brackets disagree with the stored curve"
                       if self.drift.drifting else None)
        with self._lock:  # a small copy: the buffer goes back to the pool
            self._last_radiance = (relative_small, inv, subsample(res.clipped))
        self.metrics.inc("hdrcap_brackets_merged_total")
        return True

    # -- writing -------------------------------------------------------------------
    def check_disk(self) -> DiskState:
        state = self.retention.enforce()
        self.disk_state = state
        self.metrics.set("hdrcap_disk_free_bytes", state.free_bytes)
        return state

    def _pause(self, why: str) -> None:
        if not self.paused.is_set():
            self.paused.set()
            self.metrics.set("hdrcap_capture_paused", 1)
            self._warn("disk", f"capture paused: {why}")
            event(log, logging.WARNING, "capture_paused", f"capture paused: {why}", reason=why)

    def probe_resume(self) -> None:
        """While paused: make room, and resume when a probe write succeeds."""
        state = self.check_disk()
        if state.low:
            return
        probe = Path(self.cfg.out_dir) / ".hdrcap-probe"
        try:
            check_write(probe)
            fd, tmp = atomic_temp(probe)
            try:
                os.write(fd, b"\0" * 65536)
                os.fsync(fd)
            finally:
                os.close(fd)
                unlink_quietly(tmp)
        except OSError:
            return
        self.paused.clear()
        self.metrics.set("hdrcap_capture_paused", 0)
        self._warn("disk", None)
        event(log, logging.INFO, "capture_resumed", f"capture resumed ({state.free_bytes / 1e9:.2f} GB free)",
              free_bytes=state.free_bytes)

    def _write_files(self, job: Job, paths: BracketPaths) -> list[Path]:
        written: list[Path] = []
        try:
            meta = {
                "camera": f"{self.identity.make} {self.identity.model} {self.identity.serial}",
                "captured_at": job.captured_at.isoformat(),
                "exposure_times_s": ",".join(repr(float(t)) for t in
                                             (job.times_used if job.times_used is not None else job.times_s)),
                "nominal_exposure_times_s": ",".join(repr(float(f.meta.nominal_exposure_s)) for f in job.frames),
                "curve": job.curve_source + (f":{job.curve_id}" if job.curve_id is not None else ""),
                "weighting": job.weighting,
                "units": "relative radiance (inverse response / exposure time)",
            }
            if job.offsets is not None:
                meta["offsets"] = str(job.offsets)
            if job.registration is not None:
                meta["registration"] = self.cfg.registration
                meta["registration_warps"] = json.dumps(job.registration)
            exr_attributes = None
            if self.corrections is not None:
                extra, exr_attributes = self.corrections.metadata()
                meta.update(extra)
            check_write(paths.radiance)
            write_radiance(paths.radiance, job.radiance, meta, exr_attributes=exr_attributes)
            written.append(paths.radiance)
            check_write(paths.preview)
            write_preview(paths.preview, job.preview, self.cfg.preview_quality)
            written.append(paths.preview)
            if self.cfg.save_frames:
                for i, f in enumerate(job.frames):
                    p = paths.radiance.with_name(f"{paths.radiance.stem}_f{i}.png")
                    check_write(p)
                    fd, tmp = atomic_temp(p)
                    os.close(fd)
                    try:
                        if not cv2.imwrite(tmp, cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR)):
                            raise RadianceFileError(f"{p}: OpenCV could not write the frame")
                        os.replace(tmp, p)
                    except BaseException:
                        unlink_quietly(tmp)
                        raise
                    written.append(p)
        except BaseException:
            for p in written:  # all or nothing per bracket
                unlink_quietly(str(p))
            raise
        return written

    def _write(self, job: Job) -> bool:
        state = self.check_disk()
        if state.low:
            self._pause(f"disk nearly full ({state.free_bytes / 1e9:.2f} GB free, floor "
                        f"{state.floor_bytes / 1e9:.2f} GB) and nothing left to prune")
            self._discard(job, "disk_full", "free space below the retention floor")
            return False
        paths = bracket_paths(self.cfg.out_dir, self.identity.slug(), job.captured_at, self.cfg.fmt)
        try:
            files = self._write_files(job, paths)
        except Exception as exc:
            self.metrics.inc("hdrcap_write_errors_total")
            if _is_enospc(exc):
                self._pause(f"no space left on device writing {paths.radiance.name}")
                self._discard(job, "disk_full", str(exc))
            else:
                self._discard(job, "write_failed", str(exc))
            return False
        stats = job.stats or {}
        frames = [str(p) for p in files[2:]]
        self._record("written", "", job.nominal_s, job.frames, job.captured_at, extra={
            "curve_id": job.curve_id, "curve_source": job.curve_source, "offsets": job.offsets,
            "confidence": job.confidence, "radiance_path": str(paths.radiance), "preview_path": str(paths.preview),
            "frame_paths": frames, "lum_min": stats.get("min"), "lum_p01": stats.get("p01"),
            "lum_p50": stats.get("p50"), "lum_p99": stats.get("p99"), "lum_max": stats.get("max"),
            "clipped_share": job.clipped_share, "consistency_rms": job.consistency_rms,
            "stage_s": {k: round(v, 4) for k, v in job.stage_s.items()},
        })
        with self._lock:
            self._in_flight -= 1
            self._written += 1
            done = self._written
        # The bracket is committed (files renamed into place, catalog row written, counted). Nothing below
        # may undo that: a failure to report it is logged, never turned into a discard.
        try:
            self._report_written(job, paths, done, stats)
        except Exception as exc:
            event(log, logging.WARNING, "report_failed", f"bracket {done} written, but reporting it failed: "
                  f"{type(exc).__name__}: {exc}", error=f"{type(exc).__name__}: {exc}")
        self._finish(job, "written")
        job.frames = []  # release memory early
        job.preview = None
        return True

    def _report_written(self, job: Job, paths: BracketPaths, done: int, stats: dict[str, float]) -> None:
        self.metrics.inc("hdrcap_brackets_written_total")
        self.latest_preview = paths.preview
        self.last_bracket = {
            "n": done, "captured_at": job.captured_at.isoformat(), "radiance": str(paths.radiance),
            "preview": str(paths.preview), "exposures_s": [float(t) for t in job.times_s],
            "nominal_s": job.nominal_s, "offsets": job.offsets, "curve_source": job.curve_source,
            "curve_id": job.curve_id, "luminance": stats, "clipped_share": job.clipped_share,
            "consistency_rms": job.consistency_rms,
        }
        hi = np.count_nonzero(job.clipped & CLIPPED_HIGH) / job.clipped.size if job.clipped is not None else 0.0
        self.say(f"bracket {done}: wrote {paths.radiance} and {paths.preview} "
                 f"(luminance {stats.get('min', 0):.3g}..{stats.get('max', 0):.3g}, clipped "
                 f"{job.clipped_share or 0:.2%} ({hi:.2%} high), offsets {job.offsets or []})")
        event(log, logging.INFO, "bracket_written", f"bracket {done} written: {paths.radiance}",
              radiance=str(paths.radiance), stage_s=json.dumps({k: round(v, 4) for k, v in job.stage_s.items()}))

    def say(self, line: str) -> None:
        """One line on stdout; once stdout is gone (a closed pipe) logged once, and later lines dropped."""
        if not self._stdout_ok:
            return
        try:
            print(line, flush=True)
        except (OSError, ValueError) as exc:  # BrokenPipeError, EIO; ValueError: stdout closed
            self._stdout_ok = False
            _silence_stdout()
            event(log, logging.WARNING, "stdout_unavailable", f"stdout cannot be written ({type(exc).__name__}: "
                  f"{exc}); bracket lines are no longer printed (the log and the catalog still record them)")

    # -- watchdog ------------------------------------------------------------------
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


def _silence_stdout() -> None:
    """Point file descriptor 1 at /dev/null, so that the interpreter's final flush cannot fail either."""
    try:
        fd = sys.stdout.fileno()
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, fd)
        finally:
            os.close(null)
    except (OSError, ValueError, AttributeError):
        pass
