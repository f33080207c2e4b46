"""A disk that is really full, and writes that fail for other reasons (issue 16, cases 1 and 2).

The daemon runs as a subprocess with its output (catalog included) on a small real tmpfs, filled by a file
the daemon does not own; where the machine does not allow ``mount -t tmpfs`` (not root, a container
without the capability) those tests skip. The classification itself is tested on the libraries' own
errors: SQLite's ``SQLITE_FULL`` (``max_page_count``) and OpenEXR's message from a write to a full tmpfs.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import threading
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest

from capture.daemon.catalog import Catalog, CatalogError
from capture.daemon.write_health import RowBacklog, WriteHealth, out_of_space
from capture.radiance_io import RadianceFileError, write_radiance
from daemon_harness import CAM, Daemon, catalog_rows

CONFIG = ("[retention]\nmin_free_gb = 0.0\nmin_free_percent = 0.0\ncheck_interval_s = 0.2\n"
          "[schedule]\nmode = \"interval\"\ninterval_s = 0.1\n")


@pytest.fixture
def tmpfs(tmp_path):
    """A fresh 6 MB tmpfs (unmounted afterwards), or skip where mounting is not allowed."""
    where = tmp_path / f"fs-{uuid.uuid4().hex[:8]}"
    where.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(where)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip() or p.returncode}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _fill(fs: Path, leave: int) -> Path:
    """A file (not the daemon's) that leaves about ``leave`` bytes free on ``fs``."""
    filler = fs / "filler"
    free = os.statvfs(fs).f_bavail * os.statvfs(fs).f_frsize
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, free - leave))
    return filler


