"""The daemon unattended for months: faults a review reproduced, each pinned by a test.

Dead stages exit non-zero (a supervisor restarts the daemon), the re-open backoff
never overflows, auto-bracketing never plans a one-frame bracket, polar night
windows, ``--brackets N`` means N written, bad time zones and non-UTF-8 configs,
a broken stdout, clock steps, idle HTTP connections and ``queue_size`` on SIGHUP
(retention and the catalog's index: :mod:`test_daemon_retention`).

Subprocess tests use 96×64 simulated frames; faults that need code injected
run the CLI in a subprocess with a small monkeypatching prelude (``_cli``), so a
regression fails on a timeout instead of hanging the suite.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
from datetime import date, datetime, timedelta, timezone
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from capture.bracket import nominal_shutter_speeds, true_time_for_nominal
from capture.daemon import http as daemon_http
from capture.daemon import capture_stage
from capture.daemon import runner as daemon_runner
from capture.daemon.autobracket import plan_auto_bracket
from calib.camera_calibration import CameraCalibration
from capture.daemon.catalog import Catalog, CatalogError
from capture.daemon.config import ConfigError, load_config
from capture.daemon.http import HttpServer, status_document
from capture.daemon.pipeline import Pipeline
from capture.daemon.schedule import Schedule
from capture.cameras import open_source
from capture.cameras.sim.response import inverse_response
from daemon_harness import ROOT, Daemon, catalog_rows, patience

pytestmark = pytest.mark.daemon

SMALL = "sim://?width=96&height=64"


def _pipeline(tmp_path: Path, **overrides) -> Pipeline:
    cfg = load_config(None, {"camera.uri": SMALL, "output.dir": str(tmp_path / "out"), "http.listen": "",
                             **overrides})
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    return Pipeline(cfg, open_source(cfg.camera_uri), CameraCalibration(),
                    Catalog(cfg.catalog_file), False)


def _cli(tmp_path: Path, prelude: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``hdrcap daemon ARGS`` in a subprocess after running ``prelude`` (monkeypatches) in it."""
    script = textwrap.dedent(prelude) + textwrap.dedent("""
        import sys
        from capture.cli import main
        sys.exit(main(sys.argv[1:]))
    """)
    cmd = [sys.executable, "-c", script, "daemon", "--out", str(tmp_path / "out"), "--listen", "", "--log-json",
           *args, *(() if "--interval" in args else ("--interval", "0"))]  # brackets one after the other
    env = {**os.environ, "HDRCAP_STORE": str(tmp_path / "no-store.sqlite"), "PYTHONPATH": str(ROOT)}
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=patience(timeout))


def _events(stderr: str) -> list[dict]:
    out = []
    for line in stderr.splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            out.append({"event": "raw", "msg": line})
    return out


# -- 1. the re-open backoff; dead stages ------------------------------------------------------------

def test_reopen_backoff_is_capped_after_any_number_of_attempts(tmp_path):
    pipe = _pipeline(tmp_path, **{"camera.reopen_backoff_s": 1.0, "camera.reopen_backoff_max_s": 60.0})
    pipe.stop.set()  # the wait returns at once: only the delay computation is exercised
    for attempt in (0, 1023, 1024, 5000, 10**9):
        assert pipe._reopen(attempt) is None  # used to raise OverflowError from attempt 1024 on
    assert pipe.state_reason == "re-opening the camera in 60.0 s"
    pipe.catalog.close()


def test_camera_back_after_more_than_1024_failed_reopens(tmp_path):
    """A camera unplugged for > 1024 re-open attempts (~17 h at 1 s → 60 s) is used again once it is back."""
    prelude = """
        from capture.camera import CameraDisconnected, CameraError
        from capture import cameras
        from capture.daemon import capture_stage, runner
        calls = {"open": 0, "take": 0}
        real_open = cameras.open_source

        class Unplugged:
            def __init__(self, src):
                self.src = src
                self.uri, self.identity, self.commands_exposure = src.uri, src.identity, True
            def supported_exposures_s(self):
                return self.src.supported_exposures_s()
            def take(self, plan, stop, frames):
                calls["take"] += 1
                if calls["take"] == 1:
                    raise CameraDisconnected("unplugged")
                return self.src.take(plan, stop, frames)
            def done(self, taken, outcome):
                pass
            def close(self):
                self.src.close()

        def reopen(uri):
            calls["open"] += 1
            if calls["open"] <= 1100:
                raise CameraError("no such device")
            return real_open(uri)

        runner.open_source = lambda uri: Unplugged(real_open(uri))
        capture_stage.open_source = reopen
    """
    cfg = tmp_path / "c.toml"
    cfg.write_text("[camera]\nreopen_backoff_s = 0.00001\nreopen_backoff_max_s = 0.00001\n"
                   "[log]\nlevel = \"error\"\n")  # 1100 open failures are warnings: not printed
    p = _cli(tmp_path, prelude, "--camera", SMALL, "--frames", "3", "--brackets", "2", "--config", str(cfg))
    assert p.returncode == 0, p.stderr[-2000:]
    assert sum(r["status"] == "written" for r in catalog_rows(tmp_path / "out")) == 2


