"""The daemon's align and merge stages, and the loop every processing stage runs.

Stages. The align stage runs :func:`capture.pipeline.align_frames` and, once the run has a curve (the
stored one, or the one recovered from its first bracket), the offsets' check through it
(:func:`capture.pipeline.check_offsets`), so the merge stage, which sets the daemon's pace, does not pay
for it; the merge stage runs the rest
of the one bracket path, :func:`capture.pipeline.process_bracket` — the same code as ``hdrcap
merge`` — on its offsets, with the camera's stored calibration (looked up once at start,
:func:`.calibration.choose_calibration`) and the run's :class:`~capture.pipeline.RunState`: a curve
recovered from the first bracket when none is stored, the noise model fitted on it and that fit's
verdict, and the pool of ``queue_size + 2`` radiance buffers (one being merged, a full write queue,
one being written) the merge writes into, returned when the bracket is written or discarded, so the
largest per-bracket array is never reallocated. ``merge.exposure_source``, ``merge.verify_exposures``
(frames whose pixels disagree with their metadata are logged as ``exposure_check`` events),
``merge.weighting``, ``merge.deghost``, ``merge.registration`` (linear frames keep the integer MTB
offsets, with one ``registration`` warning per run, as ``hdrcap merge`` warns) and
``preview.operator`` are its options. With ``calibration.flat_field`` / ``output.units = "cd/m2"``
the merged buffer is multiplied in place by k / V before the statistics and the preview; the file's
attributes are :meth:`capture.pipeline.BracketResult.attributes`, one schema with ``hdrcap merge``
(docs/file-schema.md).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from merge_cl.merge import radiance_stats

from ..outputs import encode_preview
from ..pipeline import BracketResult, align_frames, check_offsets, process_bracket
from ..pipeline import subsample as _subsample
from .job import Job
from .logs import event
from .queues import Closed

__all__ = ["ProcessingStages", "SUBSAMPLE_PIXELS", "subsample"]

log = logging.getLogger("hdrcap.daemon")
#: Pixels kept of a radiance map for auto-bracketing (strided subsample).
SUBSAMPLE_PIXELS = 1 << 20


def subsample(a: np.ndarray, max_pixels: int = SUBSAMPLE_PIXELS) -> np.ndarray:
    """A strided copy of ``a`` (H×W[×C]) with at most about ``max_pixels`` pixels."""
    return _subsample(a, max_pixels)


class ProcessingStages:
    """The align, merge and write threads' loop and the align and merge work of :class:`.pipeline.Pipeline`."""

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
        job.aligned = align_frames([f.pixels for f in job.frames], job.times_s, self.cfg.align,
                                   names=self._frame_names(job))
        alignment, job.offsets, job.reference = job.aligned
        if alignment is not None:
            job.confidence = [float(c) for c in alignment.confidence]
        inv = self._known_curve()
        if job.offsets is not None and inv is not None and job.frames[0].pixels.dtype == np.uint8:
            job.offsets, _ = check_offsets([f.pixels for f in job.frames], job.times_s, inv, job.offsets,
                                           job.reference)
            job.aligned = (alignment, job.offsets, job.reference)
            job.offsets_checked = True
        return True

    def _known_curve(self) -> np.ndarray | None:
        """The curve the merge stage will merge with, when it is known before the merge: the stored one, else
        the one the run recovered from its first bracket (None until then)."""
        if self.calibration is not None and self.calibration.curve is not None:
            return self.calibration.inverse_response
        return self.run.inverse_response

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

    def _merge(self, job: Job) -> bool:
        """The merge stage: :func:`capture.pipeline.process_bracket` on the align stage's offsets, into a
        pooled buffer, with the run's state; then the statistics, the drift check and the auto-bracketing sample."""
        cfg = self.cfg
        pixels = [f.pixels for f in job.frames]
        h, w = pixels[0].shape[:2]
        job.buffer = self.pool.acquire(h, w, self.abandon)
        if job.buffer is None:
            self._discard(job, "shutdown", "no radiance buffer before the shutdown grace ran out")
            return False
        had_curve, had_noise = self.run.inverse_response is not None, self.run.noise is not None
        res = process_bracket(
            pixels, job.times_s, weighting=cfg.weighting, tonemap_operator=cfg.preview_operator, deghost=cfg.deghost,
            exposure_source=cfg.exposure_source, verify=cfg.verify_exposures,
            registration=cfg.registration if job.offsets is not None else "mtb",
            warn=lambda m: event(log, logging.WARNING, "exposure_check", m), jpeg=self._jpeg(job),
            aligned=job.aligned, offsets_checked=job.offsets_checked, calibration=self.calibration, state=self.run,
            out=job.buffer,
            keep_relative=SUBSAMPLE_PIXELS, names=self._frame_names(job))
        self._note_run_state(res, had_curve, had_noise)
        job.result = res
        job.offsets = res.offsets  # as the radiance check left them
        if res.exposure_check is not None and res.exposure_check.flagged:
            job.exposure_flagged = list(res.exposure_check.flagged)
            self.metrics.inc("hdrcap_exposure_mismatch_total", len(res.exposure_check.flagged))
        if res.curve_source == "store":
            job.curve_id = self.calibration.curve.id
        job.radiance, job.clipped, job.curve_source = res.radiance, res.clipped, res.curve_source
        # the preview's JPEG encoded here, not in the write stage, whose EXR encoding takes more CPU than
        # this stage's work: the two stages run side by side, and the slower one sets the daemon's pace
        job.preview_jpeg = encode_preview(res.preview, ".jpg", cfg.preview_quality)
        job.stats = radiance_stats(res.radiance)
        job.clipped_share = float(np.count_nonzero(res.clipped) / res.clipped.size)
        if self.drift is not None and res.curve_source in ("store", "recovered"):
            job.consistency_rms = self.drift.check(pixels, res.exposure_times_s, res.inverse_response, job.offsets)
            self._warn("calibration_drift", "calibration drift: brackets disagree with the stored curve"
                       if self.drift.drifting else None)
        with self._lock:  # a small copy: the buffer goes back to the pool
            self._last_radiance = (res.relative_subsample, res.inverse_response, subsample(res.clipped))
        self.metrics.inc("hdrcap_brackets_merged_total")
        return True

    def _note_run_state(self, res: BracketResult, had_curve: bool, had_noise: bool) -> None:
        """Log what this bracket settled for the run: a recovered curve, a noise model that misfits, a
        registration that linear frames cannot have (once per run)."""
        if not had_curve and self.run.inverse_response is not None:
            event(log, logging.INFO, "curve_recovered", "response curve recovered from the first bracket")
        if not had_noise and self.run.noise is not None and res.weighting != res.weighting_requested:
            event(log, logging.WARNING, "noise_model",
                  f"the frames' noise does not follow the sensor model (median misfit {res.noise_misfit:.2f}): "
                  f"merging with {res.weighting} weights for this run")
        if res.registration_fallback is not None:
            if "registration" not in self.warnings:
                event(log, logging.WARNING, "registration", f"merge.{res.registration_fallback}")
            self._warn("registration", f"merge.{res.registration_fallback}")
