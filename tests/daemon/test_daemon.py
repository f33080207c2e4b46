"""The capture daemon as a real subprocess on the simulated camera (issue 4), plus its pure parts.

Subprocess tests (helpers in daemon_harness.py) use ≤ 160×120 frames, 3-frame brackets and short backoffs so
the file runs in well under a minute on two cores.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from datetime import date, datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.bracket import capture_bracket, plan_bracket, true_time_for_nominal
from capture.cli import main
from capture.daemon.autobracket import plan_auto_bracket
from capture.daemon.catalog import Catalog
from capture.daemon.config import ConfigError, load_config
from capture.daemon.queues import StageQueue
from capture.daemon.retention import Retention
from capture.daemon.schedule import Schedule
from capture.daemon.solar import sun_events
from capture.errors import EXIT_USAGE
from capture.pipeline import process_bracket
from capture.radiance_io import read_radiance
from capture.cameras.sim import SimCamera
from daemon_harness import CAM, ROOT, Daemon, assert_outputs_consistent, catalog_rows, patience

pytestmark = pytest.mark.daemon

def test_daemon_writes_brackets_and_catalog(tmp_path):
    d = Daemon(tmp_path, "--camera", CAM, "--brackets", "3", "--frames", "3")
    rc = d.wait_exit(40)
    assert rc == 0, d.events[-5:]
    rows = assert_outputs_consistent(d.out)
    written = [r for r in rows if r["status"] == "written"]
    assert len(written) == 3
    cam = SimCamera(scene="checker", width=160, height=120, shake=2)
    for r in written:
        assert r["camera"] == "hdrcap SimCam SIM-0000" and r["curve_source"] == "recovered"
        true_s = json.loads(r["true_s"])
        assert true_s == [true_time_for_nominal(t) for t in json.loads(r["nominal_s"])]
        assert 0 < r["lum_min"] <= r["lum_p01"] <= r["lum_p50"] <= r["lum_p99"] <= r["lum_max"]
        assert 0 <= r["clipped_share"] < 1 and len(json.loads(r["offsets"])) == 3
    assert cam.identity.slug() in written[0]["radiance_path"]
    # the simulated sensor's noise follows the model: noise-optimal weights, no fallback event
    assert {read_radiance(r["radiance_path"])[1]["weighting"] for r in written} == {"noise"}
    assert not any(e.get("event") == "noise_model" for e in d.events)
    # the summary event counts what the catalog holds
    summary = next(e for e in d.events if e.get("event") == "stopped")
    assert summary["written"] == 3 and summary["dropped"] == 0


def test_sigterm_mid_bracket_exits_cleanly(tmp_path):
    # Each frame takes 1 s: a SIGTERM sent as a bracket's capture starts arrives while its first frames are
    # taken (the capture checks for a stop between frames), however slowly the test itself runs.
    d = Daemon(tmp_path, "--camera", CAM + "&delay=1", "--frames", "3", config='[log]\nlevel = "debug"\n')
    d.wait_for(lambda d: d.written() >= 1, what="first bracket")
    n = d.count("capture_started")
    d.wait_for(lambda d: d.count("capture_started") > n, what="next bracket")
    rc, _ = d.stop()
    assert rc == 0
    names = [e.get("event") for e in d.events]
    assert "capture_started" not in names[names.index("stopping"):]  # no bracket begun once told to stop
    rows = assert_outputs_consistent(d.out)
    assert any(r["status"] == "discarded" and r["reason"] == "shutdown" and r["error"] == "stopped mid-bracket"
               for r in rows)


def test_disconnects_and_truncated_frames_cost_only_brackets_in_flight(tmp_path):
    config = "[camera]\nreopen_backoff_s = 0.05\nreopen_backoff_max_s = 0.2\n"
    d = Daemon(tmp_path, "--camera", CAM + "&fail_every=7&truncate_every=5", "--brackets", "3", "--frames", "3",
               config=config)
    rc = d.wait_exit(40)
    assert rc == 0, d.events[-5:]
    rows = assert_outputs_consistent(d.out)
    reasons = [r["reason"] for r in rows if r["status"] == "discarded"]
    assert "camera_disconnected" in reasons and "camera_bad_frame" in reasons
    assert sum(r["status"] == "written" for r in rows) == 3
    assert any(e.get("event") == "camera_reopened" for e in d.events)


def test_disk_full_pauses_without_damage_and_resumes(tmp_path):
    flag = tmp_path / "disk-full"
    config = ("[retention]\nmin_free_gb = 0.0\nmin_free_percent = 0.0\ncheck_interval_s = 0.2\n"
              "[schedule]\nmode = \"interval\"\ninterval_s = 0.1\n")
    d = Daemon(tmp_path, "--camera", CAM, "--frames", "3", config=config, env={"HDRCAP_FAULT_ENOSPC": str(flag)})
    d.wait_for(lambda d: d.written() >= 2, what="two brackets")
    before = {p: p.read_bytes() for p in d.out.glob("*/*.exr") if not p.name.startswith(".")}  # not temporaries in flight
    flag.touch()
    d.wait_for(lambda d: any(e.get("event") == "capture_paused" for e in d.events), what="pause")
    code, body = d.get("/healthz")
    assert code == 503 and b"disk" in body
    status = json.loads(d.get("/status")[1])
    assert status["disk"]["paused"] and any("paused" in w for w in status["warnings"])
    n_paused = d.written()
    time.sleep(0.8)
    assert d.written() == n_paused, "kept writing on a full disk"
    assert_outputs_consistent(d.out)
    assert all(p.read_bytes() == b for p, b in before.items()), "existing outputs changed"
    flag.unlink()
    d.wait_for(lambda d: d.written() > n_paused, what="resume after space is back")
    rc, _ = d.stop()
    assert rc == 0
    rows = assert_outputs_consistent(d.out)
    assert any(r["reason"] == "disk_full" for r in rows)


def test_http_endpoints_and_token(tmp_path):
    token = "s3cret-token-0123456789"
    d = Daemon(tmp_path, "--camera", CAM, "--frames", "3", config=f'[http]\ntoken = "{token}"\n')
    d.wait_for(lambda d: d.written() >= 1, what="first bracket")
    assert d.get("/healthz")[0] == 401
    code, body = d.get("/healthz", token)
    assert code == 200 and body.startswith(b"ok")
    st = json.loads(d.get("/status", token)[1])
    assert st["camera"]["serial"] == "SIM-0000" and set(st["queues"]) == {"align", "merge", "write"}
    assert st["last_bracket"]["radiance"].endswith(".exr") and st["counters"]["written"] >= 1
    code, metrics = d.get("/metrics", token)
    text = metrics.decode()
    written = [float(l.split()[-1]) for l in text.splitlines() if l.startswith("hdrcap_brackets_written_total ")]
    assert code == 200 and written and written[0] >= 1
    assert 'hdrcap_stage_seconds_count{stage="merge"}' in text and "hdrcap_disk_free_bytes" in text
    code, jpg = d.get("/latest.jpg", token)
    img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    assert code == 200 and img.shape == (120, 160, 3)
    rc, _ = d.stop(signal.SIGINT)
    assert rc == 0


def test_config_errors_name_the_key(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[pipeline]\nqueue_sise = 2\n")
    with pytest.raises(ConfigError, match=r"pipeline\.queue_sise: unknown key"):
        load_config(cfg, {"camera.uri": "sim://"})
    cfg.write_text("[schedule]\ninterval_s = -1\n")
    with pytest.raises(ConfigError, match=r"schedule\.interval_s: must be >= 0"):
        load_config(cfg, {"camera.uri": "sim://"})
    cfg.write_text('[schedule]\nmode = "windows"\nwindows = [{start = "sunrise", end = "25:00"}]\n')
    with pytest.raises(ConfigError, match=r"schedule\.windows\[0\]\.end"):
        load_config(cfg, {"camera.uri": "sim://"})
    with pytest.raises(ConfigError, match=r"http\.token"):
        load_config(None, {"camera.uri": "sim://", "http.listen": "0.0.0.0:8080"})
    cfg.write_text("[output]\nexr_compression = 'zip9'\n")
    with pytest.raises(ConfigError, match=r"output\.exr_compression: must be one of .*'piz'"):
        load_config(cfg, {"camera.uri": "sim://"})
    cfg.write_text("[output]\nexr_compression = 'dwaa'\n")
    assert load_config(cfg, {"camera.uri": "sim://"}).exr_compression == "dwaa"
    assert load_config(None, {"camera.uri": "sim://"}).exr_compression == "piz"
    cfg.write_text("[output]\nformat = 'tiff'\n")
    code = main(["daemon", "--config", str(cfg), "--camera", CAM, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "output.format" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_example_config_is_valid_and_documented():
    cfg = load_config(ROOT / "hdrcap.example.toml")
    assert cfg.camera_uri.startswith("sim://")
    manual = (ROOT / "docs" / "daemon.md").read_text()
    import tomllib

    data = tomllib.loads((ROOT / "hdrcap.example.toml").read_text())
    for section, table in data.items():
        for key in table:
            assert f"`{section}.{key}`" in manual, f"{section}.{key} not documented in docs/daemon.md"


def test_sunrise_sunset_match_published_times():
    # London, 2024-06-21: sunrise 04:43 BST, sunset 21:21 BST (HM Nautical Almanac Office / NOAA).
    ev = sun_events(date(2024, 6, 21), 51.5074, -0.1278)
    assert abs((ev.sunrise - datetime(2024, 6, 21, 3, 43, tzinfo=timezone.utc)).total_seconds()) < 90
    assert abs((ev.sunset - datetime(2024, 6, 21, 20, 21, tzinfo=timezone.utc)).total_seconds()) < 90
    # Equator at the March equinox: day ≈ 12 h 7 min (refraction + semi-diameter).
    ev = sun_events(date(2024, 3, 20), 0.0, 0.0)
    assert abs((ev.sunset - ev.sunrise).total_seconds() / 60 - 727) < 3
    assert sun_events(date(2024, 12, 21), 78.2, 15.6).polar == "night"
    assert sun_events(date(2024, 6, 21), 78.2, 15.6).polar == "day"


def test_schedule_windows():
    cfg = load_config(None, {"camera.uri": "sim://", "schedule.mode": "windows", "schedule.latitude": 51.5074,
                             "schedule.longitude": -0.1278, "schedule.timezone": "Europe/London",
                             "schedule.windows": [{"start": "sunrise", "end": "sunset"}]})
    s = Schedule(cfg)
    night = datetime(2024, 6, 21, 1, 0, tzinfo=timezone.utc)
    d = s.decide(night, None)
    assert abs(d.wait_s - (2 * 3600 + 43 * 60)) < 120  # until sunrise 03:43 UTC
    assert s.decide(datetime(2024, 6, 21, 12, 0, tzinfo=timezone.utc), None).wait_s == 0
    wrap = Schedule(load_config(None, {"camera.uri": "sim://", "schedule.mode": "windows", "schedule.interval_s": 60.0,
                                       "schedule.windows": [{"start": "22:00", "end": "04:00"}]}))
    t = datetime(2024, 1, 1, 3, 0, tzinfo=timezone.utc)
    assert wrap.decide(t, None).wait_s == 0
    assert wrap.decide(t, datetime(2024, 1, 1, 2, 59, 30, tzinfo=timezone.utc)).wait_s == pytest.approx(30)
    assert wrap.decide(datetime(2024, 1, 1, 12, 0, tzinfo=timezone.utc), None).wait_s == pytest.approx(10 * 3600)


@pytest.mark.parametrize("scene", ["window", "checker"])
def test_auto_bracketing_exposes_both_ends(scene):
    cam = SimCamera(scene=scene, width=200, height=150)
    sup = cam.supported_exposures_s()
    inv = cam.truth.inverse_response
    plan = plan_bracket(1 / 60, 2, 3, sup)
    for _ in range(3):
        b = capture_bracket(cam, plan)
        r = process_bracket(b.pixels, b.times_s, inverse_response=inv, align=False)
        plan = plan_auto_bracket(r.radiance, inv, sup, r.clipped, true_time=true_time_for_nominal)
    b = capture_bracket(cam, plan)
    src = cam.truth.source_mask(b.frames[0])
    assert np.mean((b.frames[0].pixels.max(axis=2) >= 250) & ~src) < 1e-3  # bright end below clipping
    assert np.percentile(b.frames[-1].pixels.max(axis=2), 1) >= 30  # dark end well above the noise floor
    steps = np.diff(np.log2([true_time_for_nominal(t) for t in plan]))
    assert np.all(steps <= 2.0 + 1 / 3 + 1e-9)  # overlap kept
    span = np.log2(true_time_for_nominal(plan[-1]) / true_time_for_nominal(plan[0]))
    assert len(plan) <= int(np.ceil(span / 2.0 - 1e-9)) + 2  # no more frames than the span needs (+1 for snapping)
    capped = plan_auto_bracket(r.radiance, inv, sup, r.clipped, max_exposure_s=1 / 30, true_time=true_time_for_nominal)
    assert max(capped) <= 1 / 30 * 1.01 and min(capped) >= 1 / 8000


def test_drop_oldest_queue_and_wait_queue():
    abort = threading.Event()
    q = StageQueue("merge", 2, "drop_oldest")
    assert q.put(1, abort) == (False, None) and q.put(2, abort) == (False, None)
    assert q.put(3, abort) == (True, 1)
    assert [q.get(), q.get()] == [2, 3]
    w = StageQueue("write", 1, "wait")
    w.put("a", abort)
    t = threading.Timer(0.2, w.get)
    t.start()
    t0 = time.monotonic()
    assert w.put("b", abort) == (True, None) and time.monotonic() - t0 >= 0.15
    abort.set()
    assert w.put("c", abort) == (True, "c")  # gives up instead of blocking forever


def test_a_queue_that_stays_full_is_one_episode_not_a_line_per_bracket():
    q = StageQueue("merge", 1, "drop_oldest")
    seen = [q.episode(full) for full in (False, True, True, True, False, False, True, False)]
    assert seen == [(None, 0), ("behind", 1), (None, 2), (None, 3), ("caught_up", 3), (None, 0),
                    ("behind", 1), ("caught_up", 1)]


def test_retention_prunes_oldest_catalogued_outputs_only(tmp_path):
    cat = Catalog(tmp_path / "catalog.sqlite")
    day = tmp_path / "2024-01-01"
    day.mkdir()
    files = []
    for i in range(4):
        p = day / f"b{i}.exr"
        p.write_bytes(b"x" * 1000)
        files.append(p)
        cat.add({"captured_at": f"2024-01-01T00:00:0{i}+00:00", "camera": "c", "status": "written",
                 "radiance_path": str(p), "preview_path": None})
    stranger = day / "notes.txt"
    stranger.write_text("mine")
    free = {"bytes": 500}

    def usage(_p):
        return (10_000, 0, free["bytes"] + 1000 * sum(not f.exists() for f in files))

    r = Retention(tmp_path, cat, 0.0, 0.0, 20.0, disk_usage=usage)  # floor 2000 bytes
    state = r.enforce()
    assert not state.low
    assert [f.exists() for f in files] == [False, False, True, True]
    assert stranger.exists()
    free["bytes"] = -10_000
    assert r.enforce().low  # nothing left to prune: the caller pauses
    assert stranger.exists()


def _store_with(tmp_path: Path, inverse: np.ndarray) -> Path:
    from calib.curve import ResponseCurve
    from calib.store import CalibrationStore, CameraKey

    path = tmp_path / "store.sqlite"
    with CalibrationStore(path) as store:
        store.add_curve(CameraKey("hdrcap", "SimCam", "SIM-0000"),
                        ResponseCurve(inverse, "test:true-curve", float("nan"), np.zeros((3, 256), bool)))
    return path


def test_stored_curve_used_and_drift_detected(tmp_path):
    from capture.cameras.sim.response import inverse_response

    good = _store_with(tmp_path / "good", inverse_response("filmic"))
    d = Daemon(tmp_path / "good", "--camera", CAM, "--brackets", "2", "--frames", "3",
               env={"HDRCAP_STORE": str(good)})
    assert d.wait_exit(40) == 0, d.events[-5:]
    rows = [r for r in catalog_rows(d.out) if r["status"] == "written"]
    assert all(r["curve_source"] == "store" and r["curve_id"] == 1 for r in rows)
    assert all(r["consistency_rms"] < 0.1 for r in rows)
    assert not any(e.get("event") == "calibration_drift" for e in d.events)
    # The camera's true curve is filmic; a gamma curve in the store disagrees bracket after bracket.
    bad = _store_with(tmp_path / "bad", inverse_response("gamma"))
    d = Daemon(tmp_path / "bad", "--camera", CAM, "--brackets", "3", "--frames", "3",
               config="[calibration]\ndrift_window = 2\n", env={"HDRCAP_STORE": str(bad)})
    assert d.wait_exit(40) == 0, d.events[-5:]
    rows = [r for r in catalog_rows(d.out) if r["status"] == "written"]
    assert all(r["consistency_rms"] > 0.15 for r in rows)
    assert any(e.get("event") == "calibration_drift" for e in d.events)


def test_refuse_without_curve_is_a_config_error(tmp_path, capsys):
    code = main(["daemon", "--camera", CAM, "--out", str(tmp_path / "o"), "--listen", "", "--config",
                 str(_write(tmp_path / "c.toml", f'[calibration]\non_missing_curve = "refuse"\n'
                                                 f'store = "{tmp_path / "none.sqlite"}"\n'))])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "on_missing_curve" in err and "SIM-0000" in err


def _write(p: Path, text: str) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def test_daemon_registration_refinement(tmp_path):
    """merge.registration refines the align stage's integer offsets; the warps are recorded per bracket."""
    d = Daemon(tmp_path, "--camera", CAM, "--brackets", "2", "--frames", "3",
               config='[merge]\nregistration = "euclidean"\n')
    assert d.wait_exit(40) == 0, d.events[-5:]
    rows = assert_outputs_consistent(d.out)
    written = [r for r in rows if r["status"] == "written"]
    assert len(written) == 2
    for r in written:
        _, meta = read_radiance(r["radiance_path"])
        warps = np.array(json.loads(meta["registration_warps"]))
        assert meta["registration"] == "euclidean" and warps.shape == (3, 3, 3)
        # the sim camera's shake is an integer translation: the refinement finds (almost) no rotation
        offs = json.loads(r["offsets"])
        for m, (dx, dy) in zip(warps, offs):
            assert abs(m[0, 1]) < 2e-3 and abs(m[0, 2] + dx) < 0.3 and abs(m[1, 2] + dy) < 0.3
    with pytest.raises(ConfigError, match="merge.registration"):
        load_config(None, {"camera.uri": "sim://", "merge.registration": "rigid"})