def test_a_dead_capture_stage_exits_1_for_the_supervisor(tmp_path):
    prelude = """
        from capture.daemon import schedule
        real = schedule.Schedule.decide
        n = {"calls": 0}
        def decide(self, *a, **k):
            n["calls"] += 1
            if n["calls"] > 1:
                raise RuntimeError("injected bug in the scheduler")
            return real(self, *a, **k)
        schedule.Schedule.decide = decide
    """
    p = _cli(tmp_path, prelude, "--camera", SMALL, "--frames", "3", timeout=40)
    events = _events(p.stderr)
    assert p.returncode == 1, p.stderr[-2000:]
    died = [e for e in events if e.get("event") == "stage_died"]
    assert died and died[0]["stage"] == "capture" and "injected bug" in died[0]["msg"]
    assert "RuntimeError" in died[0]["traceback"]
    assert events[-1]["event"] == "exit_failure" and "stage capture died" in events[-1]["msg"]
    # the bracket captured before the bug went through align/merge/write: downstream queues were closed
    assert sum(r["status"] == "written" for r in catalog_rows(tmp_path / "out")) == 1


def test_a_dead_downstream_stage_exits_1(tmp_path):
    prelude = """
        from capture.daemon.pipeline import Pipeline
        real = Pipeline._put
        def put(self, stage, qname, job):
            if qname == "merge":
                raise RuntimeError("injected bug handing a bracket on")
            return real(self, stage, qname, job)
        Pipeline._put = put
    """
    cfg = tmp_path / "c.toml"
    cfg.write_text("[pipeline]\nshutdown_grace_s = 0.5\n")
    # a dead stage ends the daemon by itself: the subprocess's hang guard fails the test otherwise
    p = _cli(tmp_path, prelude, "--camera", SMALL, "--frames", "3", "--config", str(cfg), timeout=30)
    assert p.returncode == 1, p.stderr[-2000:]
    events = _events(p.stderr)
    assert any(e.get("event") == "stage_died" and e["stage"] == "align" for e in events)
    assert events[-1]["event"] == "exit_failure"


def test_an_oserror_finishing_a_failed_bracket_does_not_stop_capture(tmp_path):
    """A source whose done() fails (a folder's files cannot be moved) only logs it; capture goes on."""
    prelude = """
        from capture.cameras import sources
        def done(self, taken, outcome):
            raise OSError(5, "Input/output error")
        sources.CameraSource.done = done
    """
    p = _cli(tmp_path, prelude, "--camera", SMALL + "&truncate_every=5", "--frames", "3", "--brackets", "2")
    assert p.returncode == 0, p.stderr[-2000:]
    events = _events(p.stderr)
    assert any(e.get("event") == "source_done_failed" for e in events)
    rows = catalog_rows(tmp_path / "out")
    assert sum(r["status"] == "written" for r in rows) == 2
    assert any(r["reason"] == "camera_bad_frame" for r in rows)


def test_unexpected_exception_taking_a_bracket_is_a_camera_error(tmp_path):
    prelude = """
        from capture.cameras import sources
        real = sources.CameraSource.take
        n = {"calls": 0}
        def take(self, plan, stop, frames):
            n["calls"] += 1
            if n["calls"] == 2:
                raise struct_error("driver bug: unpack requires a buffer of 4 bytes")
            return real(self, plan, stop, frames)
        import struct
        struct_error = struct.error
        sources.CameraSource.take = take
    """
    p = _cli(tmp_path, prelude, "--camera", SMALL, "--frames", "3", "--brackets", "2")
    assert p.returncode == 0, p.stderr[-2000:]
    events = _events(p.stderr)
    assert any(e.get("event") == "capture_failed" and "driver bug" in e["msg"] for e in events)
    rows = catalog_rows(tmp_path / "out")
    assert [r["status"] for r in rows].count("written") == 2
    assert any(r["reason"] == "camera_other" for r in rows)


