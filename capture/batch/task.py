"""One bracket of a batch run, as a worker runs it: hash, skip or merge, write atomically.

The output's name is its bracket's key under the run's output folder. Each output records
``input_hash``: a BLAKE2b digest of the frames' bytes, their exposure times and every setting that
changes the map (:meth:`MergeSettings.digest`), in the EXR header (``hdrcap:input_hash``) and in the
run's catalog. A bracket whose output already records the same digest is skipped without decoding
a frame, so a rerun writes nothing, a changed setting re-makes every map, and a task run twice (its
worker killed after the rename, before it reported) writes once. The radiance map and its preview are
encoded under temporary names and renamed into place together (:func:`capture.radiance_io.commit_staged`):
a worker killed mid-write leaves a hidden ``.NAME.*.tmp`` file, never a partial output.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from calib.camera_calibration import CameraCalibration

from .frame_io import is_url, read_location
from .sources import BracketSpec

__all__ = ["MergeSettings", "Outcome", "merge_bracket", "output_paths", "run_bracket"]

#: Bumped when the merge itself changes what it makes of the same frames and settings.
DIGEST_VERSION = "hdrcap-reprocess-1"

#: One merge (or fleet reduction) at a time per worker process: its tasks share the process's one OpenCL queue and kernel
#: objects (:mod:`merge_cl.context`), whose arguments are set per launch. A worker with several threads
#: still reads and hashes brackets concurrently.
OPENCL_LOCK = threading.Lock()


@dataclass(frozen=True)
class MergeSettings:
    """The merge options of ``hdrcap merge`` that a batch run applies to every bracket."""

    inverse_response: np.ndarray | None = None  # 3×256; None: each bracket's own (8-bit) or linear (16-bit)
    measured: np.ndarray | None = None  # the curve's measured code range (calib.curve.ResponseCurve.measured)
    curve_label: str | None = None  # where the curve came from (file, store:PATH#ID), recorded in the output
    noise: dict | None = None  # stored NoiseModel fields (weighting "noise"), else estimated per bracket
    noise_label: str | None = None
    weighting: str = "noise"
    deghost: bool = False
    registration: str = "mtb"
    align: bool = True
    reference: int | None = None
    trust_pixels: bool = False
    float32: bool = False
    fmt: str = ".exr"
    preview: str | None = None  # ".jpg" / ".png" preview beside the map, or None
    camera_id: str | None = None
    #: the stored flat field and absolute scale (a CameraCalibration without curve and noise model), or None
    corrections: CameraCalibration | None = None

    def digest_fields(self) -> dict[str, object]:
        """Every setting as JSON-able values: arrays as their digests, the corrections as their records."""
        d = {f.name: getattr(self, f.name) for f in fields(self)
             if f.name not in ("inverse_response", "measured", "corrections")}
        d["inverse_response_sha"] = (None if self.inverse_response is None else hashlib.blake2b(
            np.ascontiguousarray(self.inverse_response, dtype=np.float64).tobytes(), digest_size=16).hexdigest())
        d["measured"] = None if self.measured is None else np.asarray(self.measured).tolist()
        cal = self.corrections
        d["corrections"] = None if cal is None else {
            name: None if rec is None else {"store": str(cal.store_path), "id": rec.id, "settings": rec.settings,
                                            "created_at": str(rec.created_at), "value": _value_digest(rec.value)}
            for name, rec in (("flat_field", cal.flat_field), ("absolute", cal.absolute))}
        return d

    def digest(self, spec: BracketSpec, blobs: Sequence[bytes] | None = None) -> str:
        """Digest of the bracket's frames (their bytes: ``blobs`` when already read), its exposure times
        and these settings."""
        h = hashlib.blake2b(digest_size=20)
        h.update(json.dumps([DIGEST_VERSION, self.digest_fields(), spec.times_s], sort_keys=True).encode())
        for p, data in zip(spec.frames, blobs if blobs is not None else map(read_location, spec.frames)):
            h.update(data)
            h.update(b"\0")
        return h.hexdigest()


def _value_digest(value: object) -> str:
    """Digest of a stored record's value (a VignettingModel, an AbsoluteScale): every field, arrays by bytes."""
    h = hashlib.blake2b(digest_size=16)
    for f in fields(value):
        v = getattr(value, f.name)
        h.update(f.name.encode() + b"=")
        h.update(np.ascontiguousarray(v).tobytes() if isinstance(v, np.ndarray) else repr(v).encode())
    return h.hexdigest()


@dataclass
class Outcome:
    """What became of one bracket: ``written`` | ``skipped`` (its output matched) | ``failed`` (``reason``)."""

    key: str
    status: str
    reason: str | None = None
    input_hash: str | None = None
    output: str | None = None
    seconds: float = 0.0
    worker: str = field(default_factory=lambda: f"pid {os.getpid()}")


def output_paths(out_dir: Path, spec: BracketSpec, settings: MergeSettings) -> tuple[Path, Path | None]:
    base = out_dir / spec.key
    return base.with_name(base.name + settings.fmt), (
        None if settings.preview is None else base.with_name(base.name + settings.preview))


