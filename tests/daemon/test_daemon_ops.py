"""The daemon in operation (issue 4 follow-ups): SIGHUP reload, camera timeouts, the watchdog, retention by
free space, exit codes, JSON logs, and the merge/preview options shared with ``hdrcap merge``.

Each test runs ``hdrcap daemon`` as a subprocess on ≤ 160×120 simulated frames (helpers in daemon_harness.py).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.radiance_io import read_radiance
from merge_cl.tonemap import tonemap
from daemon_harness import CAM, ROOT, Daemon, assert_outputs_consistent, catalog_rows, patience

pytestmark = pytest.mark.daemon


def _written(rows):
    return [r for r in rows if r["status"] == "written"]


def _plans(d: Daemon) -> list[int]:
    """Frames per bracket, in capture order, as each ``capture_started`` event (debug log) planned them."""
    return [len(e["nominal_s"]) for e in d.events if e.get("event") == "capture_started"]


def _plans_after(d: Daemon, name: str) -> list[int]:
    """Capture order numbers of the brackets whose ``capture_started`` was logged after event ``name``."""
    at = next(i for i, e in enumerate(d.events) if e.get("event") == name)
    starts = [i for i, e in enumerate(d.events) if e.get("event") == "capture_started"]
    return [k for k, i in enumerate(starts) if i > at]


def test_sighup_reloads_config_and_keeps_it_when_the_new_one_is_bad(tmp_path):
    """A reload changes the plan of the brackets captured after it, never of those already in the queues
    (up to one per queue slot and stage, still written with the plan they were captured with), and a refused
    reload changes nothing. The test therefore waits on brackets *planned* after each SIGHUP (the debug log's
    ``capture_started`` events, in capture order) reaching the catalog, not on a count of writes."""
    cfg = tmp_path / "hdrcap.toml"
    debug = '[log]\nlevel = "debug"\n'
    d = Daemon(tmp_path, "--camera", CAM, config=debug + "[bracket]\nframes = 3\n")
    d.wait_for(lambda d: d.written() >= 1, what="first bracket")
    cfg.write_text(debug + "[bracket]\nframes = 4\n[output]\nformat = \"hdr\"\n")  # the format needs a restart
    d.proc.send_signal(signal.SIGHUP)
    d.wait_for(lambda d: any(e.get("event") == "reloaded" for e in d.events), what="reload")
    restart = [e for e in d.events if e.get("event") == "reload_needs_restart"]
    assert restart and "fmt" in restart[0]["msg"]
    d.wait_for(lambda d: sum(len(json.loads(r["nominal_s"])) == 4 for r in _written(catalog_rows(d.out))) >= 2,
               what="two brackets with the reloaded plan")
    cfg.write_text("[bracket]\nframes = 5\nfarmes = 2\n")  # a typo: the whole file is refused
    d.proc.send_signal(signal.SIGHUP)
    bad = d.wait_for(lambda d: next((e for e in d.events if e.get("event") == "reload_failed"), None),
                     what="refused reload")
    assert bad["level"] in ("warning", "error") and "bracket.farmes" in bad["msg"]
    # the first capture logged after the refusal may have taken its plan just before it; the second cannot
    after = d.wait_for(lambda d: _plans_after(d, "reload_failed")[1:], what="brackets planned after the refusal")
    d.wait_for(lambda d: len(_written(catalog_rows(d.out))) > after[0],
               what="a bracket planned after the refused reload written")
    rc, _ = d.stop()
    assert rc == 0
    counts = [len(json.loads(r["nominal_s"])) for r in _written(catalog_rows(d.out))]
    assert counts == _plans(d)[:len(counts)]  # every bracket written, in capture order, with the plan it was given
    assert counts[0] == 3 and counts[after[0]] == 4 and counts[-1] == 4 and 5 not in counts
    assert counts == sorted(counts)  # 3 … 3, 4 … 4: the new plan from one bracket on, never back
    assert not list(d.out.glob("*/*.hdr"))  # the running format stays until a restart


def test_camera_timeouts_discard_only_that_bracket_without_reopening(tmp_path):
    d = Daemon(tmp_path, "--camera", CAM + "&timeout_every=4", "--brackets", "3", "--frames", "3")
    assert d.wait_exit(40) == 0, d.events[-5:]
    rows = assert_outputs_consistent(d.out)
    assert len(_written(rows)) == 3
    timeouts = [r for r in rows if r["reason"] == "camera_timeout"]
    assert timeouts and all(r["status"] == "discarded" and "timed out" in r["error"] for r in timeouts)
    # one timeout at a time stays below max_consecutive_errors (3): the camera is kept open
    assert not any(e.get("event") in ("camera_reopened", "camera_open_failed") for e in d.events)


def test_watchdog_reports_a_stalled_stage(tmp_path):
    d = Daemon(tmp_path, "--camera", CAM + "&delay=0.6", "--frames", "3", config="[pipeline]\nstall_s = 0.5\n")
    ev = d.wait_for(lambda d: next((e for e in d.events if e.get("event") == "stage_stalled"), None),
                    what="stalled stage")
    assert ev["stage"] == "capture" and ev["level"] == "error"
    code, body = d.get("/healthz")
    assert code == 503 and b"stall" in body
    assert 'hdrcap_stage_stalled{stage="capture"} 1' in d.get("/metrics")[1].decode()
    rc, _ = d.stop()
    assert rc == 0


def test_retention_by_free_space_prunes_oldest_first(tmp_path):
    disk = tmp_path / "disk-capacity"
    config = ("[retention]\nmin_free_gb = 0.0002\nmin_free_percent = 0.0\ncheck_interval_s = 0.2\n"
              "[schedule]\nmode = \"interval\"\ninterval_s = 0.2\n")
    d = Daemon(tmp_path, "--camera", CAM, "--frames", "3", config=config, env={"HDRCAP_FAULT_DISK": str(disk)})
    d.wait_for(lambda d: d.written() >= 3, what="three brackets")
    used = sum(p.stat().st_size for p in d.out.glob("*/*"))
    disk.write_text(str(used + 200_000 - 1))  # a disk just too small for the outputs plus the 200 kB floor
    d.wait_for(lambda d: any(e.get("event") == "pruned_for_space" for e in d.events), what="pruning")
    n = d.written()
    d.wait_for(lambda d: d.written() >= n + 3, what="brackets written while pruning")
    rc, _ = d.stop()
    assert rc == 0
    written = _written(catalog_rows(d.out))
    pruned = [r["pruned_at"] is not None for r in written]
    assert any(pruned) and not all(pruned)
    assert pruned == sorted(pruned, reverse=True)  # a prefix: the oldest went first
    for r in written:
        assert Path(r["radiance_path"]).exists() == (r["pruned_at"] is None)
    free = int(disk.read_text()) - sum(p.stat().st_size for p in d.out.glob("*/*"))
    largest = max(sum(Path(p).stat().st_size for p in (r["radiance_path"], r["preview_path"]))
                  for r in written if r["pruned_at"] is None)
    assert free >= 200_000 - largest  # at most one bracket below the floor: retention runs before each write
    assert not any(e.get("event") == "capture_paused" for e in d.events)  # pruning sufficed


def test_exit_codes_camera_unopenable_3_config_error_2(tmp_path):
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "capture.cli", "daemon", "--out", str(tmp_path / "o"),
                               "--listen", "", *args], cwd=ROOT, capture_output=True, text=True, timeout=patience(60),
                              env={"HDRCAP_STORE": str(tmp_path / "none.sqlite"), "PATH": "/usr/bin:/bin"})

    for uri in (f"folder://{tmp_path / 'no-such-folder'}", "sim://?scene=nowhere", "ptpip://127.0.0.1:1"):
        p = run("--camera", uri)
        assert p.returncode == 3, (uri, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[merge]\nexposure_source = "exif"\n')
    p = run("--camera", CAM, "--config", str(cfg))
    assert p.returncode == 2 and "merge.exposure_source" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not list((tmp_path / "o").glob("*/*.exr"))


def test_json_logs_are_one_object_per_line(tmp_path):
    d = Daemon(tmp_path, "--camera", CAM + "&truncate_every=4", "--brackets", "2", "--frames", "3")
    assert d.wait_exit(40) == 0  # all its log lines read
    assert d.events and not [e for e in d.events if e.get("event") == "raw"], "a stderr line was not JSON"
    for e in d.events:
        assert isinstance(e, dict) and {"ts", "level", "logger", "event", "msg"} <= set(e)
        assert "\n" not in e["msg"]
    names = {e["event"] for e in d.events}
    assert {"started", "bracket_written", "bracket_discarded", "stopped"} <= names


def test_merge_and_preview_options_reach_the_outputs(tmp_path):
    config = ('[merge]\nweighting = "hat"\ndeghost = true\n[preview]\noperator = "drago"\n')
    d = Daemon(tmp_path, "--camera", CAM, "--brackets", "1", "--frames", "3", config=config)
    assert d.wait_exit(40) == 0, d.events[-5:]
    (row,) = _written(assert_outputs_consistent(d.out))
    rad, _ = read_radiance(row["radiance_path"])
    shown = cv2.cvtColor(cv2.imread(row["preview_path"]), cv2.COLOR_BGR2RGB).astype(np.float64)
    rad = np.ascontiguousarray(rad, dtype=np.float32)
    err_drago = np.abs(shown - tonemap(rad, "drago")).mean()
    err_reinhard = np.abs(shown - tonemap(rad, "reinhard")).mean()
    assert err_drago < 3.0 and err_drago < err_reinhard / 2


def test_python_warnings_in_json_logs_are_json_and_the_handlers_go_when_the_daemon_returns(capsys):
    """A library's ``warnings.warn`` (pyopencl turns a kernel build log into one; an AVX2 host's -Wpsabi
    notes did) reaches the daemon's log as one JSON object, not as two raw lines on stderr; teardown
    leaves the process's logging as it found it."""
    import logging
    import warnings

    from capture.daemon.logs import setup_logging, teardown_logging

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        setup_logging("json", "info")
        try:
            warnings.warn("kernel build said:\nwarning: something", UserWarning)
        finally:
            teardown_logging()
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1, lines
        rec = json.loads(lines[0])
        assert rec["event"] == "python_warning" and rec["level"] == "warning" and "something" in rec["msg"]
        assert "\n" not in rec["msg"]
        assert logging.getLogger("hdrcap").propagate and logging.getLogger("py.warnings").propagate
        assert not [h for n in ("hdrcap", "py.warnings") for h in logging.getLogger(n).handlers
                    if getattr(h, "_hdrcap_daemon", False)]
