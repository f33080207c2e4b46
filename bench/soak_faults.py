"""Fault soak of the capture daemon: every fault of the hardening suite at once, for minutes.

    .venv/bin/python bench/soak_faults.py [SECONDS=120] [HOSTILE=1000]

Runs ``hdrcap daemon`` as a subprocess on the simulated camera (320×240,
3 frames; ``timeout_every``, ``truncate_every`` and ``fail_every`` faults) with
its output folder and catalog on a real 24 MB tmpfs (``mount -t tmpfs``; a
plain temporary folder with the injected small disk of ``HDRCAP_FAULT_DISK``
where mounting is not allowed), while

* a filler file takes the tmpfs's free space for a few seconds every 20 s
  (a really full disk: ENOSPC from OpenEXR, OpenCV and SQLite);
* HOSTILE connections stay open doing nothing, and every second a dozen more
  send 98 header lines of 65 kB without the token;
* ``/healthz`` is polled every 0.2 s with the token (each transition is kept, and
  each answer's ``X-Hdrcap-Writes``: the number of the write it judged).

Then SIGTERM, and a report: brackets written, lost with their reason (the
catalog's rows), health transitions, peak RSS against the RSS before the
hostile connections (``VmHWM``/``VmRSS`` of the child), and the checks the
issue asks for — every output has its row and vice versa, no temporary file,
every bracket the daemon counted is in the catalog, ``/healthz`` 503 while
writes were failing — checked per poll against the documented rule (503
``writes failing`` exactly when the latest verdict change the log recorded
at or before the write the answer judged is ``writes_failing``; an answer
that a higher-ranked reason — stalled, stopped retrying — took is counted
apart). Not part of the test suite.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "soak-faults-token-0123456789"
CAM = "sim://?scene=checker&width=320&height=240&shake=2&timeout_every=7&truncate_every=11&fail_every=29"


def _rss_mb(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _mount(where: Path) -> bool:
    return subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(where)],
                          capture_output=True).returncode == 0


class Health:
    def __init__(self, url: str) -> None:
        self.url, self.transitions, self.samples = url, [], []
        self.stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        last = None
        t0 = time.monotonic()
        while not self.stop.is_set():
            req = urllib.request.Request(self.url + "/healthz", headers={"Authorization": f"Bearer {TOKEN}"})
            write = -1
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    code, body, write = r.status, r.read().decode().strip(), int(r.headers["X-Hdrcap-Writes"])
            except urllib.error.HTTPError as exc:
                code, body = exc.code, exc.read().decode().strip()
                write = int(exc.headers.get("X-Hdrcap-Writes", -1))
            except OSError as exc:
                code, body = 0, f"unreachable: {exc}"
            self.samples.append((time.monotonic() - t0, code, body, write))
            kind = (code, body.split(":")[0])
            if kind != last:
                self.transitions.append((round(time.monotonic() - t0, 1), code, body[:100]))
                last = kind
            self.stop.wait(0.2)


def _hostile(host: str, port: int, n: int, stop: threading.Event) -> list[socket.socket]:
    idle = []
    for _ in range(n):
        try:
            idle.append(socket.create_connection((host, port), timeout=5))
        except OSError:
            break
    line = b"X-Filler: " + b"a" * 65_000 + b"\r\n"

    def headers() -> None:
        try:
            with socket.create_connection((host, port), timeout=10) as s:
                s.sendall(b"GET /status HTTP/1.1\r\nHost: x\r\n")
                for _ in range(98):
                    s.sendall(line)
        except OSError:
            pass

    def loop() -> None:
        while not stop.is_set():
            for _ in range(12):
                threading.Thread(target=headers, daemon=True).start()
            stop.wait(1.0)

    threading.Thread(target=loop, daemon=True).start()
    return idle


def _start(tmp: Path, out: Path, real: bool) -> tuple[subprocess.Popen, list[dict], list[str]]:
    """The daemon under faults, and the lists its stderr's JSON events and other lines are read into."""
    cfg = tmp / "hdrcap.toml"
    cfg.write_text("[retention]\nmin_free_gb = 0.0\nmin_free_percent = 0.0\ncheck_interval_s = 0.5\n"
                   "[schedule]\nmode = \"interval\"\ninterval_s = 0.2\n[camera]\nmax_consecutive_errors = 3\n"
                   f"[http]\nlisten = \"127.0.0.1:0\"\ntoken = \"{TOKEN}\"\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HDRCAP_STORE": str(tmp / "none.sqlite")}
    if not real:
        (tmp / "disk").write_text(str(24_000_000))
        env["HDRCAP_FAULT_DISK"] = str(tmp / "disk")
    proc = subprocess.Popen([sys.executable, "-m", "capture.cli", "daemon", "--out", str(out), "--log-json",
                             "--camera", CAM, "--frames", "3", "--config", str(cfg)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    events: list[dict] = []
    raw_lines: list[str] = []

    def read() -> None:
        for ln in proc.stderr:
            try:
                events.append(json.loads(ln))
            except ValueError:
                raw_lines.append(ln)

    threading.Thread(target=read, daemon=True).start()
    return proc, events, raw_lines


def _cycle_disk(tmp: Path, fs: Path, real: bool, seconds: float) -> list[float]:
    """For ``seconds``: every 20 s, take all free space for 6 s; returns when each full window began."""
    t0 = time.monotonic()
    filler = fs / "filler"
    windows = []
    while time.monotonic() - t0 < seconds:
        phase = (time.monotonic() - t0) % 20
        if 8 <= phase < 14 and not filler.exists():
            if real:
                st = os.statvfs(fs)
                with open(filler, "wb") as f:
                    try:
                        f.write(b"\0" * (st.f_bavail * st.f_frsize))
                    except OSError:
                        pass
            else:
                filler.write_text("x")
                (tmp / "disk").write_text("1")
            windows.append(round(time.monotonic() - t0, 1))
        elif phase >= 14 and filler.exists():
            filler.unlink()
            if not real:
                (tmp / "disk").write_text(str(24_000_000))
        time.sleep(0.2)
    if filler.exists():
        filler.unlink()
    return windows


def _report(out: Path, events: list[dict], raw_lines: list[str], health: Health, windows: list[float],
            rss: tuple[float, float], header: str) -> None:
    db = sqlite3.connect(f"file:{out / 'catalog.sqlite'}?mode=ro", uri=True)
    rows = db.execute("SELECT status, reason, radiance_path, pruned_at FROM brackets").fetchall()
    db.close()
    stopped = next((e for e in events if e.get("event") == "stopped"), {})
    lost = Counter(f"{s}:{r}" for s, r, _, _ in rows if s != "written")
    live = {p for s, _, p, pruned in rows if s == "written" and pruned is None}
    on_disk = {str(p) for p in out.glob("*/*.exr")}
    temps = [str(p) for p in out.rglob(".*tmp*")]
    counted = stopped.get("written", 0) + stopped.get("discarded", 0) + stopped.get("dropped", 0)
    failing = [e for e in events if e.get("event") == "bracket_discarded" and e.get("reason") in
               ("disk_full", "write_failed")]
    disk_503 = [round(t, 1) for t, c, b, _ in health.samples if c == 503 and b.startswith(("writes failing", "paused"))]
    print(header)
    print(f"brackets: captured {stopped.get('captured')}, written {stopped.get('written')}, "
          f"pruned {sum(1 for r in rows if r[3])}; lost by reason {dict(lost)}")
    print(f"disk full windows at {windows} s; capture_paused {sum(e.get('event') == 'capture_paused' for e in events)}, "
          f"capture_resumed {sum(e.get('event') == 'capture_resumed' for e in events)}")
    print(f"health transitions {health.transitions}")
    print(f"RSS idle {rss[0]:.0f} MB, peak {rss[1]:.0f} MB ({rss[1] / rss[0]:.2f}x)")
    print(f"checks: every output catalogued {on_disk == live} ({len(on_disk)} files, {len(live)} live rows); "
          f"temporary files {len(temps)}; every counted bracket has its row {counted == len(rows)} "
          f"({counted} counted, {len(rows)} rows); non-JSON stderr lines {len(raw_lines)}")
    print(f"write failures {len(failing)} (at {[e['ts'][11:22] for e in failing]}); /healthz 503 for the disk "
          f"(writes failing / paused) in {len(disk_503)} of {len(health.samples)} samples, at {disk_503[:10]} s")
    _check_rule(events, health.samples)


def _failing_after(changes: list[tuple[int, bool]], write: int) -> bool:
    state = False
    for w, failing in changes:
        if w <= write:
            state = failing
    return state


def _check_rule(events: list[dict], samples: list[tuple[float, int, str, int]]) -> None:
    """Every poll's verdict against the write outcomes the log recorded up to the write it judged."""
    changes = [(e["write"], e["event"] == "writes_failing") for e in events
               if e.get("event") in ("writes_failing", "writes_recovered")]
    outranked = ("stalled", "a pipeline stage", "stopped retrying")
    agree, masked, wrong = 0, 0, []
    for t, code, body, write in samples:
        if write < 0:
            continue
        expected = _failing_after(changes, write)
        said = code == 503 and body.startswith("writes failing")
        if said == expected:
            agree += 1
        elif expected and code == 503 and body.startswith(outranked):
            masked += 1
        else:
            wrong.append((round(t, 1), code, body[:60], write, expected))
    print(f"health rule (503 'writes failing' exactly while the latest write failed): {agree} polls agree, "
          f"{masked} outranked by a higher reason, {len(wrong)} disagree {wrong[:5]}; "
          f"{len(changes)} verdict changes in the log ({sum(f for _, f in changes)} to failing), "
          f"{max((w for *_, w in samples), default=0)} writes judged")


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 120.0
    hostile = int(sys.argv[2]) if len(sys.argv) > 2 else 1000
    tmp = Path(tempfile.mkdtemp(prefix="hdrcap-soak-faults-"))
    fs = tmp / "fs"
    fs.mkdir()
    real = _mount(fs)
    try:
        return _soak(tmp, fs, real, seconds, hostile)
    finally:
        if real:
            subprocess.run(["umount", "-l", str(fs)], capture_output=True)


def _soak(tmp: Path, fs: Path, real: bool, seconds: float, hostile: int) -> int:
    out = fs / "out"
    proc, events, raw_lines = _start(tmp, out, real)
    while not any(e.get("event") == "http_listening" for e in events):
        if proc.poll() is not None:
            print("daemon exited early", raw_lines[-5:])
            return 1
        time.sleep(0.1)
    address = next(e["address"] for e in events if e.get("event") == "http_listening")
    host, port = address.rsplit(":", 1)
    while sum(e.get("event") == "bracket_written" for e in events) < 3:
        time.sleep(0.2)
    idle_rss = _rss_mb(proc.pid, "VmRSS")
    health = Health(f"http://{address}")
    stop = threading.Event()
    idle = _hostile(host, int(port), hostile, stop)
    windows = _cycle_disk(tmp, fs, real, seconds)
    peak_rss = _rss_mb(proc.pid, "VmHWM")
    stop.set()
    health.stop.set()
    for s in idle:
        s.close()
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(60)
    time.sleep(0.5)
    _report(out, events, raw_lines, health, windows, (idle_rss, peak_rss),
            f"mode: {'real tmpfs 24 MB' if real else 'injected small disk (no mount allowed)'}; {seconds:g} s, "
            f"{len(idle)} idle hostile connections + 12 header floods/s; exit {rc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
