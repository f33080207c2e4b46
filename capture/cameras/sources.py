"""Where the daemon's brackets come from: a camera it drives, or a folder it watches.

A *source* hands the capture stage one complete bracket at a time
(:meth:`take`), and hears how it ended (:meth:`done`). Two kinds:

* :class:`CameraSource` — any :class:`~capture.camera.Camera` (``sim://``,
  ``ptpip://``, ``ptp-usb://``, ``v4l2://``): the daemon commands each
  planned exposure and captures it (``commands_exposure = True``).
* :class:`FolderBracketSource` — ``folder:///PATH?…``
  (:class:`capture.cameras.folder.FolderSource`): tethering software chose the
  exposures; brackets come as the files are grouped (EXIF capture time and
  exposure sequence), ``bracket.*`` settings do not apply. Frames carry the
  EXIF exposure time as their nominal time (no true time is known; set
  ``merge.exposure_source = "pixels"`` to merge with times measured from the
  pixels). A bracket's files are moved to ``PATH/processed/`` (``move=1``) or
  kept (``move=0``) once it is written, dropped, or failed (a failed bracket
  is not retried forever); one discarded at shutdown is released and merged by
  the next run. An unreadable file fails its bracket (``camera_bad_frame``); a
  folder that disappears is a lost camera (re-opened with backoff).

:func:`capture.cameras.open_source` dispatches on the scheme: a folder is not a
camera one can set an exposure on, so it does not pretend to satisfy the
:class:`~capture.camera.Camera` protocol.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Protocol

import numpy as np

from ..shutter import nominal_shutter_speeds
from ..camera import BadFrame, Camera, CameraDisconnected, CameraError, CameraIdentity, Frame, FrameMeta
from ..frames import FrameReadError, read_bracket_files

__all__ = ["Taken", "BracketSource", "CameraSource", "FolderBracketSource", "Interrupted"]


@dataclass
class Taken:
    """One complete bracket from a source; ``token`` is the source's own handle for :meth:`BracketSource.done`."""

    nominal_s: list[float]
    frames: list[Frame]
    token: object | None = None


class Interrupted(Exception):
    """``stop`` was set while a bracket was being taken (the frames so far are in the caller's list)."""


class BracketSource(Protocol):
    uri: str
    identity: CameraIdentity
    commands_exposure: bool

    def supported_exposures_s(self) -> list[float]: ...

    def take(self, plan: list[float], stop: threading.Event, frames: list[Frame]) -> Taken | None:
        """A bracket (frames also appended to ``frames`` as they arrive), or None when none is ready yet."""
        ...

    def done(self, taken: Taken, outcome: str) -> None:
        """``outcome``: ``written``, ``dropped``, ``failed`` or ``shutdown``."""
        ...

    def close(self) -> None: ...


class CameraSource:
    """Drives a camera through the planned exposures."""

    commands_exposure = True

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self.uri = camera.uri
        self.identity = camera.identity

    def supported_exposures_s(self) -> list[float]:
        return self.camera.supported_exposures_s()

    @property
    def exposure_quantum_s(self) -> float:
        """The device unit of the camera's exposure property (the rounding it may add), 0 where none."""
        return float(getattr(self.camera, "exposure_quantum_s", 0.0))

    def take(self, plan: list[float], stop: threading.Event, frames: list[Frame]) -> Taken:
        for t in plan:
            if stop.is_set():
                raise Interrupted
            self.camera.set_exposure(float(t))
            frames.append(self.camera.capture())
        return Taken(list(plan), list(frames))

    def done(self, taken: Taken, outcome: str) -> None:
        return None

    def close(self) -> None:
        self.camera.close()


class FolderBracketSource:
    """Brackets from a watched folder (see the module docstring)."""

    commands_exposure = False

    def __init__(self, uri: str) -> None:
        from .folder import FolderSource

        try:
            self.folder = FolderSource.from_uri(uri)
        except FrameReadError as exc:
            raise CameraError(f"cannot open {uri!r}: {exc}") from None
        self.uri = uri
        self.identity = CameraIdentity(*self.folder.names)
        self._seq = 0

    def supported_exposures_s(self) -> list[float]:
        return nominal_shutter_speeds(1 / 8000, 30.0)

    def take(self, plan: list[float], stop: threading.Event, frames: list[Frame]) -> Taken | None:
        from .folder import capture_time

        try:
            groups = self.folder.brackets()
        except OSError as exc:
            raise CameraDisconnected(f"{self.folder.folder}: cannot scan the folder: {exc.strerror or exc}") from None
        if not groups:
            return None
        g = groups[0]
        self.folder.claim(g)
        if g.error:  # a file the folder gave up on (e.g. a JPEG that never finished): reported with its reason
            self.folder.processed(g)
            raise BadFrame(g.error)
        try:
            files = read_bracket_files(g.paths)
            when = datetime.fromtimestamp(capture_time(g.paths[len(g.paths) // 2]), timezone.utc)
        except (FrameReadError, OSError) as exc:
            self.folder.processed(g)  # moved aside (or remembered): never retried in a loop
            raise BadFrame(f"folder bracket {', '.join(p.name for p in g.paths)}: {exc}") from None
        for f, t in zip(files, g.times_s):
            depth = 8 if f.pixels.dtype == np.uint8 else 16
            # the file's own metadata time, as nominal (nothing was commanded) and as the frame's report
            meta = FrameMeta(self.identity, float(t), float(t), f.iso, f.f_number, when, self._seq, depth,
                             jpeg=f.jpeg)
            self._seq += 1
            frames.append(Frame(f.pixels, meta))
        return Taken([float(t) for t in g.times_s], list(frames), g)

    def done(self, taken: Taken, outcome: str) -> None:
        g = taken.token
        if g is None:
            return
        if outcome == "shutdown":
            self.folder.release(g)  # type: ignore[arg-type]
        else:
            self.folder.processed(g)  # type: ignore[arg-type]

    def close(self) -> None:
        return None
