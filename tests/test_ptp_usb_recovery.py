"""PTP over USB: libusb read semantics (ZLPs, open-ended data phases) and recovery from a data phase broken half-way."""

from __future__ import annotations

from dataclasses import replace

import pytest

from capture.ptp import codes as C
from capture.ptp import open_ptp_usb
from capture.ptp.errors import PTPProtocolError
from capture.ptp.session import PTPSession, Response
from capture.ptp.sim_device import FakeUSBDevice, SimResponder
from capture.ptp.usb import USBTransport

BIG = 20 * 1024 * 1024  # a RAW-sized object: more than the 16 × 512 KiB the old re-claim drain could drop


class BigObjects(SimResponder):
    """A body whose pictures are ``BIG`` bytes (the JPEG plus trailing data) and whose ObjectInfo CompressedSize
    is ``understate`` bytes short of that; it offers no GetPartialObject, so downloads are one GetObject."""

    def __init__(self, understate: int, **kw) -> None:
        super().__init__(**kw)
        self.understate = understate

    def _shoot(self, nominal_s: float, iso: float) -> list[int]:
        handles = super()._shoot(nominal_s, iso)
        for h in handles:
            info, blob = self.objects[h]
            big = blob + bytes(BIG - len(blob))
            self.objects[h] = (replace(info, compressed_size=len(big) - self.understate), big)
        return handles

    def device_info(self):
        info = super().device_info()
        return replace(info, operations=tuple(op for op in info.operations if op != C.OC_GetPartialObject))


def _queued(dev: FakeUSBDevice) -> int:
    return sum(len(b) for b in dev.in_q if b)


def test_fake_usb_reads_follow_libusb_zlp_semantics():
    dev = FakeUSBDevice(SimResponder(), packet=16)
    dev.in_q = [b"x" * 32, b""]  # a 2-packet transfer and the ZLP that ends it
    assert len(dev.read(dev.EP_IN, 64)) == 32 and dev.in_q == []  # the short read consumed its ZLP
    dev.in_q = [b"x" * 32, b""]
    assert len(dev.read(dev.EP_IN, 32)) == 32  # filled its buffer: the ZLP is still to come …
    assert len(dev.read(dev.EP_IN, 64)) == 0 and dev.in_q == []  # … as a read of its own


def test_open_ended_data_phase_of_whole_packets_keeps_its_response():
    # 16-byte packets: ExposureTime's value container (12-byte header + u32) is exactly one packet, then a ZLP
    dev = FakeUSBDevice(SimResponder(), packet=16, unknown_length=True)
    s = PTPSession(USBTransport(dev, timeout_ms=300))
    s.open()
    assert s.get_prop_value(C.DPC_ExposureTime, C.DT_UINT32) == dev.r.exposure
    assert s.get_prop_value(C.DPC_ExposureTime, C.DT_UINT32) == dev.r.exposure  # nothing was left behind
    s.close()


def test_open_ended_data_phases_carry_a_whole_capture():
    resp = SimResponder()
    cam = open_ptp_usb("ptp-usb://?timeout=0.5", devices=[FakeUSBDevice(resp, packet=16, unknown_length=True)])
    try:
        cam.set_exposure(1 / 125)
        assert cam.capture().pixels.shape == (120, 160, 3)
        assert cam.recoveries == 0
    finally:
        cam.close()


def test_object_info_a_little_short_is_downloaded_whole():
    # ObjectInfo 16 bytes short of a 20 MB object: the container's own length decides (as libgphoto2)
    resp = BigObjects(understate=16)
    dev = FakeUSBDevice(resp)
    cam = open_ptp_usb("ptp-usb://?timeout=0.5", devices=[dev])
    try:
        cam.set_exposure(1 / 60)
        frame = cam.capture()
        assert frame.pixels.shape == (120, 160, 3)
        assert cam.recoveries == 0 and dev.cancelled == [] and _queued(dev) == 0
    finally:
        cam.close()


def test_data_phase_broken_half_way_is_cancelled_and_the_pipe_drained():
    # ObjectInfo says 4 MiB, the container 20 MB: refused after its first read, far beyond the size's slack
    resp = BigObjects(understate=BIG - (4 << 20))
    dev = FakeUSBDevice(resp)
    cam = open_ptp_usb("ptp-usb://?timeout=0.5", devices=[dev])
    try:
        cam.set_exposure(1 / 60)
        with pytest.raises(PTPProtocolError, match="exceeds"):
            cam.capture()  # fails, reconnects, fails again: a clear error
        assert len(dev.cancelled) == 2 and cam.recoveries == 1  # Cancel Request (0x64) after each failure
        assert dev.halts_cleared >= 2  # the stall Get Device Status named was cleared
        assert _queued(dev) == 0 and dev.class_resets == 0  # drained: no reset needed
        assert C.OC_CloseSession in resp.ops  # the cancelled pipe was clean enough for CloseSession
        resp.understate = 0  # the same session goes on working …
        assert cam.capture().pixels.shape == (120, 160, 3)
    finally:
        cam.close()
    cam2 = open_ptp_usb("ptp-usb://?timeout=0.5", devices=[dev])  # … and so does a fresh one
    try:
        assert cam2.capture().pixels.shape == (120, 160, 3)
    finally:
        cam2.close()


def test_camera_without_cancel_gets_a_device_reset_request():
    resp = BigObjects(understate=BIG - (4 << 20))
    dev = FakeUSBDevice(resp, class_cancel=False)
    cam = open_ptp_usb("ptp-usb://?timeout=0.5", devices=[dev])
    try:
        cam.set_exposure(1 / 60)
        with pytest.raises(PTPProtocolError, match="exceeds"):
            cam.capture()
        assert dev.cancelled == [] and dev.class_resets == 2 and _queued(dev) == 0
        resp.understate = 0  # the reset closed the session on the camera: SessionNotOpen, one reconnect
        assert cam.capture().pixels.shape == (120, 160, 3)
        assert cam.recoveries == 2
    finally:
        cam.close()


class _DirtyTransport:
    description = "stub"
    dirty = True

    def __init__(self) -> None:
        self.ops: list[int] = []
        self.closed = False

    def transaction(self, op, params, tid, data_out, max_data):
        self.ops.append(op)
        return Response(C.RC_OK, (), b"")

    def close(self) -> None:
        self.closed = True


def test_close_sends_no_close_session_into_a_dirty_pipe():
    t = _DirtyTransport()
    s = PTPSession(t)  # type: ignore[arg-type]
    s.session_id = 1
    s.close()
    assert t.ops == [] and t.closed and s.session_id == 0
    t.dirty = False
    s.session_id = 1
    s.close()
    assert t.ops == [C.OC_CloseSession]
