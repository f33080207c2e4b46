"""A damaged calibration store (issue 16, case 7): one overwritten page is reported as damage by every command,
``calibrate`` writes nothing into it, the daemon runs on with what it can read and says so, and records that
name a missing row are reported instead of hidden.

The damage is real: a page of a real store overwritten in place, found by SQLite's own ``quick_check``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.curve import ResponseCurve
from calib.store import CalibrationStore, CameraKey, StoreDamaged
from daemon_harness import CAM, ROOT, patience

PAGE = 4096
CAMERA = "hdrcap/SimCam/SIM-0000"


def _store(path: Path, n: int = 32) -> Path:
    z = np.maximum(np.arange(256), 0.5) / 255.0
    with CalibrationStore(path) as st:
        for i in range(n):
            st.add_curve(CameraKey.parse(CAMERA), ResponseCurve(
                inverse=np.tile(z ** (2.0 + i / 100), (3, 1)), method="test", residual=0.0,
                unconstrained=np.zeros((3, 256), bool)))
    return path


def _damaged(tmp_path: Path, opens: bool) -> Path:
    """A copy of a 32-curve store with one page overwritten: one that SQLite still opens and ``quick_check``
    flags (``opens``), or one whose damage stops the first read."""
    good = _store(tmp_path / "good.sqlite")
    bad = tmp_path / "store.sqlite"
    for page in range(2, good.stat().st_size // PAGE):
        shutil.copy(good, bad)
        with open(bad, "r+b") as f:
            f.seek((page - 1) * PAGE)
            f.write(b"\xa5" * PAGE)
        db = sqlite3.connect(bad)
        try:
            ok = db.execute("PRAGMA quick_check").fetchone()[0]
            if opens and ok != "ok":
                return bad
        except sqlite3.DatabaseError:
            if not opens:
                return bad
        finally:
            db.close()
    raise AssertionError("no page of the store gives the damage wanted")


def _cli(*argv: object, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    e = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "capture.cli", *map(str, argv)], cwd=ROOT, env=e,
                          capture_output=True, text=True, timeout=patience(timeout))


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.mark.parametrize("opens", [True, False])
def test_every_command_reports_a_damaged_store_as_damaged(tmp_path, opens):
    bad = _damaged(tmp_path, opens)
    before = _digest(bad)
    frames = []
    for i, v in enumerate((40, 120, 220)):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), np.full((48, 64, 3), v, np.uint8))
        frames.append(p)
    runs = {
        "curves list": _cli("curves", "--store", bad, "list"),
        "calibrate": _cli("calibrate", "--from", *frames, "--times", "1/250", "1/60", "1/15", "--camera-id", CAMERA,
                          "--store", bad),
        "merge": _cli("merge", *frames, "--times", "1/250", "1/60", "1/15", "--camera-id", CAMERA, "--store", bad,
                      "-o", tmp_path / "o.exr"),
    }
    for what, p in runs.items():
        assert p.returncode != 0, (what, p.stdout, p.stderr)
        assert "damaged" in p.stderr and str(bad) in p.stderr and "Traceback" not in p.stderr, (what, p.stderr)
    assert _digest(bad) == before  # calibrate wrote nothing into it
    assert not (tmp_path / "o.exr").exists()


def test_a_writable_open_of_a_damaged_store_is_refused(tmp_path):
    bad = _damaged(tmp_path, True)
    with pytest.raises(StoreDamaged, match="quick_check"):
        CalibrationStore(bad)
    with pytest.raises(StoreDamaged):
        CalibrationStore(bad, readonly=True)
    with CalibrationStore(bad, readonly=True, allow_damaged=True) as st:
        assert st.damage
    with CalibrationStore(tmp_path / "good.sqlite", readonly=True) as st:
        assert st.damage is None and len(st.list_curves()) == 32


@pytest.mark.daemon
def test_the_daemon_runs_on_a_damaged_store_and_says_so(tmp_path):
    bad = _damaged(tmp_path, True)
    p = _cli("daemon", "--out", tmp_path / "out", "--camera", CAM, "--frames", "3", "--brackets", "1",
             "--log-json", "--listen", "", env={"HDRCAP_STORE": str(bad)}, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    events = [json.loads(ln) for ln in p.stderr.splitlines() if ln.startswith("{")]
    damaged = [e for e in events if e["event"] == "store_damaged"]
    assert damaged and str(bad) in damaged[0]["msg"] and damaged[0]["level"] == "error"
    assert any(e["event"] == "bracket_written" for e in events)


def test_a_curve_whose_camera_row_is_missing_is_reported(tmp_path, caplog):
    store = _store(tmp_path / "s.sqlite", n=2)
    db = sqlite3.connect(store)
    db.execute("INSERT INTO cameras (make, model, serial) VALUES ('Other', 'Cam', '1')")
    other = db.execute("SELECT id FROM cameras WHERE make = 'Other'").fetchone()[0]
    db.execute("UPDATE curves SET camera_id = ? WHERE id = 2", (other,))
    db.execute("DELETE FROM cameras WHERE id = ?", (other,))  # foreign keys are off in this connection
    db.commit()
    db.close()
    with CalibrationStore(store, readonly=True) as st:
        assert st.dangling() == ["curves record 2 names a missing cameras row"]
        with caplog.at_level("WARNING", logger="hdrcap.calib.store"):
            assert [c.id for c in st.list_curves()] == [1]
    assert "curves record 2 names a missing cameras row" in caplog.text
    p = _cli("curves", "--store", store, "list")
    assert p.returncode == 0 and "curves record 2 names a missing cameras row" in p.stderr, p.stderr
