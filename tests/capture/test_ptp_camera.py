"""The PTP backends end to end against the simulated PTP camera, over PTP/IP (loopback) and fake USB endpoints."""

from __future__ import annotations

import errno
import itertools
import os
import time

import numpy as np
import pytest
import usb.core

from capture.bracket import capture_bracket, plan_bracket, true_time_for_nominal
from capture.cameras import open_camera
from capture.cli import EXIT_CAMERA, EXIT_OK, main
from capture.pipeline import process_bracket
from capture.cameras.ptp import codes as C
from capture.cameras.ptp import open_ptp_usb
from capture.cameras.ptp.canon import EOSDriver
from capture.cameras.ptp.errors import PTPDeviceBusy, PTPDeviceHeld, PTPProtocolError
from capture.cameras.ptp.ip import PTPIPTransport
from ptp_sim_device import Misbehaviour, SimResponder
from ptp_sim_transports import FakeUSBDevice, SimPTPIPServer
from capture.cameras.ptp.usb import processes_holding
from tests.metrics import log2_errors_after_scale, rms, seen_mask

pytestmark = pytest.mark.usefixtures("short_ptp_grace")  # RAW+JPEG tests: product_ptp_grace (conftest.py)


@pytest.fixture()
def plug_usb(monkeypatch):
    """Put fake devices where pyusb's ``usb.core.find`` would list real ones."""

    def plug(*devices):
        monkeypatch.setattr(usb.core, "find", lambda find_all=False, custom_match=None, **kw:
                            [d for d in devices if custom_match is None or custom_match(d)])
    return plug


def _bracket(cam, count=3):
    plan = plan_bracket(1 / 60, 2.0, count, cam.supported_exposures_s())
    return plan, capture_bracket(cam, plan)


def _check_bracket(resp: SimResponder, plan, br, deleted):
    # exposures were set: the camera shot the marked speeds nearest the plan
    assert [round(1 / m) for m, _ in resp.captured] == [round(1 / p) for p in sorted(plan)][: len(resp.captured)]
    # the true time came back from EXIF, not the property's rounded 0.1 ms value
    np.testing.assert_allclose(br.times_s, [t for _, t in resp.captured], rtol=1e-6)
    assert any(f.meta.true_exposure_s != f.meta.nominal_exposure_s for f in br.frames)
    # downloaded then deleted from the camera: nothing but the DCIM folder is left
    assert len(deleted) == len(plan) and all(h not in resp.objects for h in deleted)


def _radiance_error(resp: SimResponder, br) -> float:
    res = process_bracket(br.pixels, br.times_s, align=False, preview=False)
    truth = resp.sim.truth.radiance(0)
    mask = seen_mask(truth, br.times_s, resp.sim.truth.inverse_response)
    return rms(log2_errors_after_scale(res.radiance, truth, mask))


@pytest.mark.slow
@pytest.mark.parametrize("personality", ["generic", "eos"])
def test_ptpip_bracket_is_set_captured_downloaded_deleted_and_merges(personality):
    resp = SimResponder(personality=personality)
    with SimPTPIPServer(resp) as srv, open_camera(srv.uri) as cam:
        assert srv.client_name == "hdrcap" and len(srv.client_guid) == 16
        assert cam.identity.serial == "SIMPTP-0001"
        supported = cam.supported_exposures_s()
        assert min(supported) == pytest.approx(1 / 2000, rel=0.01) and max(supported) == pytest.approx(30)
        plan, br = _bracket(cam, 5)
        if personality == "eos":
            assert resp.remote_mode == 1 and resp.capture_dest == 4  # remote mode, capture to PC RAM
            assert len(resp.objects) == 0  # TransferComplete released every capture
            deleted = list(range(len(plan)))
        else:
            deleted = cam.deleted
        _check_bracket(resp, plan, br, deleted)
        assert _radiance_error(resp, br) < 0.15  # JPEG q95, recovered curve; the true curve gives ~0.03


def test_fake_usb_bracket_end_to_end(plug_usb):
    resp = SimResponder()
    dev = FakeUSBDevice(resp, packet=512)
    plug_usb(dev)
    with open_camera("ptp-usb://1d6b:0104") as cam:
        assert dev.detached and dev.claimed  # kernel driver detached, interface claimed
        plan, br = _bracket(cam, 3)
        _check_bracket(resp, plan, br, cam.deleted)
        assert _radiance_error(resp, br) < 0.2
    assert not dev.claimed


def test_device_busy_is_retried_then_reported():
    resp = SimResponder(misbehave=Misbehaviour(busy=3))
    with SimPTPIPServer(resp) as srv, open_camera(srv.uri) as cam:
        _bracket(cam, 2)
        assert cam.session.busy_retried == 3
        resp.mis.busy = 1000
        with pytest.raises(PTPDeviceBusy, match="still DeviceBusy after 10 retries"):
            cam.set_exposure(1 / 250)
        resp.mis.busy = 0


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["disconnect", "malformed", "wrong_length"])
@pytest.mark.parametrize("transport", ["ip", "usb"])
def test_one_fault_is_recovered_by_reconnecting(fault, transport, plug_usb):
    resp = SimResponder()
    srv = SimPTPIPServer(resp) if transport == "ip" else None
    if srv is None:
        dev = FakeUSBDevice(resp)
        plug_usb(dev)
    try:
        with open_camera(srv.uri if srv else "ptp-usb://") as cam:
            setattr(resp.mis, fault, 1)
            plan, br = _bracket(cam, 2)
            assert cam.recoveries == 1 and getattr(resp.mis, fault) == 0
            assert len(br) == 2
            np.testing.assert_allclose(br.times_s, [true_time_for_nominal(t) for t in sorted(plan)], rtol=0.02)
    finally:
        if srv:
            srv.stop()


