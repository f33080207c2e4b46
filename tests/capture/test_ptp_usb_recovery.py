"""PTP over USB: libusb read semantics (ZLPs, open-ended data phases), recovery from a data phase broken half-way,
and downloads (GetObject, GetPartialObject, EOS 0x9107) of objects whose announced size is wrong."""

from __future__ import annotations

import logging
from dataclasses import replace

import pytest

from capture.cameras import open_camera
from capture.cameras.ptp import codes as C
from capture.cameras.ptp import open_ptp_usb
from capture.cameras.ptp.errors import PTPProtocolError
from capture.cameras.ptp.session import PTPSession, Response
from ptp_sim_device import SimResponder
from ptp_sim_transports import FakeUSBDevice, SimPTPIPServer
from capture.cameras.ptp.usb import USBTransport

pytestmark = pytest.mark.usefixtures("short_ptp_grace")  # one file a shot (conftest.py)

BIG = 20 * 1024 * 1024  # a RAW-sized object: more than the 16 × 512 KiB the old re-claim drain could drop


class BigObjects(SimResponder):
    """A body whose pictures are ``size`` bytes (the JPEG plus trailing data, ``files[handle]``) and whose ObjectInfo
    CompressedSize (and EOS RequestObjectTransfer size) is ``understate`` bytes short of that (negative: too large);
    without ``partial`` it offers no GetPartialObject, so downloads are one GetObject."""

    def __init__(self, understate: int, size: int = BIG, partial: bool = False, **kw) -> None:
        super().__init__(**kw)
        self.understate, self.size, self.partial = understate, size, partial
        self.chunk_cap = 0  # > 0: GetPartialObject answers at most this many bytes, whatever was asked
        self.files: dict[int, bytes] = {}

    def _shoot(self, nominal_s: float, iso: float) -> list[int]:
        handles = super()._shoot(nominal_s, iso)
        for h in handles:
            info, blob = self.objects[h]
            big = blob + bytes(self.size - len(blob))
            self.objects[h] = (replace(info, compressed_size=len(big) - self.understate), big)
            self.files[h] = big
        return handles

    def handle(self, op, params, tid, data):
        if self.chunk_cap and op in (C.OC_GetPartialObject, C.OC_EOS_GetPartialObject) and len(params) >= 3:
            params = (*params[:2], min(params[2], self.chunk_cap), *params[3:])  # a camera that sends less
        return super().handle(op, params, tid, data)

    def device_info(self):
        info = super().device_info()
        if self.partial:
            return info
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


# -- GetPartialObject (generic 0x101B, EOS 0x9107) with a wrong object size --------------------------------------------
ODD = (5 << 20) + 777  # not a whole number of 1 MiB chunks
_PARTIAL_OP = {"generic": C.OC_GetPartialObject, "eos": C.OC_EOS_GetPartialObject}


def _recording(cam) -> list[tuple[int, bytes]]:
    """Wrap the driver's download: every ``(handle, bytes)`` it hands on."""
    got: list[tuple[int, bytes]] = []
    real = cam.driver.download

    def download(handle: int):
        data, name = real(handle)
        got.append((handle, data))
        return data, name
    cam.driver.download = download
    return got


def _capture_one(resp: BigObjects, uri: str = "ptp-usb://?timeout=0.5", dev: FakeUSBDevice | None = None):
    cam = open_ptp_usb(uri, devices=[dev or FakeUSBDevice(resp)])
    try:
        got = _recording(cam)
        cam.set_exposure(1 / 60)
        assert cam.capture().pixels.shape == (120, 160, 3)
        assert cam.recoveries == 0
        return got
    finally:
        cam.close()


@pytest.mark.parametrize("personality", ["generic", "eos"])
@pytest.mark.parametrize("understate", [16, -16, -(3 << 20)], ids=["16-short", "16-long", "3MiB-long"])
def test_partial_download_with_a_wrong_object_size_is_the_whole_file(personality, understate, caplog):
    # too small: reading goes on past the size until a chunk comes back short (before: 16 bytes silently cut off);
    # too large: the first short chunk ends it (before: an "empty partial read" error, a reconnect, a failed capture)
    resp = BigObjects(understate=understate, size=ODD, partial=True, personality=personality)
    with caplog.at_level(logging.WARNING, logger="hdrcap.ptp"):
        [(handle, data)] = _capture_one(resp)
    assert data == resp.files[handle]
    # five whole chunks, then the short one; where the size said more, one more read, answered empty, confirms
    # the end (a short chunk before the announced size may be a camera that caps its chunks): no looping
    assert resp.ops.count(_PARTIAL_OP[personality]) == (6 if understate > 0 else 7)
    warned = [r for r in caplog.records if r.levelno == logging.WARNING and r.name == "hdrcap.ptp"]
    assert len(warned) == 1 and f"{ODD} bytes" in warned[0].getMessage()
    assert str(ODD - understate) in warned[0].getMessage()