def test_daemon_registration_with_linear_frames_warns_and_merges(tmp_path):
    """16-bit (raw) frames cannot be refined: one warning event, the brackets merged with the MTB offsets."""
    d = Daemon(tmp_path, "--camera", CAM + "&raw=12", "--brackets", "2", "--frames", "3",
               config='[merge]\nregistration = "homography"\n')
    assert d.wait_exit(40) == 0, d.events[-5:]
    written = [r for r in catalog_rows(d.out) if r["status"] == "written"]
    assert len(written) == 2
    assert sum(e.get("event") == "registration" for e in d.events) == 1
    for r in written:
        assert "registration" not in read_radiance(r["radiance_path"])[1]


def test_curve_recovered_from_the_first_bracket_is_accurate_above_a_megapixel(sim_bracket):
    """The daemon's curve recovery (no stored curve) on a shaken 1.1 MP bracket is within issue 3's
    0.03 stops of the true curve. (It used to solve from a strided subsample of the frames — every
    2nd pixel at this size — whose frames, shaken, sample other points of the scene's whole-pixel
    periodic stripes: 0.097 stops off here.)"""
    from capture.pipeline import recover_response

    cam, br = sim_bracket(scene="window", seed=4, curve="filmic", width=1200, height=900, shake=8, count=5)
    inv = recover_response(br.pixels, br.times_s)
    d = np.log2(inv[:, 10:246]) - np.log2(cam.truth.inverse_response[:, 10:246])
    d -= d.mean(axis=1, keepdims=True)
    assert float(np.sqrt(np.mean(d**2))) < 0.03
    assert np.all(np.diff(inv, axis=1) >= 0)