def test_persistent_malformed_containers_are_a_clear_error():
    resp = SimResponder()
    with SimPTPIPServer(resp) as srv, open_camera(srv.uri) as cam:
        resp.mis.malformed = 1000
        with pytest.raises(PTPProtocolError, match="malformed Operation_Response"):
            cam.set_exposure(1 / 250)
            cam.capture()


def test_usb_stall_is_cleared_and_stuck_session_reset(plug_usb):
    resp = SimResponder(misbehave=Misbehaviour(stuck_session=1))
    dev = FakeUSBDevice(resp)
    plug_usb(dev)
    with open_camera("ptp-usb://1/7") as cam:
        assert dev.class_resets == 1 and dev.resets == 1  # 0x66 Device Reset Request, then a port reset
        resp.mis.stall = 1
        cam.set_exposure(1 / 125)
        assert dev.halts_cleared == 1
        assert cam.capture().pixels.shape == (120, 160, 3)


def test_data_phase_multiple_of_packet_size_ends_with_zlp(plug_usb):
    resp = SimResponder()
    dev = FakeUSBDevice(resp, packet=16)  # 16-byte packets: 12-byte header + 4-byte value = one full packet
    plug_usb(dev)
    with open_camera("ptp-usb://") as cam:
        cam.set_exposure(1 / 125)  # SetDevicePropValue data container of 16 bytes
        assert dev.zlps_received >= 1
        assert cam.capture().meta.exposure_s == pytest.approx(1 / 128)


def test_camera_held_by_another_process_is_named(plug_usb, tmp_path, monkeypatch):
    node = tmp_path / "001" / "007"
    node.parent.mkdir()
    node.write_bytes(b"")
    fd = os.open(node, os.O_RDONLY)
    try:
        assert (os.getpid(), open(f"/proc/{os.getpid()}/comm").read().strip()) in processes_holding(str(node))
        dev = FakeUSBDevice(SimResponder())
        dev.held_by_other = True
        plug_usb(dev)
        import capture.cameras.ptp.usb as pusb

        monkeypatch.setattr(pusb, "processes_holding", lambda path: [(4242, "gvfsd-gphoto2")])
        with pytest.raises(PTPDeviceHeld, match=r"in use by gvfsd-gphoto2 \(pid 4242\)"):
            open_camera("ptp-usb://")
    finally:
        os.close(fd)
    assert errno.EBUSY == 16


def test_ptpip_ping_pong_both_ways():
    resp = SimResponder()
    with SimPTPIPServer(resp, ping_every_s=0.05) as srv:
        t = PTPIPTransport("127.0.0.1", srv.port, timeout_s=5)
        try:
            assert t.ping(2.0)
            t.event(0.3)  # answers the device's Probe requests meanwhile
            assert srv.pongs >= 1
        finally:
            t.close()


def _exrs(folder):
    return sorted(p for p in folder.rglob("*") if p.suffix == ".exr")


@pytest.mark.parametrize("transport", ["ip", "usb"])
def test_hdrcap_daemon_end_to_end(transport, tmp_path, plug_usb, capsys):
    resp = SimResponder()
    srv = SimPTPIPServer(resp) if transport == "ip" else None
    if srv is None:
        plug_usb(FakeUSBDevice(resp))
    try:
        uri = srv.uri if srv else "ptp-usb://"
        code = main(["daemon", "--camera", uri, "--out", str(tmp_path), "--brackets", "1", "--frames", "3",
                     "--no-align"])
        out = capsys.readouterr()
        assert code == EXIT_OK, out.err
        assert len(_exrs(tmp_path)) == 1 and len(resp.captured) == 3
        assert len(resp.deleted) == 3
    finally:
        if srv:
            srv.stop()


def test_hdrcap_daemon_reports_a_broken_camera_in_one_line(tmp_path, capsys):
    resp = SimResponder(misbehave=Misbehaviour(malformed=1000))
    with SimPTPIPServer(resp) as srv:
        code = main(["daemon", "--camera", srv.uri, "--out", str(tmp_path), "--brackets", "1", "--frames", "3"])
    err = capsys.readouterr().err
    assert code == EXIT_CAMERA
    assert err.count("\n") == 1 and "malformed" in err and "Traceback" not in err
    assert _exrs(tmp_path) == [] and not any(".tmp" in p.name for p in tmp_path.rglob("*"))