@pytest.mark.parametrize("personality", ["generic", "eos"])
def test_partial_download_from_a_camera_that_caps_its_chunks_is_the_whole_file(personality, caplog):
    """A camera answering at most 512 KiB per GetPartialObject: each short chunk before the announced size is
    followed by the next read, so the file is whole (stopping at the first short chunk had halved it)."""
    resp = BigObjects(understate=0, size=ODD, partial=True, personality=personality)
    resp.chunk_cap = 512 * 1024
    with caplog.at_level(logging.WARNING, logger="hdrcap.ptp"):
        [(handle, data)] = _capture_one(resp)
    assert data == resp.files[handle]
    assert not [r for r in caplog.records if r.levelno == logging.WARNING and r.name == "hdrcap.ptp"]


@pytest.mark.parametrize("personality", ["generic", "eos"])
def test_partial_download_of_a_correct_size_warns_of_nothing(personality, caplog):
    resp = BigObjects(understate=0, size=ODD, partial=True, personality=personality)
    with caplog.at_level(logging.WARNING, logger="hdrcap.ptp"):
        [(handle, data)] = _capture_one(resp)
    assert data == resp.files[handle]
    assert resp.ops.count(_PARTIAL_OP[personality]) == 6  # the short last chunk ends it: no extra read
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and r.name == "hdrcap.ptp"]


class RejectsReadAtEnd(BigObjects):
    """GetPartialObject at or past the end of the object is answered InvalidParameter (not an empty data phase)."""

    def _handle(self, op, p, data):
        if op in (C.OC_GetPartialObject, C.OC_EOS_GetPartialObject) and len(p) >= 3 and p[0] in self.objects:
            if p[1] >= len(self.objects[p[0]][1]):
                return C.RC_InvalidParameter, (), None
        return super()._handle(op, p, data)


@pytest.mark.parametrize("personality", ["generic", "eos"])
@pytest.mark.parametrize("responder", [BigObjects, RejectsReadAtEnd])
def test_partial_download_of_whole_chunks_ends_at_the_size(personality, responder):
    # 4 MiB exactly: every chunk is whole, so one more read (at the size) must show nothing follows; a camera
    # that answers it with an error instead of an empty data phase has given the whole object all the same
    resp = responder(understate=0, size=4 << 20, partial=True, personality=personality)
    [(handle, data)] = _capture_one(resp)
    assert data == resp.files[handle]
    assert resp.ops.count(_PARTIAL_OP[personality]) == 5


@pytest.mark.parametrize("personality", ["generic", "eos"])
def test_partial_download_far_beyond_the_size_is_refused(personality):
    # the size says 2 MiB, the camera goes on sending: refused at object_limit (2 + 1 MiB), as the GetObject path
    resp = BigObjects(understate=ODD - (2 << 20), size=ODD, partial=True, personality=personality)
    cam = open_ptp_usb("ptp-usb://?timeout=0.5", devices=[FakeUSBDevice(resp)])
    try:
        cam.set_exposure(1 / 60)
        with pytest.raises(PTPProtocolError, match="exceeds"):
            cam.capture()
        assert resp.ops.count(_PARTIAL_OP[personality]) == 2 * 4  # 3 whole chunks + 1 byte, twice (one reconnect)
    finally:
        cam.close()


def test_partial_download_over_ptpip_with_a_short_object_info():
    resp = BigObjects(understate=16, size=ODD, partial=True)
    with SimPTPIPServer(resp) as srv, open_camera(srv.uri) as cam:
        got = _recording(cam)
        assert cam.capture().pixels.shape == (120, 160, 3)
        [(handle, data)] = got
        assert data == resp.files[handle] and cam.recoveries == 0