# -- 2. auto-bracketing never collapses to one frame -------------------------------------------------

def _reviewer_scene(path: Path) -> Path:
    """The review's overcast sky: a texture spanning ~4.2 stops, which fits one exposure of the filmic curve."""
    rng = np.random.default_rng(1)
    u = rng.random((96, 128, 1)).astype(np.float32)
    rad = (1.0 * 2.0 ** (4.17 * u)) * np.ones((1, 1, 3), np.float32)
    cv2.imwrite(str(path), rad)
    return path


def test_auto_plan_of_a_scene_that_fits_one_exposure_is_widened():
    sup = nominal_shutter_speeds(1 / 8000, 30.0)
    inv = np.asarray(inverse_response("filmic"))
    for ratio in (16.25, 16.35, 16.44, 17.0):  # two-level scenes the review found planned as one exposure
        rad = np.ones((64, 64, 3))
        rad[:32] *= ratio
        for min_frames in (2, 3):
            plan = plan_auto_bracket(rad, inv, sup, None, 2.0, min_frames, 9, 1 / 8000, 30.0, true_time_for_nominal)
            assert len(plan) >= min_frames, (ratio, plan)
            steps = np.diff(np.log2([true_time_for_nominal(t) for t in plan]))
            assert np.all(steps <= 2.0 + 1 / 3 + 1e-9) and np.all(steps > 0)  # overlap kept, no duplicates
    # at the limits: only the speeds allowed are used, neighbours on whichever side has room
    rad = np.ones((64, 64, 3))
    plan = plan_auto_bracket(rad * 1e6, inv, sup, None, 2.0, 3, 9, 1 / 8000, 30.0, true_time_for_nominal)
    assert len(plan) == 3 and min(plan) == pytest.approx(1 / 8000)
    plan = plan_auto_bracket(rad, inv, sup, None, 2.0, 2, 9, 1 / 60, 1 / 50, true_time_for_nominal)
    assert plan == pytest.approx([1 / 60, 1 / 50])


def test_current_plan_falls_back_to_the_fixed_plan(tmp_path, monkeypatch):
    pipe = _pipeline(tmp_path, **{"bracket.mode": "auto"})
    fixed = pipe.current_plan()
    assert len(fixed) == pipe.cfg.frames
    pipe._last_radiance = (np.ones((4, 4, 3), np.float32), np.ones((3, 256)), np.zeros((4, 4), np.uint8))
    monkeypatch.setattr(capture_stage, "plan_auto_bracket", lambda *a, **k: [0.04])
    assert pipe.current_plan() == fixed

    def broken(*a, **k):
        raise ValueError("auto-bracket: the last radiance map has no finite pixels")

    monkeypatch.setattr(capture_stage, "plan_auto_bracket", broken)
    assert pipe.current_plan() == fixed
    monkeypatch.setattr(capture_stage, "plan_auto_bracket", lambda *a, **k: [0.01, 0.04])
    assert pipe.current_plan() == [0.01, 0.04]
    pipe.catalog.close()


def test_daemon_auto_brackets_the_reviewers_scene(tmp_path):
    scene = _reviewer_scene(tmp_path / "scene.hdr")
    # the scene's own size; an interval, so that each bracket is planned from the one before
    d = Daemon(tmp_path, "--camera", f"sim://?scene={scene}&curve=filmic&width=128&height=96", "--auto-bracket",
               "--brackets", "3", "--interval", "0.3", "--listen", "")
    assert d.wait_exit(30) == 0, d.events[-5:]
    rows = catalog_rows(d.out)
    assert [r["status"] for r in rows] == ["written"] * 3, [(r["status"], r["reason"], r["error"]) for r in rows]
    assert all(len(json.loads(r["nominal_s"])) >= 2 for r in rows)


# -- 3. polar day and night ----------------------------------------------------------------------------

def _polar(start: str, end: str) -> Schedule:
    return Schedule(load_config(None, {"camera.uri": "sim://", "schedule.mode": "windows",
                                       "schedule.timezone": "Arctic/Longyearbyen", "schedule.latitude": 78.2,
                                       "schedule.longitude": 15.6,
                                       "schedule.windows": [{"start": start, "end": end}]}))


@pytest.mark.parametrize("when, night_open", [(datetime(2024, 12, 21, 0, tzinfo=timezone.utc), True),
                                              (datetime(2024, 12, 21, 13, tzinfo=timezone.utc), True),
                                              (datetime(2024, 6, 21, 0, tzinfo=timezone.utc), False),
                                              (datetime(2024, 6, 21, 13, tzinfo=timezone.utc), False)])