def test_sqlite_full_is_out_of_space_and_the_catalog_error_says_so(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite")
    cat._db.execute("PRAGMA max_page_count = 12")  # SQLite's own SQLITE_FULL once the file would grow
    with pytest.raises(CatalogError) as info:
        for i in range(2000):
            cat.add({"captured_at": f"t{i}", "camera": "c" * 2000, "status": "written"})
    assert out_of_space(info.value)
    db = sqlite3.connect(":memory:")
    db.execute("CREATE TABLE t (x)")
    db.execute("PRAGMA max_page_count = 2")
    with pytest.raises(sqlite3.OperationalError) as raw:
        for _ in range(100):
            db.execute("INSERT INTO t VALUES (?)", (b"x" * 3000,))
    assert out_of_space(raw.value)
    assert not out_of_space(OSError(24, "Too many open files")) and not out_of_space(ValueError("bad pixels"))


def test_openexr_out_of_space_on_a_full_tmpfs_is_classified(tmpfs):
    _fill(tmpfs, 4096)
    with pytest.raises(RadianceFileError) as info:
        write_radiance(tmpfs / "x.exr", np.random.default_rng(0).random((300, 400, 3), np.float32))
    assert not isinstance(info.value.__cause__, OSError)  # OpenEXR's own exception, errno only in its text
    assert out_of_space(info.value)
    assert not list(tmpfs.glob("*.exr")) and not list(tmpfs.glob(".*tmp*"))


def test_write_health_is_failing_exactly_while_the_latest_write_failed():
    h = WriteHealth(window=4)
    assert h.failing is None
    h.ok()
    h.failed("x.exr: cannot write (Too many open files)\nsecond line")
    assert h.failing == "1 of the last 2 writes failed; last: x.exr: cannot write (Too many open files)"
    h.failed("y")
    assert h.failing.startswith("2 of the last 3")
    h.ok()
    assert h.failing is None


def test_row_backlog_commits_in_order_once_the_catalog_takes_rows(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite")
    backlog = RowBacklog()
    refused = []

    def full(row):
        refused.append(row["captured_at"])
        raise CatalogError("database or disk is full")

    for i in range(3):
        backlog.keep({"captured_at": f"2026-01-01T00:00:0{i}", "camera": "c", "status": "discarded"})
    assert not backlog.flush(full) and len(backlog) == 3 and refused == ["2026-01-01T00:00:00"]
    assert backlog.flush(cat.add) and len(backlog) == 0
    assert [r[0] for r in cat._db.execute("SELECT captured_at FROM brackets ORDER BY id")] == \
        [f"2026-01-01T00:00:0{i}" for i in range(3)]


class _HealthPoller:
    """``/healthz`` codes of a running daemon, sampled until stopped."""

    def __init__(self, d: Daemon) -> None:
        self.d, self.codes, self.bodies = d, [], []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                code, body = self.d.get("/healthz")
                self.codes.append(code)
                self.bodies.append(body.decode())
            except OSError:
                pass
            self._stop.wait(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._t.join(10)


def _summary(d: Daemon) -> dict:
    return next(e for e in d.events if e.get("event") == "stopped")


@pytest.mark.daemon
def test_a_really_full_disk_pauses_prunes_resumes_and_loses_no_catalog_row(tmpfs):
    """The pause itself may last less than one poll, so no answer is required to have caught it (that
    ``/healthz`` is 503 while paused is tested where the pause lasts until the test ends it,
    ``tests/daemon/test_daemon.py``); every answer sampled must name the disk if it is not 200, and once the
    filler is gone and a bracket more is written the answer is 200."""
    out = tmpfs / "out"
    d = Daemon(tmpfs, "--camera", CAM, "--frames", "3", config=CONFIG)
    d.wait_for(lambda d: d.written() >= 3, timeout=60, what="three brackets")
    poll = _HealthPoller(d)
    filler = _fill(tmpfs, 900_000)  # room for a few more brackets and the catalog's journal, then really full
    d.wait_for(lambda d: any(e.get("event") == "capture_resumed" for e in d.events), timeout=60,
               what="pause and resume")
    n = d.written()
    d.wait_for(lambda d: d.written() >= n + 5, timeout=60, what="brackets after resuming")
    poll.stop()
    filler.unlink()  # the operator makes room: no later pause can come
    n = d.written()
    d.wait_for(lambda d: d.written() >= n + 1 and d.count("capture_paused") == d.count("capture_resumed"),
               timeout=60, what="a bracket after the filler went")
    code, body, _ = d.healthz()
    rc, _ = d.stop()
    assert rc == 0
    names = [e.get("event") for e in d.events]
    assert "capture_paused" in names and "pruned_for_space" in names
    full = [e for e in d.events if e.get("event") == "bracket_discarded" and e["reason"] != "shutdown"]
    assert full and all(e["reason"] == "disk_full" for e in full), [(e["reason"], e["error"]) for e in full]
    assert all(c == 200 or b.startswith(("writes failing", "paused")) for c, b in zip(poll.codes, poll.bodies)), \
        sorted(set(zip(poll.codes, poll.bodies)))
    assert (code, body) == (200, "ok\n"), (code, body)
    s = _summary(d)
    rows = catalog_rows(out)
    assert len(rows) == s["written"] + s["discarded"] + s["dropped"]  # every bracket has its row
    live = {r["radiance_path"] for r in rows if r["status"] == "written" and r["pruned_at"] is None}
    assert {str(p) for p in out.glob("*/*.exr")} == live
    assert not list(out.rglob(".*tmp*"))


@pytest.mark.daemon
def test_failed_writes_of_any_kind_reach_health(tmp_path):
    d = Daemon(tmp_path, "--camera", CAM, "--frames", "3", config=CONFIG)
    d.wait_for(lambda d: d.written() >= 2, timeout=60, what="two brackets")
    assert d.get("/healthz")[0] == 200
    today = datetime.now(timezone.utc).date()
    blocked = [d.out / str(day) for day in (today, today + timedelta(days=1))]
    for folder in blocked:  # a file where the dated folder goes: every write fails, the disk is not full
        if folder.is_dir():
            folder.rename(folder.with_name(folder.name + ".moved"))
        folder.write_text("not a folder")
    d.wait_for(lambda d: any(e.get("reason") == "write_failed" for e in d.events), timeout=30,
               what="a failed write")
    code, body = d.get("/healthz")
    assert code == 503 and body.startswith(b"writes failing"), body
    for folder in blocked:
        folder.unlink()
    n = d.written()
    d.wait_for(lambda d: d.written() >= n + 2, timeout=60, what="brackets after the folder came back")
    assert d.get("/healthz")[0] == 200
    rc, _ = d.stop()
    assert rc == 0
    s = _summary(d)
    assert len(catalog_rows(d.out)) == s["written"] + s["discarded"] + s["dropped"]
    assert not any(e.get("event") == "capture_paused" for e in d.events)


def write_outcomes(d: Daemon) -> int:
    """Write outcomes the daemon has logged so far: brackets written, or discarded because a write failed."""
    return sum(1 for e in d.events if e.get("event") == "bracket_written"
               or (e.get("event") == "bracket_discarded" and e.get("reason") in ("write_failed", "disk_full")))


def failing_after(events: list[dict], write: int) -> bool:
    """The documented rule, from the log alone: failing after write number ``write`` iff the latest verdict
    change at or before it is ``writes_failing``."""
    state = False
    for e in events:
        if e.get("event") in ("writes_failing", "writes_recovered") and e["write"] <= write:
            state = e["event"] == "writes_failing"
    return state


@pytest.mark.daemon
def test_healthz_is_503_exactly_while_the_latest_write_failed(tmp_path):
    """Every answer is checked against the write it judged (its ``X-Hdrcap-Writes`` number) and the verdict
    changes the log recorded: no sampling, no timing. The writes fail for real (a file where the dated folder
    goes), then succeed again."""
    d = Daemon(tmp_path, "--camera", CAM, "--frames", "3", config=CONFIG)
    polls: list[tuple[int, str, int]] = []

    def poll_through(k: int, what: str, pred=lambda d: True) -> None:
        """Poll /healthz after each of the next ``k`` write outcomes in the log (until ``pred`` too)."""
        for _ in range(k):
            seen = write_outcomes(d)
            d.wait_for(lambda d: write_outcomes(d) > seen and pred(d), timeout=60, what=what)
            polls.append(d.healthz())

    poll_through(2, "brackets written")
    today = datetime.now(timezone.utc).date()
    blocked = [d.out / str(day) for day in (today, today + timedelta(days=1))]
    for folder in blocked:
        if folder.is_dir():
            folder.rename(folder.with_name(folder.name + ".moved"))
        folder.write_text("not a folder")
    poll_through(3, "failed writes", lambda d: d.count("writes_failing") >= 1)
    for folder in blocked:
        folder.unlink()
    poll_through(3, "writes after the folder came back", lambda d: d.count("writes_recovered") >= 1)
    rc, _ = d.stop()
    assert rc == 0
    changes = [(e["event"], e["write"]) for e in d.events if e.get("event") in ("writes_failing", "writes_recovered")]
    assert [c[0] for c in changes] == ["writes_failing", "writes_recovered"], changes
    for code, body, write in polls:
        failing = failing_after(d.events, write)
        assert code == (503 if failing else 200), (code, body, write, changes)
        assert body.startswith("writes failing: ") == failing, body
    assert {failing_after(d.events, w) for _, _, w in polls} == {True, False}  # both states were judged
