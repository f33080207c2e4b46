"""``folder://`` as the daemon's source: tethered JPEG brackets with EXIF → radiance maps + catalog rows."""

from __future__ import annotations

import json
import os
import time
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from capture.bracket import capture_bracket, plan_bracket
from ptp_sim_device import jpeg_with_exif
from capture.radiance_io import read_radiance
from capture.cameras.sim import SimCamera
from daemon_harness import Daemon, catalog_rows

pytestmark = pytest.mark.daemon

W, H = 160, 120


def _drop(folder: Path, n_brackets: int = 2, count: int = 3, exif_factor: dict[int, float] | None = None):
    """Write sim brackets as JPEGs with EXIF (1 s apart inside a bracket, a minute between); return the truth."""
    cam = SimCamera(scene="window", width=W, height=H)
    start = datetime(2024, 5, 1, 12, 0, 0)
    truth, k = [], 0
    for b in range(n_brackets):
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, count, cam.supported_exposures_s()))
        for i, f in enumerate(br.frames):
            t = f.meta.exposure_s * (exif_factor or {}).get(i, 1.0)
            data = jpeg_with_exif(f.pixels, t, 100, 8, "hdrcap", "Sim", "1", start + timedelta(seconds=60 * b + i))
            p = folder / f"IMG_{k:04d}.JPG"
            p.write_bytes(data)
            old = time.time() - 30
            os.utime(p, (old, old))
            k += 1
        truth.append((br.times_s, cam.truth.radiance(br.frames[len(br.frames) // 2])))
    return truth


def _log_error(rad: np.ndarray, true: np.ndarray, t_mid: float = 1 / 64) -> float:
    """RMS log2 error after one scale per channel, over pixels well exposed in the middle frame (X in 2 %..80 %)."""
    x = true * t_mid
    ok = (x > 0.02).all(axis=2) & (x < 0.8).all(axis=2)
    d = np.log2(rad[ok]) - np.log2(true[ok])
    d -= np.median(d, axis=0)
    return float(np.sqrt(np.mean(d**2)))


def test_folder_brackets_become_radiance_maps_and_are_moved(tmp_path):
    src = tmp_path / "tether"
    src.mkdir()
    truth = _drop(src)
    d = Daemon(tmp_path, "--camera", f"folder://{src}?settle=0.1&gap=1&make=Acme&model=Tether", "--brackets", "2")
    assert d.wait_exit(40) == 0, d.events[-5:]
    rows = catalog_rows(d.out)
    written = [r for r in rows if r["status"] == "written"]
    assert len(written) == 2 and len(rows) == 2
    for r, (times, true) in zip(sorted(written, key=lambda r: r["captured_at"]), truth):
        assert r["camera"] == "Acme Tether 0" and "Acme_Tether_0" in r["radiance_path"]
        np.testing.assert_allclose(sorted(json.loads(r["nominal_s"])), sorted(times), rtol=1e-4)
        rad, meta = read_radiance(r["radiance_path"])
        assert rad.shape == (H, W, 3) and np.isfinite(rad).all() and (rad > 0).all()
        assert _log_error(rad.astype(np.float64), true) < 0.15
        # JPEG frames: the first bracket's noise fit misfits, the run merges with hat × Δt
        assert meta["weighting"] == "hat_dt"
    assert sum(e.get("event") == "noise_model" for e in d.events) == 1
    assert sorted(p.name for p in (src / "processed").iterdir()) == [f"IMG_{k:04d}.JPG" for k in range(6)]
    assert not list(src.glob("*.JPG"))


def test_keep_mode_processes_each_bracket_once(tmp_path):
    src = tmp_path / "tether"
    src.mkdir()
    _drop(src, n_brackets=1)
    d = Daemon(tmp_path, "--camera", f"folder://{src}?settle=0.1&gap=1&move=0")
    d.wait_for(lambda d: d.written() >= 1, what="the folder's bracket")
    time.sleep(1.5)  # many scans later
    rc, _ = d.stop()
    assert rc == 0 and d.written() == 1
    assert len(catalog_rows(d.out)) == 1 and len(list(src.glob("*.JPG"))) == 3
    assert not (src / "processed").exists()


def test_wrong_exif_time_is_flagged_and_corrected_from_the_pixels(tmp_path):
    src = tmp_path / "tether"
    src.mkdir()
    ((times, _true),) = _drop(src, n_brackets=1, exif_factor={2: 1.6})  # the last frame's EXIF lies by +0.68 stop
    # With the curve known (a stored one), the pixels measure the exposures; a curve recovered from the same
    # wrong times could absorb part of the error (the curve/exposure ambiguity, Mitsunaga & Nayar 1999).
    from calib.curve import ResponseCurve
    from calib.store import CalibrationStore, CameraKey

    store = tmp_path / "store.sqlite"
    with CalibrationStore(store) as st:
        st.add_curve(CameraKey("folder", "tether", "0"), ResponseCurve(
            SimCamera(width=W, height=H).truth.inverse_response, "test:true", float("nan"), np.zeros((3, 256), bool)))
    d = Daemon(tmp_path, "--camera", f"folder://{src}?settle=0.1&gap=1", "--brackets", "1",
               config='[merge]\nexposure_source = "pixels"\n', env={"HDRCAP_STORE": str(store)})
    assert d.wait_exit(40) == 0, d.events[-5:]
    warn = [e for e in d.events if e.get("event") == "exposure_check"]
    assert len(warn) == 1 and warn[0]["msg"].startswith("IMG_0002.JPG: ")  # named by its file
    (row,) = catalog_rows(d.out)
    _, meta = read_radiance(row["radiance_path"])
    used = np.array([float(v) for v in str(meta["exposure_times_s"]).split(",")])
    order = np.argsort(times)
    # the merge used times consistent with the pixels: ratios as the true ones, not the EXIF's
    np.testing.assert_allclose(used[order] / used[order][1], times[order] / times[order][1], rtol=0.08)


def test_reload_to_another_weighting_overrides_the_noise_fallback(tmp_path):
    """The run's noise-model verdict (JPEG frames: hat × Δt) only stands in for `noise`: a SIGHUP asking for
    `hat` gets `hat`."""
    import signal

    src = tmp_path / "tether"
    src.mkdir()
    _drop(src, n_brackets=1)
    d = Daemon(tmp_path, "--camera", f"folder://{src}?settle=0.1&gap=1", config='[merge]\nweighting = "noise"\n')
    d.wait_for(lambda d: d.written() >= 1, what="first bracket")
    (tmp_path / "hdrcap.toml").write_text('[merge]\nweighting = "hat"\n')
    d.proc.send_signal(signal.SIGHUP)
    d.wait_for(lambda d: any(e.get("event") == "reloaded" for e in d.events), what="reload")
    later = src / "later"
    later.mkdir()
    _drop(later, n_brackets=1)
    for p in sorted(later.glob("*.JPG")):
        p.rename(src / f"B{p.name}")
    d.wait_for(lambda d: d.written() >= 2, what="bracket after the reload")
    rc, _ = d.stop()
    assert rc == 0
    rows = sorted((r for r in catalog_rows(d.out) if r["status"] == "written"), key=lambda r: r["captured_at"])
    weights = [read_radiance(r["radiance_path"])[1]["weighting"] for r in rows]
    assert weights[0] == "hat_dt" and weights[-1] == "hat"


def test_raw_plus_jpeg_shots_are_one_raw_bracket_and_all_files_move(tmp_path):
    """A camera in RAW+JPEG mode: IMG_n.DNG + IMG_n.JPG per shot → one 16-bit bracket; the JPEGs go with it."""
    from dng_writer import write_frame_dng

    src = tmp_path / "tether"
    src.mkdir()
    raw_cam, jpg_cam = SimCamera(raw_bits=12, width=64, height=48), SimCamera(width=64, height=48)
    rb = capture_bracket(raw_cam, plan_bracket(1 / 60, 2.0, 3, raw_cam.supported_exposures_s()))
    jb = capture_bracket(jpg_cam, plan_bracket(1 / 60, 2.0, 3, jpg_cam.supported_exposures_s()))
    start, old = datetime(2024, 5, 1, 12, 0, 0), time.time() - 30
    for i, (fr, fj) in enumerate(zip(rb.frames, jb.frames)):
        when = start + timedelta(seconds=i)
        write_frame_dng(src / f"IMG_{i:04d}.DNG", fr, black_level=256, captured_at=when)
        (src / f"IMG_{i:04d}.JPG").write_bytes(
            jpeg_with_exif(fj.pixels, fr.meta.exposure_s, 100, 4, "hdrcap", "Sim", "1", when))
    for p in src.iterdir():
        os.utime(p, (old, old))
    d = Daemon(tmp_path, "--camera", f"folder://{src}?settle=0.1&gap=1", "--brackets", "1")
    assert d.wait_exit(40) == 0, d.events[-5:]
    (row,) = catalog_rows(d.out)
    assert row["status"] == "written", row
    np.testing.assert_allclose(sorted(json.loads(row["nominal_s"])), sorted(rb.times_s), rtol=1e-4)
    assert not any(e.get("event") == "bracket_discarded" for e in d.events)
    assert sorted(p.name for p in (src / "processed").iterdir()) == sorted(
        f"IMG_{i:04d}.{e}" for i in range(3) for e in ("DNG", "JPG"))
    assert not [p for p in src.iterdir() if p.is_file()]


def test_a_truncated_jpeg_is_reported_once_and_its_bracket_merged_without_it(tmp_path):
    """A stalled upload leaves IMG_0002.JPG cut off: the bracket waits, then the file is a bad frame (once)."""
    src = tmp_path / "tether"
    src.mkdir()
    _drop(src, n_brackets=1)
    p = src / "IMG_0002.JPG"
    data = p.read_bytes()
    st = p.stat()
    p.write_bytes(data[: len(data) * 6 // 10])
    os.utime(p, (st.st_atime, st.st_mtime))
    d = Daemon(tmp_path, "--camera", f"folder://{src}?settle=0.1&gap=1&stuck=1.5")
    d.wait_for(lambda d: d.written() >= 1, what="the bracket without the truncated frame")
    time.sleep(1.0)  # many scans later
    rc, _ = d.stop()
    assert rc == 0
    rows = catalog_rows(d.out)
    assert [(r["status"], r["reason"]) for r in rows] == [("discarded", "camera_bad_frame"), ("written", None)], rows
    assert "IMG_0002.JPG" in rows[0]["error"] and "incomplete image file" in rows[0]["error"], rows[0]["error"]
    assert len(json.loads(rows[1]["nominal_s"])) == 2
    bad = [e for e in d.events if e.get("event") == "folder_bad_file"]
    assert len(bad) == 1 and "incomplete" in bad[0]["msg"]
    assert sorted(q.name for q in (src / "processed").iterdir()) == [f"IMG_{k:04d}.JPG" for k in range(3)]