def test_polar_night_and_day_windows_at_78_north(when, night_open):
    for start, end, night_type in (("sunset", "sunrise", True), ("sunset", "04:00", True),
                                   ("22:00", "sunrise", True), ("sunrise", "sunset", False),
                                   ("12:00", "sunset", False)):
        inside = _polar(start, end).decide(when, None).wait_s == 0
        expected = night_open if night_type else not night_open
        assert inside == expected, (start, end, when)
    # a polar date is all one thing: the whole local day
    s = _polar("sunset", "sunrise")
    (a, b), = s.intervals(date(2024, 12, 21), s.windows[0])
    assert b - a == timedelta(days=1)
    assert s.intervals(date(2024, 6, 21), s.windows[0]) == []


# -- 4. --brackets N means N written ------------------------------------------------------------------

def test_brackets_n_replaces_discarded_brackets(tmp_path):
    flag = tmp_path / "enospc"
    flag.touch()  # the disk is "full" at start: the first brackets are discarded
    d = Daemon(tmp_path, "--camera", SMALL, "--frames", "3", "--brackets", "2", "--listen", "",
               config="[retention]\nmin_free_gb = 0\nmin_free_percent = 0\ncheck_interval_s = 0.2\n",
               env={"HDRCAP_FAULT_ENOSPC": str(flag)})
    d.wait_for(lambda d: any(e.get("event") == "capture_paused" for e in d.events), what="pause")
    flag.unlink()
    assert d.wait_exit(40) == 0, d.events[-5:]
    rows = catalog_rows(d.out)
    assert sum(r["status"] == "written" for r in rows) == 2  # exactly N: in-flight ones are not over-captured
    assert any(r["reason"] == "disk_full" for r in rows)
    assert len(list(d.out.glob("*/*.exr"))) == 2


def test_brackets_n_stopped_early_exits_nonzero_with_a_summary(tmp_path):
    d = Daemon(tmp_path, "--camera", SMALL + "&delay=0.05", "--frames", "3", "--brackets", "1000")
    d.wait_for(lambda d: d.written() >= 1, what="first bracket")
    rc, _ = d.stop()
    assert rc == 1
    last = [e for e in d.events if e.get("event") == "exit_failure"]
    assert len(last) == 1 and "--brackets 1000" in last[0]["msg"] and "SIGTERM" in last[0]["msg"]
    assert last[0]["written"] == sum(r["status"] == "written" for r in catalog_rows(d.out))


# -- 6. configuration: time zones, non-UTF-8 files, SIGHUP ------------------------------------------

@pytest.mark.parametrize("zone", ["Europe", "America", "Europe/"])
def test_a_time_zone_folder_is_a_config_error(zone):
    with pytest.raises(ConfigError, match=r"schedule\.timezone: unknown time zone"):
        load_config(None, {"camera.uri": "sim://", "schedule.timezone": zone})


def test_a_config_that_is_not_utf8_names_the_file(tmp_path):
    png = tmp_path / "sky.png"
    cv2.imwrite(str(png), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ConfigError, match=re.escape(f"{png}: not a UTF-8 text file")):
        load_config(png)
    with pytest.raises(ConfigError, match=r"output\.dir: must not contain a NUL"):
        load_config(None, {"camera.uri": "sim://", "output.dir": "a\0b"})


def test_reload_keeps_the_running_config_whatever_goes_wrong(tmp_path, monkeypatch):
    cfg = load_config(None, {"camera.uri": "sim://"})
    applied: list[object] = []
    pipe = SimpleNamespace(cfg=cfg, apply_config=applied.append)
    seen: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = seen.append  # type: ignore[method-assign]
    logger = logging.getLogger("hdrcap.daemon")
    logger.addHandler(handler)

    def broken(*a, **k):
        raise IsADirectoryError(21, "Is a directory", "/usr/share/zoneinfo/Europe")

    try:
        monkeypatch.setattr(daemon_runner, "load_config", broken)
        daemon_runner._reload(pipe, tmp_path / "c.toml", None)  # used to propagate and kill the daemon
    finally:
        logger.removeHandler(handler)
    assert applied == [] and pipe.cfg is cfg
    assert any(getattr(r, "event", "") == "reload_failed" and "IsADirectoryError" in r.getMessage() for r in seen)


