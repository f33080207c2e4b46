"""Camera metadata checked, not trusted (issue 16, case 5): EXIF tag types, the read-back time against the
commanded one, a fault that repeats stops the retrying with health 503; hypothesis fuzzing of the EXIF
reader, the PTP/IP packet reader and the PTP/IP transaction logic.
"""

from __future__ import annotations

import io
import signal
import socket
import struct
from datetime import datetime, timezone

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from PIL import Image

from capture.camera import BadFrame, CameraIdentity, Frame, FrameMeta
from capture.daemon.readback import readback_mismatch
from capture.daemon.streak import LIMIT, FailureStreak
from capture.frames import FrameReadError, read_frame
from capture.cameras.ptp.camera import decode_image
from capture.cameras.ptp.errors import PTPError
from capture.cameras.ptp.ip import PKT, PTPIPTransport, read_packet
from capture.cameras import open_camera
from capture.cameras.v4l2 import V4L2Camera
from capture.daemon.readback import DEFAULT_STEP_STOPS, table_step_stops
from capture.shutter import nominal_shutter_speeds
from daemon_harness import CAM, Daemon
from ptp_sim_device import Misbehaviour, SimResponder
from ptp_sim_transports import SimPTPIPServer
from test_v4l2 import FakeCapture


def _exif_blob(entries: list[tuple[int, int, int, bytes]]) -> bytes:
    """``Exif\\0\\0`` + a little-endian TIFF whose IFD0 points to an EXIF IFD holding ``entries``
    ``(tag, type, count, value bytes)``; values longer than 4 bytes are stored after the IFD."""
    n = len(entries)
    exif_ifd = 8 + 2 + 12 + 4  # IFD0 has one entry (the EXIF IFD pointer)
    data_at = exif_ifd + 2 + 12 * n + 4
    head = struct.pack("<2sHI", b"II", 42, 8) + struct.pack("<H", 1) + struct.pack("<HHII", 0x8769, 4, 1, exif_ifd)
    head += struct.pack("<I", 0)
    body, extra = struct.pack("<H", n), b""
    for tag, typ, count, value in entries:
        if len(value) <= 4:
            body += struct.pack("<HHI", tag, typ, count) + value.ljust(4, b"\0")
        else:
            body += struct.pack("<HHII", tag, typ, count, data_at + len(extra))
            extra += value
    return b"Exif\0\0" + head + body + struct.pack("<I", 0) + extra


def _jpeg_with_exif(exif: bytes) -> bytes:
    out = io.BytesIO()
    Image.fromarray(np.full((24, 32, 3), 128, np.uint8)).save(out, "JPEG", exif=exif)
    return out.getvalue()


RATIONAL_1_1000 = (0x829A, 5, 1, struct.pack("<II", 1, 1000))
TWO_SHORTS_1_1000 = (0x829A, 3, 2, struct.pack("<HH", 1, 1000))
ONE_LONG_1 = (0x829A, 4, 1, struct.pack("<I", 1))
DOUBLE_1_1000 = (0x829A, 12, 1, struct.pack("<d", 0.001))


def test_exposure_time_that_is_not_a_rational_is_an_error_naming_the_tag(tmp_path):
    good, bad = tmp_path / "good.jpg", tmp_path / "bad.jpg"
    good.write_bytes(_jpeg_with_exif(_exif_blob([RATIONAL_1_1000])))
    bad.write_bytes(_jpeg_with_exif(_exif_blob([TWO_SHORTS_1_1000])))
    assert read_frame(good).exif_exposure_s == pytest.approx(0.001)
    with pytest.raises(FrameReadError, match=r"bad\.jpg: EXIF ExposureTime \(tag 0x829A\) is 2 value"):
        read_frame(bad)
    bad.write_bytes(_jpeg_with_exif(_exif_blob([ONE_LONG_1])))
    with pytest.raises(FrameReadError, match=r"is one value of type int \(1\), not one RATIONAL"):
        read_frame(bad)
    good.write_bytes(_jpeg_with_exif(_exif_blob([DOUBLE_1_1000])))  # a float cannot be misread
    assert read_frame(good).exif_exposure_s == pytest.approx(0.001)
    good.write_bytes(_jpeg_with_exif(_exif_blob([RATIONAL_1_1000])))
    bad.write_bytes(_jpeg_with_exif(_exif_blob([TWO_SHORTS_1_1000])))
    assert decode_image(good.read_bytes(), "IMG_1.JPG")[1]["exposure"] == pytest.approx(0.001)
    with pytest.raises(BadFrame, match=r"IMG_2.JPG: EXIF ExposureTime \(tag 0x829A\).*not one RATIONAL"):
        decode_image(bad.read_bytes(), "IMG_2.JPG")