def recorded_hash(path: Path) -> str | None:
    """The ``input_hash`` an EXR output records (header only), or None."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            value = f.header().get("hdrcap:input_hash")
    except Exception:  # unreadable: re-made
        return None
    return None if value is None else str(value)


def merge_bracket(frames, times: np.ndarray, settings: MergeSettings, warn):
    """The one bracket path (:func:`capture.pipeline.process_bracket`) with ``hdrcap merge``'s options."""
    from merge_cl.noise import NoiseModel

    from ..pipeline import process_bracket

    return process_bracket(
        [f.pixels for f in frames], times,
        inverse_response=settings.inverse_response,
        align=settings.align,
        reference=settings.reference,
        weighting=settings.weighting,
        preview=settings.preview is not None,
        deghost=settings.deghost,
        exposure_source="pixels" if settings.trust_pixels else "metadata",
        verify=True,
        noise=None if settings.noise is None else NoiseModel(**settings.noise),
        registration=settings.registration,
        warn=warn,
        jpeg=all(f.jpeg for f in frames),
        calibration=settings.corrections,
        measured=settings.measured,
        names=[f.path.name for f in frames],
    )


def _metadata(spec: BracketSpec, frames, result, settings: MergeSettings, digest: str,
              ) -> tuple[dict[str, str], dict[str, object] | None]:
    """The file schema's attributes (:meth:`capture.pipeline.BracketResult.attributes`, the same as
    ``hdrcap merge`` writes) plus ``input_hash``, which a rerun compares to skip the bracket."""
    first = frames[0]
    camera = (spec.camera or " ".join(x for x in (first.make, first.model, first.serial) if x)
              or settings.camera_id or "unknown")
    meta, standard = result.attributes(camera, settings.curve_label, frames=[f.path.name for f in frames],
                                       captured_at=spec.captured_at or None)
    if settings.noise_label is not None:
        meta["noise_model"] = settings.noise_label
    meta["input_hash"] = digest
    return meta, standard


def _name_path(location: str) -> str:
    """What names a frame (its file name, its kind for RAW): a URL's path part, else the path itself."""
    return location.rsplit("::", 1)[-1].split("://", 1)[-1] if is_url(location) else location


def read_blobs(spec: BracketSpec) -> list[bytes]:
    """The bytes of every frame of the bracket (:func:`.frame_io.read_location`), its frame count checked
    first; FrameReadError naming the frame that cannot be read."""
    from ..frames import check_frame_count

    check_frame_count(spec.frames)
    return [read_location(p) for p in spec.frames]


def _frames_and_times(spec: BracketSpec, blobs: Sequence[bytes] | None = None):
    """The bracket's decoded frames (from ``blobs`` when already read) and exposure times (the spec's, else EXIF)."""
    from ..frames import check_times, read_bracket_files

    frames = read_bracket_files([_name_path(p) for p in spec.frames],
                                blobs=blobs if blobs is not None else read_blobs(spec), labels=list(spec.frames))
    names = [f.path.name for f in frames]
    if spec.times_s is not None:
        raw = list(spec.times_s)
    else:
        missing = [f.path.name for f in frames if f.exif_exposure_s is None]
        if missing:
            raise ValueError(f"{missing[0]}: no EXIF ExposureTime (give times= in a bracket list)")
        raw = [float(f.exif_exposure_s) for f in frames]
    return frames, check_times(raw, names, source="catalog" if spec.times_s is not None else "EXIF")


def run_bracket(spec: BracketSpec, settings: MergeSettings, out_dir: str, previous_hash: str | None = None) -> Outcome:
    """Process one bracket (the batch run's task). Never raises for a bad bracket: its Outcome says why.

    ``previous_hash`` is what the run catalog recorded for this output (formats without header
    attributes are matched by it)."""
    from ..frames import FrameReadError
    from ..radiance_io import RadianceFileError

    t0 = time.perf_counter()
    out, preview = output_paths(Path(out_dir), spec, settings)

    def done(status: str, reason: str | None = None, digest: str | None = None) -> Outcome:
        return Outcome(spec.key, status, reason, digest, str(out), time.perf_counter() - t0)

    if spec.error:
        return done("failed", spec.error)
    try:
        blobs = read_blobs(spec)
    except FrameReadError as exc:
        return done("failed", " ".join(str(exc).split()))
    digest = settings.digest(spec, blobs)
    if out.is_file() and (preview is None or preview.is_file()):
        recorded = recorded_hash(out) if settings.fmt == ".exr" else previous_hash
        if recorded == digest:
            return done("skipped", None, digest)
    try:
        frames, times = _frames_and_times(spec, blobs)
        del blobs
        if settings.corrections is not None:  # before the merge: a flat field of another frame size
            h, w = frames[0].pixels.shape[:2]
            settings.corrections.check_size(w, h)
        warnings: list[str] = []
        with OPENCL_LOCK:
            result = merge_bracket(frames, times, settings, warnings.append)
    except (FrameReadError, ValueError) as exc:
        return done("failed", " ".join(str(exc).split()), digest)
    try:
        _write(out, preview, result, *_metadata(spec, frames, result, settings, digest), settings)
    except (RadianceFileError, OSError) as exc:
        return done("failed", " ".join(str(exc).split()), digest)
    return done("written", None, digest)


def _write(out: Path, preview: Path | None, result, meta: dict[str, str], standard: dict[str, object] | None,
           settings: MergeSettings) -> None:
    from ..outputs import stage_preview
    from ..radiance_io import commit_staged, discard_staged, stage_radiance

    out.parent.mkdir(parents=True, exist_ok=True)
    for p in (out, preview):  # what an attempt killed mid-write left (atomic_temp's names)
        if p is not None:
            for stale in p.parent.glob(f".{glob.escape(p.stem)}.*.tmp{glob.escape(p.suffix)}"):
                stale.unlink(missing_ok=True)
    staged: list[tuple[str, Path]] = []
    try:
        staged.append((stage_radiance(out, result.radiance, meta, float32=settings.float32,
                                      exr_attributes=standard), out))
        if preview is not None and result.preview is not None:
            staged.append((stage_preview(preview, result.preview), preview))
    except BaseException:
        discard_staged(staged)
        raise
    commit_staged(staged)
