"""V4L2 webcams: the exposure logic against an injected fake ``cv2.VideoCapture`` (no device exists here)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.camera import CameraError
from capture.cameras.v4l2 import V4L2_MANUAL, V4L2Camera


class FakeCapture:
    """A UVC camera behind OpenCV: rounds exposure to multiples of 3 units and keeps 4 stale frames queued."""

    def __init__(self, device, refuse_manual=False):
        self.device, self.props, self.refuse_manual = device, {}, refuse_manual
        self.queue = [0.0] * 4  # exposures (backend units) of buffered frames
        self.exposure = 0.0
        self.released = False

    def isOpened(self):
        return True

    def set(self, prop, value):
        if prop == cv2.CAP_PROP_AUTO_EXPOSURE and self.refuse_manual:
            return False
        if prop == cv2.CAP_PROP_EXPOSURE:
            self.exposure = max(3.0, 3.0 * round(value / 3.0))
        self.props[prop] = value
        return True

    def get(self, prop):
        return self.exposure if prop == cv2.CAP_PROP_EXPOSURE else self.props.get(prop, 0.0)

    def grab(self):
        self.queue.pop(0)
        self.queue.append(self.exposure)
        return True

    def read(self):
        self.grab()
        level = np.uint8(min(255, self.queue[0]))
        return True, np.full((8, 8, 3), level, np.uint8)

    def release(self):
        self.released = True


def test_manual_mode_stale_frames_discarded_and_actual_exposure_read_back():
    fake = {}
    cam = V4L2Camera.from_uri("v4l2:///dev/video0?discard=4", capture_factory=lambda d: fake.setdefault("c", FakeCapture(d)))
    cap = fake["c"]
    assert cap.device == "/dev/video0" and cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == V4L2_MANUAL
    t = cam.set_exposure(1 / 100)
    assert t == pytest.approx(1 / 100)
    assert cap.props[cv2.CAP_PROP_EXPOSURE] == pytest.approx(100.0)  # 1/100 s in 100 µs units
    frame = cam.capture()
    assert frame.pixels[0, 0, 0] == 99  # exposed at the new setting: the stale frames were dropped
    assert frame.meta.property_exposure_s == pytest.approx(99e-4)  # the camera rounded; read back
    assert frame.meta.true_exposure_s is None and frame.meta.exposure_source == "property"
    assert frame.meta.exposure_s == pytest.approx(99e-4)  # what the merge uses
    assert frame.meta.nominal_exposure_s == pytest.approx(1 / 100)
    cam.close()
    assert cap.released


def test_without_discarding_the_frame_is_stale():
    cam = V4L2Camera("/dev/video0", discard=0, capture_factory=FakeCapture)
    cam.set_exposure(1 / 100)
    assert cam.capture().pixels[0, 0, 0] == 0


def test_refused_manual_mode_is_a_camera_error():
    with pytest.raises(CameraError, match="refuses manual exposure"):
        V4L2Camera("/dev/video0", capture_factory=lambda d: FakeCapture(d, refuse_manual=True))
    with pytest.raises(CameraError, match="expected v4l2:///dev/videoN"):
        V4L2Camera.from_uri("v4l2://video0")


def test_an_mjpeg_stream_marks_its_frames_as_jpeg():
    """A webcam streaming MJPEG delivers decoded JPEGs (a recovered curve then samples per exposure pair);
    YUYV or any other coding does not."""
    fake = {}
    cam = V4L2Camera.from_uri("v4l2:///dev/video0", capture_factory=lambda d: fake.setdefault("c", FakeCapture(d)))
    cam.set_exposure(1 / 100)
    assert not cam.capture().meta.jpeg
    fake["c"].props[cv2.CAP_PROP_FOURCC] = float(cv2.VideoWriter_fourcc(*"MJPG"))
    assert cam.capture().meta.jpeg
    fake["c"].props[cv2.CAP_PROP_FOURCC] = float(cv2.VideoWriter_fourcc(*"YUYV"))
    assert not cam.capture().meta.jpeg