def _frame(commanded: float, read: float | None, prop: float | None = None) -> Frame:
    ident = CameraIdentity("m", "c", "s")
    return Frame(np.zeros((2, 2, 3), np.uint8), FrameMeta(ident, commanded, read, None, None,
                                                          datetime.now(timezone.utc), 0, 8, property_exposure_s=prop))


THIRDS = nominal_shutter_speeds(1 / 8000, 30.0)  # a third-stop table: half a step is 1/6 stop


def test_read_back_time_is_compared_with_the_commanded_and_the_series_value():
    assert readback_mismatch([_frame(1 / 60, 1 / 64), _frame(1 / 125, 1 / 125), _frame(1 / 4, None)], THIRDS) is None
    why = readback_mismatch([_frame(1 / 60, 1 / 64), _frame(1 / 1000, 1.0)], THIRDS)
    assert why is not None and why.startswith("frame 1:")
    for value in ("EXIF 1 s", "commanded 0.001 s", "series value 0.000976562 s", "property not reported"):
        assert value in why, why


def test_the_rule_three_reports_half_a_table_step_or_one_device_unit():
    """Each report (property, EXIF) must lie within half the table step of the commanded marking or its series
    value, or within one device unit of either: nearer the commanded entry than its neighbours."""
    c, s = 1 / 60, 2.0 ** -6
    for f in (2 ** 0.16, 2 ** -0.16):  # inside half a third-stop step of the series value
        assert readback_mismatch([_frame(c, s * f, c)], THIRDS) is None
    for f in (2 ** 0.27, 2 ** -0.18):  # beyond it on either side of both (1/60 is 0.09 stops above 1/64)
        assert readback_mismatch([_frame(c, s * f, c)], THIRDS) is not None
    assert readback_mismatch([_frame(c, s, c * 2 ** 0.18)], THIRDS) is not None  # the property alone is off
    full = [0.5 * 2 ** -k for k in range(14)]  # a full-stop table: half a step is half a stop
    assert readback_mismatch([_frame(1 / 64, 1 / 64 * 2 ** 0.4)], full) is None
    # a control in whole device units: 1/8000 s is 1.25 units of 100 us; the camera holds 1 unit
    assert readback_mismatch([_frame(1 / 8000, None, 1e-4)], THIRDS) is not None
    assert readback_mismatch([_frame(1 / 8000, None, 1e-4)], THIRDS, quantum_s=1e-4) is None
    why = readback_mismatch([_frame(1 / 30, 1 / 32, 1 / 15)], THIRDS, quantum_s=1e-4)
    for value in ("commanded 0.0333333 s", "property 0.0666667 s", "EXIF 0.03125 s", "the property is 1.00 stops"):
        assert value in why, why
    assert table_step_stops(THIRDS) == pytest.approx(1 / 3, abs=0.02)
    assert table_step_stops(full) == pytest.approx(1.0) and table_step_stops([1 / 60]) == DEFAULT_STEP_STOPS
    assert readback_mismatch([_frame(1 / 60, 1 / 50)], THIRDS) is not None  # the neighbouring entry


def _ptp_frames(**mis) -> tuple[list[Frame], str | None, list[tuple[float, float]]]:
    resp = SimResponder(misbehave=Misbehaviour(**mis), width=64, height=48)
    with SimPTPIPServer(resp) as srv, open_camera(srv.uri) as cam:
        frames = []
        for t in (1 / 250, 1 / 60, 1 / 15):
            cam.set_exposure(t)
            frames.append(cam.capture())
        return frames, readback_mismatch(frames, cam.supported_exposures_s(), cam.exposure_quantum_s), resp.captured


