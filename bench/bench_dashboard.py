"""The web page's cost: first-load size and time on loopback, and the daemon's CPU with one browser open.

Runs ``hdrcap daemon`` (simulated camera) as a subprocess, waits for its first bracket, then:

* the first load's requests served one after another (the daemon's part of a first load);
* first load in headless Chromium: bytes of every response (Resource Timing ``transferSize``, W3C)
  and the time to the ``load`` event (Navigation Timing), over a few fresh loads;
* the daemon's CPU share (``/proc/<pid>/stat`` utime + stime over wall time) for ``--seconds``
  with no browser, then for as long with the page open and polling.

With ``--interval`` large the daemon is idle after its first bracket, so the difference is the
page alone; with a small one it also re-reads the map, curve and drift after each bracket.
Usage: ``python bench/bench_dashboard.py [--interval S] [--seconds S]``.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from selenium import webdriver
from selenium.webdriver.chrome.service import Service

ROOT = Path(__file__).resolve().parents[1]


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _share(pid: int, seconds: float) -> float:
    c0, t0 = _cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return (_cpu_s(pid) - c0) / (time.monotonic() - t0)


_FIRST_LOAD = ("/", "/ui/static/dashboard.js", "/ui/static/dashboard.css", "/ui/static/icon.svg", "/ui/state.json",
               "/ui/map.json", "/ui/curve.json", "/ui/drift.json", "/ui/brackets.json?limit=20", "/latest.jpg")


def _server_ms(address: str) -> float:
    """Wall time of the first load's requests one after another on one connection, ms: the
    daemon's part of a first load, without the browser's own work."""
    host, port = address.rsplit(":", 1)
    c = http.client.HTTPConnection(host, int(port), timeout=10)
    t0 = time.perf_counter()
    for path in _FIRST_LOAD:
        c.request("GET", path)
        r = c.getresponse()
        r.read()
        assert r.status == 200, (path, r.status)
    c.close()
    return 1000 * (time.perf_counter() - t0)


def _browser() -> webdriver.Chrome:
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1280,1600"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)


_LOAD = """
const nav = performance.getEntriesByType('navigation')[0];
const res = performance.getEntriesByType('resource');
return {load_ms: nav.loadEventEnd - nav.startTime, html: nav.transferSize,
        resources: res.map(r => [r.name.replace(location.origin, ''), r.transferSize])};
"""


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--interval", type=float, default=3600.0)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--camera", default="sim://?scene=window&seed=1&curve=filmic&shake=6")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hdrcap-dash-"))
    cmd = [sys.executable, "-m", "capture.cli", "daemon", "--camera", args.camera, "--out", str(tmp / "out"),
           "--frames", "5", "--interval", str(args.interval), "--listen", "127.0.0.1:0", "--log-json"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HDRCAP_STORE": str(tmp / "no-store.sqlite")}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        url = None
        for line in proc.stderr:
            ev = json.loads(line) if line.startswith("{") else {}
            if ev.get("event") == "http_listening":
                url = f"http://{ev['address']}/"
            if ev.get("event") == "bracket_written":
                break
        assert url, "the daemon did not listen"
        served = sorted(_server_ms(url[len("http://"):-1]) for _ in range(5))
        print(f"first load's {len(_FIRST_LOAD)} requests served in {[round(x, 1) for x in served]} ms (5 runs)")
        drv = _browser()
        try:
            loads = []
            for _ in range(5):
                drv.get("about:blank")
                drv.get(url)
                time.sleep(1.5)  # the first poll and its documents
                loads.append(drv.execute_script(_LOAD))
            floor = []  # the same browser loading the daemon's one-line /healthz: its own cost on this machine
            for _ in range(5):
                drv.get("about:blank")
                drv.get(url + "healthz")
                floor.append(drv.execute_script("const n = performance.getEntriesByType('navigation')[0];"
                                                "return n.loadEventEnd - n.startTime;"))
            print(f"peer: load event of /healthz (one line of text) {sorted(round(x) for x in floor)} ms (5 loads)")
            for ld in loads:
                ld["bytes"] = ld["html"] + sum(n for _, n in ld["resources"])
            best = min(loads, key=lambda x: x["load_ms"])
            print(f"first load: {best['bytes'] / 1000:.1f} kB in {len(best['resources']) + 1} responses; "
                  f"load event {sorted(round(x['load_ms']) for x in loads)} ms (5 loads)")
            for name, n in sorted(best["resources"], key=lambda r: -r[1]):
                print(f"  {n:7d} B  {name}")
            drv.get("about:blank")
            idle = _share(proc.pid, args.seconds)
            drv.get(url)
            time.sleep(2.0)
            open_ = _share(proc.pid, args.seconds)
        finally:
            drv.quit()
        print(f"daemon CPU over {args.seconds:.0f} s (interval {args.interval:g} s): no browser {100 * idle:.2f} %, "
              f"page open {100 * open_:.2f} % of one core (difference {100 * (open_ - idle):+.2f} %)")
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
