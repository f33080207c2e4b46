"""``v4l2:///dev/videoN``: UVC webcams through OpenCV's V4L2 backend (``cv2.VideoCapture``).

Manual exposure: ``CAP_PROP_AUTO_EXPOSURE`` := 1 (V4L2_EXPOSURE_MANUAL, passed
through by OpenCV's V4L2 backend), then ``CAP_PROP_EXPOSURE`` in the backend's
unit, V4L2 ``exposure_absolute`` = 100 µs (``units_s=0.0001``; the research
notes' units table, C.3).  After each change the driver's queued buffers still
hold frames exposed the old way, so ``discard`` frames (default 4, the usual
V4L2 queue depth) are grabbed and dropped; the control is then read back
(OpenCV's ``CAP_PROP_EXPOSURE`` get: VIDIOC_G_CTRL of
``V4L2_CID_EXPOSURE_ABSOLUTE``, ``exposure_time_absolute``) and is the frame's
``property_exposure_s`` — the time the merge uses, as UVC cameras round or
ignore requests; a V4L2 frame carries no EXIF. The control is a whole number
of ``units``: :attr:`V4L2Camera.exposure_quantum_s` is the rounding that
allows (:mod:`capture.daemon.readback`).  The supported speeds are the marked third stops between ``min``
and ``max`` seconds (URI options; OpenCV does not expose the control's range).

URI: ``v4l2:///dev/video0?min=0.0001&max=0.5&discard=4&units=0.0001&width=&height=``.
"""

from __future__ import annotations

import math
from datetime import datetime, timezone
from typing import Any, Callable
from urllib.parse import urlsplit

import cv2
import numpy as np

from capture.shutter import nominal_shutter_speeds, snap_to_supported
from capture.camera import CameraBase, CameraError, CameraIdentity, Frame, FrameMeta

__all__ = ["V4L2Camera", "V4L2_MANUAL", "list_video_devices"]

V4L2_MANUAL = 1


def list_video_devices(dev_root: str = "/dev") -> list[str]:
    from pathlib import Path

    return sorted(str(p) for p in Path(dev_root).glob("video*") if p.name[5:].isdigit())


class V4L2Camera(CameraBase):
    """A webcam; ``capture_factory`` builds the VideoCapture (tests inject a fake)."""

    def __init__(self, device: str, min_s: float = 1e-4, max_s: float = 0.5, discard: int = 4,
                 units_s: float = 1e-4, width: int | None = None, height: int | None = None,
                 capture_factory: Callable[..., Any] | None = None, uri: str | None = None) -> None:
        self.uri = uri or f"v4l2://{device}"
        factory = capture_factory or (lambda d: cv2.VideoCapture(d, cv2.CAP_V4L2))
        self.cap = factory(device)
        if not self.cap.isOpened():
            raise CameraError(f"{self.uri}: cannot open {device} (no such device, or it is in use)")
        if width:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if not self.cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_MANUAL):
            raise CameraError(f"{self.uri}: the camera refuses manual exposure mode")
        self.units_s, self.discard = float(units_s), int(discard)
        self.exposure_quantum_s = self.units_s
        self._supported = nominal_shutter_speeds(max(min_s, 1 / 8000), min(max_s, 30.0))
        if not self._supported:
            raise CameraError(f"{self.uri}: no marked shutter speed between {min_s} and {max_s} s")
        self.identity = CameraIdentity("UVC", device.rsplit("/", 1)[-1], "unknown")
        self._nominal = snap_to_supported(1 / 60, self._supported)
        self._actual: float | None = None
        self._sequence = 0
        self._closed = False

    @classmethod
    def from_uri(cls, uri: str, capture_factory: Callable[..., Any] | None = None) -> "V4L2Camera":
        from capture.cameras.uri import parse_options

        parts = urlsplit(uri)
        if not parts.path.startswith("/dev/"):
            raise CameraError(f"camera URI {uri!r}: expected v4l2:///dev/videoN")
        o = parse_options(parts.query, uri, {"min": float, "max": float, "discard": int, "units": float,
                                             "width": int, "height": int})
        return cls(parts.path, o.get("min", 1e-4), o.get("max", 0.5), o.get("discard", 4), o.get("units", 1e-4),
                   o.get("width"), o.get("height"), capture_factory, uri)

    def supported_exposures_s(self) -> list[float]:
        return list(self._supported)

    def set_exposure(self, nominal_s: float) -> float:
        self._check_open()
        t = snap_to_supported(float(nominal_s), self._supported)
        value = t / self.units_s
        if not self.cap.set(cv2.CAP_PROP_EXPOSURE, value):
            raise CameraError(f"{self.uri}: the camera refused exposure {value:g} (backend units)")
        for _ in range(self.discard):  # frames already queued were exposed at the old setting
            self.cap.grab()
        back = float(self.cap.get(cv2.CAP_PROP_EXPOSURE))
        self._actual = back * self.units_s if math.isfinite(back) and back > 0 else None
        self._nominal = t
        return t

    def capture(self) -> Frame:
        self._check_open()
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            raise CameraError(f"{self.uri}: no frame from the camera")
        rgb = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        seq = self._sequence
        self._sequence += 1
        mjpeg = int(self.cap.get(cv2.CAP_PROP_FOURCC)) == cv2.VideoWriter_fourcc(*"MJPG")  # the stream's coding
        meta = FrameMeta(self.identity, self._nominal, None, None, None, datetime.now(timezone.utc), seq, 8,
                         jpeg=mjpeg, property_exposure_s=self._actual)
        return Frame(rgb, meta)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.cap.release()

    def _check_open(self) -> None:
        if self._closed:
            raise CameraError(f"camera {self.uri!r} is closed")