def test_ptp_property_is_read_back_and_compared_with_exif_and_the_command():
    frames, why, captured = _ptp_frames()
    assert why is None
    for f, (marked, true) in zip(frames, captured):
        assert f.meta.nominal_exposure_s == pytest.approx(marked, abs=1e-4)  # the table entry: 0.1 ms units
        assert f.meta.property_exposure_s == f.meta.nominal_exposure_s  # GetDevicePropValue after the set
        assert f.meta.true_exposure_s == pytest.approx(true, rel=1e-6) and f.meta.exposure_source == "exif"
    frames, why, _ = _ptp_frames(property_factor=2.0)  # the body says it is set to twice the time
    assert frames[0].meta.property_exposure_s == pytest.approx(2 * frames[0].meta.nominal_exposure_s, rel=0.1)
    assert why is not None and why.startswith("frame 0:") and "the property is" in why
    assert "commanded 0.004 s" in why and "property 0.008 s" in why and "EXIF 0.00390625 s" in why, why
    _, why, _ = _ptp_frames(exif_factor=0.5)  # the firmware writes half the time into EXIF
    assert why is not None and "the EXIF is 1.00 stops" in why and "property 0.004 s" in why, why


def test_v4l2_control_read_back_is_the_property_and_an_ignored_control_is_refused():
    fake: dict = {}
    cam = V4L2Camera("/dev/video0", capture_factory=lambda d: fake.setdefault("c", FakeCapture(d)))
    frames = []
    for t in (1 / 250, 1 / 60, 1 / 15):
        cam.set_exposure(t)
        frames.append(cam.capture())
    assert [f.meta.exposure_source for f in frames] == ["property"] * 3
    assert readback_mismatch(frames, cam.supported_exposures_s(), cam.exposure_quantum_s) is None  # rounded to 3 units
    fake["c"].set = lambda prop, value: True  # a driver that accepts the control and ignores it
    cam.set_exposure(1 / 4)
    why = readback_mismatch([cam.capture()], cam.supported_exposures_s(), cam.exposure_quantum_s)
    assert why is not None and "commanded 0.25 s" in why and "property 0.0666" in why and "EXIF not reported" in why


def test_sim_camera_reports_its_own_property_and_can_misreport_it():
    with open_camera("sim://?scene=flat&width=32&height=24") as cam:
        cam.set_exposure(1 / 60)
        m = cam.capture().meta
        assert m.property_exposure_s == m.true_exposure_s == 2.0 ** -6
    with open_camera("sim://?scene=flat&width=32&height=24&misreport_property=2") as cam:
        cam.set_exposure(1 / 60)
        f = cam.capture()
        why = readback_mismatch([f], cam.supported_exposures_s())
        assert f.meta.true_exposure_s == 2.0 ** -6 and why is not None and "the property is 0.91 stops" in why


def test_a_streak_of_identical_failures_stops_and_others_do_not():
    s = FailureStreak(limit=3)
    for i in range(2):
        assert s.failed("camera_bad_frame", f"frame 1: read back {i} s") is None
    assert s.failed("merge_failed", "other") is None  # a different failure starts over
    for _ in range(2):
        assert s.failed("camera_bad_frame", "frame 1: read back 7 s") is None
    assert "3 brackets in a row" in s.failed("camera_bad_frame", "frame 1: read back 9 s")
    s.clear()
    assert s.stuck is None
    for _ in range(5):
        assert s.failed("camera_timeout", "timed out") is None  # has its own recovery


@pytest.mark.daemon
def test_a_camera_whose_metadata_is_wrong_stops_being_retried_with_health_503(tmp_path):
    d = Daemon(tmp_path, "--camera", CAM + "&misreport=1000", "--frames", "3", config="[bracket]\nframes = 3\n")
    ev = d.wait_for(lambda d: next((e for e in d.events if e.get("event") == "stopped_retrying"), None),
                    timeout=120, what="stopped retrying")
    assert ev["reason"] == "camera_bad_frame" and "read back" in ev["msg"] and "commanded" in ev["msg"]
    code, body = d.get("/healthz")
    assert code == 503 and body.startswith(b"stopped retrying") and b"commanded" in body
    bad = [e for e in d.events if e.get("event") == "bracket_discarded"]
    assert len(bad) == LIMIT and all("series value" in e["error"] for e in bad)
    d.proc.send_signal(signal.SIGHUP)  # a reload retries
    d.wait_for(lambda d: sum(e.get("event") == "stopped_retrying" for e in d.events) == 2, timeout=120,
               what="retrying after the reload")
    rc, _ = d.stop()
    assert rc == 0 and d.written() == 0


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(entries=st.lists(st.tuples(st.sampled_from([0x829A, 0x8827, 0x829D, 0xA431, 0x1234]), st.integers(0, 20),
                                  st.integers(0, 2**32 - 1), st.binary(max_size=16)), max_size=6),
       tail=st.binary(max_size=64))
