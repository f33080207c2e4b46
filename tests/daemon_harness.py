"""``hdrcap daemon`` as a real subprocess for the tests, and the checks its outputs must pass.

Waiting rule (house rule: tests never depend on timing or machine load): a test
waits on what the daemon reports — its JSON log events, catalog rows, files —
never for a fixed time. Every wait still has a deadline, but only as a hang
guard: :func:`patience` scales it by ``HDRCAP_TEST_TIMEOUT_SCALE`` (default
:data:`DEFAULT_TIMEOUT_SCALE`), so a machine loaded far beyond its cores
reports slow tests, not failed ones, and a genuine hang still ends the test.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from capture.radiance_io import read_radiance

ROOT = Path(__file__).resolve().parents[1]
CAM = "sim://?scene=checker&width=160&height=120&shake=2"

#: How many times longer than on an idle machine a wait may take before it counts as a hang.
DEFAULT_TIMEOUT_SCALE = 10.0


def patience(seconds: float) -> float:
    """A hang guard of ``seconds`` (what an idle two-core machine comfortably needs), scaled for load."""
    raw = os.environ.get("HDRCAP_TEST_TIMEOUT_SCALE", "")
    try:
        scale = float(raw) if raw else DEFAULT_TIMEOUT_SCALE
    except ValueError:
        raise ValueError(f"HDRCAP_TEST_TIMEOUT_SCALE: not a number: {raw!r}") from None
    if not scale > 0:
        raise ValueError(f"HDRCAP_TEST_TIMEOUT_SCALE: must be > 0, got {raw!r}")
    return seconds * scale


class Daemon:
    """``hdrcap daemon`` in a subprocess with JSON logs; collects its log events."""

    spawned: list[subprocess.Popen] = []

    def __init__(self, tmp: Path, *args: str, config: str | None = None, env: dict[str, str] | None = None):
        self.out = tmp / "out"
        cmd = [sys.executable, "-m", "capture.cli", "daemon", "--out", str(self.out), "--log-json",
               "--listen", "127.0.0.1:0", *args]
        # the tests' own schedule and bracket, unless a test sets them: brackets one after the other, 5 frames
        # (the daemon's defaults are for an unattended camera: one 7-frame bracket a minute)
        if "--interval" not in args and "[schedule]" not in (config or ""):
            cmd += ["--interval", "0"]
        if "--frames" not in args and "frames" not in (config or ""):
            cmd += ["--frames", "5"]
        if config is not None:
            cfg = tmp / "hdrcap.toml"
            cfg.write_text(config)
            cmd += ["--config", str(cfg)]
        e = {**os.environ, "HDRCAP_STORE": str(tmp / "no-store.sqlite"), **(env or {})}
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        Daemon.spawned.append(self.proc)  # killed after the test if still running (conftest)
        self.events: list[dict] = []
        self.stdout: list[str] = []
        self._lock = threading.RLock()  # held around predicates, which may call count()
        self._readers = [threading.Thread(target=self._read_err, daemon=True),
                         threading.Thread(target=self._read_out, daemon=True)]
        for t in self._readers:
            t.start()

    def _read_err(self) -> None:
        for line in self.proc.stderr:
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                ev = {"event": "raw", "msg": line.rstrip()}
            with self._lock:
                self.events.append(ev)

    def _read_out(self) -> None:
        for line in self.proc.stdout:
            with self._lock:
                self.stdout.append(line)

    def wait_for(self, pred: Callable[["Daemon"], Any], timeout: float = 20.0, what: str = "condition") -> Any:
        """``pred(self)``'s first truthy value; fails if the daemon exits first or the hang guard passes."""
        deadline = time.monotonic() + patience(timeout)
        while time.monotonic() < deadline:
            exited = self.proc.poll() is not None
            if exited:
                self._drain()  # every line the daemon wrote before exiting is in self.events
            with self._lock:
                got = pred(self)
            if got:
                return got
            if exited:
                raise AssertionError(f"daemon exited ({self.proc.returncode}) before {what}: {self.events[-5:]}")
            time.sleep(0.05)
        raise AssertionError(f"no {what} within the hang guard ({patience(timeout):g} s); last events {self.events[-5:]}")

    def wait_exit(self, timeout: float = 40.0) -> int:
        """The daemon's exit status once it exits by itself, with all its log lines read."""
        rc = self.proc.wait(patience(timeout))
        self._drain()
        return rc

    def _drain(self) -> None:
        """Wait for the readers to reach EOF (the process has exited: its pipes close)."""
        for t in self._readers:
            t.join(patience(5.0))

    def count(self, name: str) -> int:
        with self._lock:
            return sum(1 for e in self.events if e.get("event") == name)

    def written(self) -> int:
        return self.count("bracket_written")

    @property
    def url(self) -> str:
        ev = self.wait_for(lambda d: next((e for e in d.events if e.get("event") == "http_listening"), None),
                           what="HTTP")
        return f"http://{ev['address']}"

    def get(self, path: str, token: str | None = None) -> tuple[int, bytes]:
        req = urllib.request.Request(self.url + path)
        if token:
            req.add_header("Authorization", f"Bearer {token}")
        try:
            with urllib.request.urlopen(req, timeout=patience(5.0)) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read()

    def healthz(self) -> tuple[int, str, int]:
        """``/healthz``: (status, body, the number of the latest write it judged: ``X-Hdrcap-Writes``)."""
        try:
            with urllib.request.urlopen(self.url + "/healthz", timeout=patience(5.0)) as r:
                return r.status, r.read().decode(), int(r.headers["X-Hdrcap-Writes"])
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode(), int(exc.headers["X-Hdrcap-Writes"])

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 8.0) -> tuple[int, float]:
        """Signal the daemon; its exit status (all its log lines read) and the seconds it took — the latter
        for messages only: a test asserts what the daemon did (events, rows), never how long it took."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.wait_exit(timeout), time.monotonic() - t0


def catalog_rows(out: Path) -> list[dict]:
    db = sqlite3.connect(f"file:{out / 'catalog.sqlite'}?mode=ro", uri=True)
    db.row_factory = sqlite3.Row
    try:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        return [dict(r) for r in db.execute("SELECT * FROM brackets ORDER BY id")]
    finally:
        db.close()


def assert_outputs_consistent(out: Path) -> list[dict]:
    """No temporary files; every output on disk is a readable, catalogued, written bracket and vice versa."""
    assert not [p for p in out.rglob(".*") if ".tmp" in p.name], "temporary files left behind"
    rows = catalog_rows(out)
    written = [r for r in rows if r["status"] == "written"]
    on_disk = {str(p) for p in out.glob("*/*.exr")}
    assert on_disk == {r["radiance_path"] for r in written}
    assert {str(p) for p in out.glob("*/*.jpg")} == {r["preview_path"] for r in written}
    for r in written:
        rad, meta = read_radiance(r["radiance_path"])
        assert rad.shape == (120, 160, 3) and np.all(np.isfinite(rad)) and rad.min() > 0
        assert len(json.loads(r["true_s"])) == 3 and len(json.loads(r["nominal_s"])) == 3
        assert cv2.imread(r["preview_path"]).shape == (120, 160, 3)
    return rows
