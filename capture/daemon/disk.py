"""The daemon's write stage and disk: writing a bracket's files, pausing on a full disk, probing to resume.

Disk. Before each write and every ``retention.check_interval_s`` the
retention policy runs (:mod:`.retention`); if free space stays under the
floor, or a write fails with ENOSPC, the bracket is discarded (its partial
outputs removed; files are written to temporary names and renamed, so none is
ever broken), capture pauses with a warning, and resumes once retention or the
operator has made room and a probe write succeeds.

Reporting a written bracket (the stdout line, the log event) happens after its
catalog row is committed and can never undo it: a closed stdout (``| head``)
is logged once and further lines go to /dev/null.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from merge_cl.merge import CLIPPED_HIGH

from ..outputs import BracketPaths, bracket_paths, stage_encoded
from ..radiance_io import (RadianceFileError, atomic_temp, stage_radiance, unlink_quietly,
                           write_staged_together)
from .faults import check_write
from .job import Job
from .logs import event
from .retention import DiskState
from .write_health import out_of_space, room_for

__all__ = ["DiskStage", "DiskFull"]

log = logging.getLogger("hdrcap.daemon")


class DiskFull(Exception):
    pass


_is_enospc = out_of_space  # errno, OpenEXR's message, SQLITE_FULL (.write_health)


class DiskStage:
    """The write thread's work and the disk checks of :class:`.pipeline.Pipeline`."""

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
        if not self.backlog.flush(self.catalog.add):  # the held catalog rows go in before new brackets
            return
        self.write_health.ok()
        self.paused.clear()
        self.metrics.set("hdrcap_capture_paused", 0)
        self._warn("disk", None)
        event(log, logging.INFO, "capture_resumed", f"capture resumed ({state.free_bytes / 1e9:.2f} GB free)",
              free_bytes=state.free_bytes)

    def _write_files(self, job: Job, paths: BracketPaths) -> list[Path]:
        written: list[Path] = []
        try:
            meta, exr_attributes = job.result.attributes(
                f"{self.identity.make} {self.identity.model} {self.identity.serial}",
                captured_at=job.captured_at.isoformat(),
                exposure_times_nominal_s=[f.meta.nominal_exposure_s for f in job.frames],
                exposure_times_metadata_source=[f.meta.exposure_source for f in job.frames])
            check_write(paths.radiance)
            check_write(paths.preview)
            # the preview's JPEG was encoded by the merge stage (.stages): its bytes are written while the
            # radiance map is encoded; both renamed into place together
            written += write_staged_together([
                (paths.radiance, lambda: stage_radiance(paths.radiance, job.radiance, meta,
                                                        exr_attributes=exr_attributes,
                                                        compression=self.cfg.exr_compression)),
                (paths.preview, lambda: stage_encoded(paths.preview, job.preview_jpeg)),
            ])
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
        paths = None
        try:  # the dated folder too: its mkdir fails on a full or read-only disk like any write
            paths = bracket_paths(self.cfg.out_dir, self.identity.slug(), job.captured_at, self.cfg.fmt)
            files = self._write_files(job, paths)
        except Exception as exc:
            self.metrics.inc("hdrcap_write_errors_total")
            self.write_health.failed(str(exc))
            if _is_enospc(exc):
                self.retention.need_room(room_for(job.radiance, *(f.pixels for f in job.frames
                                                                              if self.cfg.save_frames)))
                self._pause(f"no space left on device writing {paths.radiance.name if paths else self.cfg.out_dir}")
                self._discard(job, "disk_full", str(exc))
            else:
                self._discard(job, "write_failed", str(exc))
            return False
        self.write_health.ok()
        self.streak.succeeded()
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
        job.preview_jpeg = None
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