def test_fuzzed_exif_gives_a_time_or_a_frame_error(tmp_path_factory, entries, tail):
    p = tmp_path_factory.mktemp("exif") / "f.jpg"
    try:
        data = _jpeg_with_exif(_exif_blob(entries) + tail)
    except Exception:  # Pillow refused to embed it: nothing for the reader to see
        return
    p.write_bytes(data)
    try:
        f = read_frame(p)
    except FrameReadError as exc:
        assert str(p) in str(exc)
        return
    assert f.exif_exposure_s is None or (np.isfinite(f.exif_exposure_s) and f.exif_exposure_s > 0)
    try:
        _, exif, _ = decode_image(data, "F.JPG")
    except BadFrame as exc:
        assert "F.JPG" in str(exc)
        return
    assert exif["exposure"] is None or exif["exposure"] > 0


def _fed(data: bytes) -> socket.socket:
    a, b = socket.socketpair()
    b.sendall(data)
    b.close()
    a.settimeout(5)
    return a


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_fuzzed_ptpip_packets_give_a_packet_or_a_protocol_error(data):
    with _fed(data) as s:
        try:
            ptype, payload = read_packet(s)
        except PTPError:
            return
    assert len(payload) == struct.unpack_from("<I", data)[0] - 8 and ptype == struct.unpack_from("<I", data, 4)[0]


def _packet(ptype: int, payload: bytes) -> bytes:
    return struct.pack("<II", 8 + len(payload), ptype) + payload


_packets = st.one_of(
    st.tuples(st.just(PKT.StartData), st.tuples(st.sampled_from([7, 8]), st.integers(0, 300))
              .map(lambda t: struct.pack("<IQ", *t))),
    st.tuples(st.sampled_from([PKT.Data, PKT.EndData]),
              st.tuples(st.sampled_from([7, 8]), st.binary(max_size=120)).map(lambda t: struct.pack("<I", t[0]) + t[1])),
    st.tuples(st.just(PKT.OperationResponse),
              st.tuples(st.integers(0x2000, 0x2020), st.sampled_from([7, 8]), st.lists(st.integers(0, 2**32 - 1),
                                                                                     max_size=6))
              .map(lambda t: struct.pack(f"<HI{len(t[2])}I", t[0], t[1], *t[2]))),
    st.tuples(st.integers(0, 20), st.binary(max_size=20)),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_packets, max_size=6), st.binary(max_size=8))
def test_fuzzed_ptpip_transactions_return_a_consistent_response_or_a_protocol_error(packets, tail):
    t = PTPIPTransport.__new__(PTPIPTransport)
    t.timeout_s = t.capture_timeout_s = 5.0
    t.description = "ptpip://fuzz"
    peer_bytes = b"".join(_packet(p, b) for p, b in packets) + tail
    a, b = socket.socketpair()
    t.cmd = a
    try:
        b.sendall(peer_bytes)
        b.shutdown(socket.SHUT_WR)
        try:
            r = t.transaction(0x1001, (), 7, None, max_data=256)
        except PTPError:
            return
    finally:
        a.close()
        b.close()
    assert len(r.data) <= 256 and len(r.params) <= 5
    first = next(i for i, (p, _) in enumerate(packets) if p == PKT.OperationResponse)  # what answered
    starts = [struct.unpack("<IQ", body) for p, body in packets[:first] if p == PKT.StartData]
    if starts:  # a response after a data phase: exactly the announced bytes, of transaction 7
        assert starts[0][0] == 7 and len(r.data) == starts[0][1]
    else:
        assert r.data == b""