def test_sighup_with_a_half_typed_time_zone_keeps_the_daemon_running(tmp_path):
    cfg = tmp_path / "hdrcap.toml"
    d = Daemon(tmp_path, "--camera", SMALL, "--frames", "3", "--listen", "",
               config='[schedule]\nmode = "interval"\ninterval_s = 0.2\ntimezone = "Europe/Berlin"\n')
    d.wait_for(lambda d: d.written() >= 1, what="first bracket")
    cfg.write_text('[schedule]\nmode = "interval"\ninterval_s = 0.2\ntimezone = "Europe"\n')
    d.proc.send_signal(signal.SIGHUP)
    bad = d.wait_for(lambda d: next((e for e in d.events if e.get("event") == "reload_failed"), None),
                     what="refused reload")
    assert "schedule.timezone" in bad["msg"]
    n = d.written()
    d.wait_for(lambda d: d.written() > n, what="a bracket after the refused reload")
    rc, _ = d.stop()
    assert rc == 0


# -- 7. reporting a written bracket never undoes it --------------------------------------------------

def test_a_closed_stdout_does_not_turn_written_brackets_into_discards(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "capture.cli", "daemon", "--camera", SMALL, "--frames", "3", "--out", str(out),
           "--brackets", "3", "--listen", "", "--log-json", "--interval", "0"]
    env = {**os.environ, "HDRCAP_STORE": str(tmp_path / "none.sqlite")}
    read_end, write_end = os.pipe()
    os.close(read_end)  # `hdrcap daemon … | head -0`: every line printed hits a broken pipe
    try:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=write_end, stderr=subprocess.PIPE, text=True)
    finally:
        os.close(write_end)
    Daemon.spawned.append(proc)
    _, err = proc.communicate(timeout=patience(60))
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err
    events = _events(err)
    assert sum(e.get("event") == "stdout_unavailable" for e in events) == 1
    rows = catalog_rows(out)
    assert [r["status"] for r in rows] == ["written"] * 3
    summary = next(e for e in events if e.get("event") == "stopped")
    assert summary["written"] == 3 and summary["discarded"] == 0


# -- minor: clock steps, idle HTTP connections, queue_size on SIGHUP --------------------------------

def test_interval_wait_is_at_most_one_interval_after_a_clock_step():
    s = Schedule(load_config(None, {"camera.uri": "sim://", "schedule.mode": "interval", "schedule.interval_s": 60.0}))
    last = datetime(2025, 3, 1, 12, 0, tzinfo=timezone.utc)
    assert s.decide(last + timedelta(seconds=10), last).wait_s == pytest.approx(50)
    assert s.decide(last - timedelta(hours=1), last).wait_s == pytest.approx(60)  # was 3660 s
    # the pipeline measures the interval on the monotonic clock: wall-clock steps do not matter
    assert s.decide(last - timedelta(hours=1), last, since_last_s=10.0).wait_s == pytest.approx(50)
    assert s.decide(last + timedelta(hours=1), last, since_last_s=10.0).wait_s == pytest.approx(50)
    assert s.decide(last, last, since_last_s=61.0).wait_s == 0


def test_idle_http_connections_are_closed(monkeypatch):
    monkeypatch.setattr(daemon_http, "REQUEST_TIMEOUT_S", 0.3)
    server = HttpServer(SimpleNamespace(), "127.0.0.1:0", "")
    server.start()
    try:
        host, port = server.address.rsplit(":", 1)
        # a server that kept idle connections would leave recv blocked until the hang guard raises
        socks = [socket.create_connection((host, int(port)), timeout=patience(5)) for _ in range(5)]
        for s in socks:
            assert s.recv(100) == b""  # the server hung up on the silent client
        for s in socks:
            s.close()
    finally:
        server.close()


def test_queue_size_change_on_sighup_is_applied(tmp_path):
    pipe = _pipeline(tmp_path, **{"pipeline.queue_size": 2})
    new = load_config(None, {"camera.uri": SMALL, "output.dir": str(tmp_path / "out"), "http.listen": "",
                             "pipeline.queue_size": 5})
    pipe.apply_config(new)
    assert {q.maxsize for q in pipe.queues.values()} == {5} and pipe.pool.size == 7
    assert status_document(pipe)["queue_size"] == 5
    pipe.apply_config(load_config(None, {"camera.uri": SMALL, "output.dir": str(tmp_path / "out"),
                                         "http.listen": "", "pipeline.queue_size": 1}))
    assert {q.maxsize for q in pipe.queues.values()} == {1} and pipe.pool.size == 3
    pipe.catalog.close()
