"""The daemon's capture stage: the camera loop, frame checks and re-opening a lost camera.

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

Sources (:mod:`.sources`): a camera the capture stage drives, or a watched
folder (``folder://``) whose brackets arrive as grouped.

``--brackets N``: a new bracket starts only while fewer than N are written
or in flight; capture ends once N are *written* (a bracket discarded on the
way is replaced), so exit 0 means N brackets written.
"""

from __future__ import annotations

import logging
import time
from datetime import datetime, timezone

import numpy as np

from ..shutter import true_time_for_nominal
from ..camera import BadFrame, CameraDisconnected, CameraError, CameraTimeout, Frame
from .autobracket import plan_auto_bracket
from .job import Job
from .logs import event
from .readback import readback_mismatch
from ..cameras import open_source
from ..cameras.sources import BracketSource, Interrupted, Taken

__all__ = ["CaptureStage"]

log = logging.getLogger("hdrcap.daemon")
#: Largest exponent of the re-open backoff (2**64 · reopen_backoff_s is far beyond any cap).
_MAX_BACKOFF_EXPONENT = 64


class CaptureStage:
    """The capture thread's part of :class:`.pipeline.Pipeline` (state and bookkeeping live there)."""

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
        cam = self.camera
        mismatch = readback_mismatch(frames, cam.supported_exposures_s(), getattr(cam, "exposure_quantum_s", 0.0)) \
            if cam is not None and cam.commands_exposure else None
        if mismatch:
            raise BadFrame(mismatch)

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

    def _capture_failed(self, exc: Exception, taken: Taken | None, plan: list[float], frames: list[Frame],
                        consecutive: int) -> int:
        """A camera error, or anything else a driver raised: this bracket is lost, the camera is kept
        (or, when lost or failing ``max_consecutive_errors`` times in a row, closed to be re-opened with
        backoff) and capture goes on. Returns the new count of consecutive errors."""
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
        if isinstance(exc, CameraDisconnected) or consecutive >= self.cfg.max_consecutive_errors:
            self._warn("camera", f"camera lost: {text}")
            self._close_camera()
            return 0
        return consecutive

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
            if self.streak.stuck:
                self.state, self.state_reason = "stopped_retrying", self.streak.stuck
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
                consecutive = self._capture_failed(exc, taken, plan, frames, consecutive + 1)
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