def test_hdrcap_cameras_lists_sim_and_says_plainly_when_none(capsys, plug_usb, monkeypatch):
    plug_usb()
    import capture.cameras.v4l2 as v4l2

    monkeypatch.setattr(v4l2, "list_video_devices", lambda dev_root="/dev": [])
    assert main(["cameras"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "sim://" in out and "no USB PTP camera connected" in out and "no V4L2 video device" in out
    plug_usb(FakeUSBDevice(SimResponder()))
    assert main(["cameras"]) == EXIT_OK
    assert "ptp-usb://1d6b:0104" in capsys.readouterr().out


@pytest.mark.parametrize("transport", ["ip", "usb"])
def test_hdrcap_calibrate_end_to_end(transport, tmp_path, plug_usb, capsys):
    resp = SimResponder()
    srv = SimPTPIPServer(resp) if transport == "ip" else None
    if srv is None:
        plug_usb(FakeUSBDevice(resp))
    try:
        uri = srv.uri if srv else "ptp-usb://"
        code = main(["calibrate", "--camera", uri, "--frames", "5", "--store", str(tmp_path / "store")])
    finally:
        if srv:
            srv.stop()
    out = capsys.readouterr()
    assert code == EXIT_OK, out.err
    assert len(resp.captured) == 5 and len(resp.deleted) == 5
    assert (tmp_path / "store").exists()  # the curve went into the store


def _dng_writer(tmp_path):
    """RAW files for a RAW+JPEG body, as DNG bytes (tests/dng_writer.py: product code writes no RAW)."""
    from tests.dng_writer import write_frame_dng

    count = itertools.count()

    def write(frame):
        path = tmp_path / f"raw{next(count)}.dng"
        write_frame_dng(path, frame)
        return path.read_bytes()

    return write


def _pictures(resp: SimResponder) -> list[str]:
    """Files still on the card / in the camera's RAM (the DCIM folder left out)."""
    return [info.filename for info, blob in resp.objects.values() if blob]


@pytest.mark.parametrize("personality", ["generic", "eos"])
def test_raw_plus_jpeg_takes_the_raw_and_frees_every_file(personality, tmp_path, product_ptp_grace):
    resp = SimResponder(personality=personality, raw_writer=_dng_writer(tmp_path))
    dev = FakeUSBDevice(resp)
    with open_ptp_usb("ptp-usb://", devices=[dev]) as cam:
        for t in (1 / 250, 1 / 60, 1 / 15, 1 / 4, 1.0):  # more shots than an EOS RAM (4 files) holds if one leaks
            cam.set_exposure(t)
            frame = cam.capture()
            assert _pictures(resp) == []  # both files deleted (generic) / released from RAM (EOS)
            assert frame.meta.bit_depth == 16 and frame.pixels.dtype == np.uint16  # the RAW: linear data
            assert not frame.meta.jpeg
            assert frame.meta.true_exposure_s == pytest.approx(resp.captured[-1][1], rel=1e-3)
        if personality == "eos":
            assert resp.ops.count(C.OC_EOS_TransferComplete) == 10
        else:
            assert len(cam.deleted) == 10 and len(resp.deleted) == 10


def test_raw_plus_jpeg_can_prefer_the_jpeg(tmp_path, product_ptp_grace):
    resp = SimResponder(raw_writer=_dng_writer(tmp_path))
    with open_ptp_usb("ptp-usb://?prefer=jpeg", devices=[FakeUSBDevice(resp)]) as cam:
        for t in (1 / 250, 1 / 60):
            cam.set_exposure(t)
            frame = cam.capture()
            assert _pictures(resp) == []
            assert frame.meta.bit_depth == 8 and frame.pixels.dtype == np.uint8
            assert frame.meta.jpeg  # decoded from the camera's JPEG: a recovered curve samples it per pair


def test_a_file_announced_after_its_shot_is_deleted_with_the_next(tmp_path, product_ptp_grace):
    writer = _dng_writer(tmp_path)
    resp = SimResponder(raw_writer=writer)
    resp.raw_writer = None  # JPEG only at first …
    with open_ptp_usb("ptp-usb://", devices=[FakeUSBDevice(resp)]) as cam:
        cam.set_exposure(1 / 60)
        assert cam.capture().meta.bit_depth == 8  # one file per shot learnt
        resp.raw_writer = writer  # … then the body is switched to RAW+JPEG
        assert cam.capture().meta.bit_depth == 8  # done at its one file; its RAW is announced later
        time.sleep(0.3)  # the next shot of the run comes a while later
        assert _pictures(resp) == ["IMG_1002.DNG"]
        assert cam.capture().meta.bit_depth == 16
        assert _pictures(resp) == []  # the late RAW was found among the stale events and deleted


def test_eos_in_its_mtp_personality_takes_the_eos_path(plug_usb):
    resp = SimResponder(personality="eos", mtp=True)
    plug_usb(FakeUSBDevice(resp, vendor=0x04A9, product=0x32B4))
    with open_camera("ptp-usb://04a9:32b4") as cam:
        assert isinstance(cam.driver, EOSDriver)
        plan, br = _bracket(cam, 2)
        assert resp.remote_mode == 1 and resp.capture_dest == 4 and len(br) == 2