def test_a_jpeg_bracket_recovers_its_curve_per_exposure_pair(sim_bracket, tmp_path):
    """Frames decoded from JPEG files (a watched folder's) carry ``meta.jpeg``; the daemon's first-bracket
    recovery then samples per exposure pair on the bracket's MTB offsets, which on a JPEG bracket is
    within 0.03 stops of the true curve where the whole-bracket histograms are off by more than 0.08."""
    from capture.pipeline import recover_response
    from capture.cameras import open_source
    from ptp_sim_device import jpeg_with_exif
    from merge_cl.align import align_mtb

    cam, br = sim_bracket(curve="srgb", scene="window", seed=5, width=640, height=480)
    for k, f in enumerate(br.frames):
        p = tmp_path / f"IMG_{k:04d}.JPG"
        p.write_bytes(jpeg_with_exif(f.pixels, f.meta.exposure_s, 100, 8, "hdrcap", "Sim", "1",
                                     datetime(2024, 5, 1, 12, 0, k), quality=90))
        os.utime(p, (time.time() - 60, time.time() - 60))
    src = open_source(f"folder://{tmp_path}?move=0&settle=0.1&gap=5")
    frames: list = []
    taken = None
    deadline = time.monotonic() + patience(1.0)  # hang guard: the files settled a minute ago
    while taken is None and time.monotonic() < deadline:
        taken = src.take([], threading.Event(), frames)
        if taken is None:
            time.sleep(0.05)
    assert taken is not None and len(frames) == len(br.frames)
    assert all(f.meta.jpeg for f in frames)
    px = [f.pixels for f in frames]
    times = np.asarray(taken.nominal_s)  # the folder's times (EXIF): what the daemon merges with
    truth = np.log2(cam.truth.inverse_response[:, 10:246])

    def error(inv):
        d = np.log2(inv[:, 10:246]) - truth
        return float(np.sqrt(np.mean((d - d.mean(axis=1, keepdims=True)) ** 2)))

    offsets = align_mtb(px, times=times).offsets
    assert error(recover_response(px, times, jpeg=True, offsets=offsets)) < 0.03
    assert error(recover_response(px, times)) > 0.08
    src.close()


def test_recovery_from_a_small_jpeg_bracket_falls_back_to_the_whole_bracket(sim_bracket, caplog):
    """Two small JPEG frames whose clipped surroundings cover most of them leave the per-pair sampling fewer
    tuples than the curve's 255 unknowns: the recovery takes the whole bracket's histograms (logged) instead
    of failing the merge, as the watched-folder daemon met with a 96×72 two-frame bracket."""
    from calib.debevec import calibrate_debevec
    from capture.pipeline import recover_response

    _, br = sim_bracket(width=96, height=72, count=2, ev_step=2.0)
    px = [cv2.imdecode(cv2.imencode(".jpg", p[..., ::-1])[1], 1)[..., ::-1].copy() for p in br.pixels]
    with pytest.raises(ValueError, match="under-determined"):
        calibrate_debevec(px, br.times_s, sampling="pairs")
    with caplog.at_level(logging.INFO, logger="hdrcap.pipeline"):
        inv = recover_response(px, br.times_s, jpeg=True)
    np.testing.assert_array_equal(inv, calibrate_debevec(px, br.times_s).inverse)
    assert any("per-pair samples do not determine" in r.getMessage() for r in caplog.records)
