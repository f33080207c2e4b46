"""Soak run of the capture daemon: sustained brackets/s, peak memory, drops, per-stage durations.

    .venv/bin/python bench/soak.py [SECONDS=180] [WIDTHxHEIGHT=4000x3000] [FRAMES=5] [cache|render] [DELAY=0]

Runs ``hdrcap daemon`` as a subprocess on the simulated camera (12 MP, 5-frame
brackets by default) for SECONDS, then SIGTERM. A paced camera (``DELAY`` > 0) runs with
``pipeline.on_full = "drop_oldest"``, so a stage that cannot keep up with the camera shows as dropped
brackets; an unpaced one (the default) with ``on_full = "wait"``, so the camera is held back to the
pipeline's pace and the brackets written per second are what the daemon sustains (a flat-out camera under
``drop_oldest`` would spend the cores on brackets only to drop them). Reports what the daemon's final ``stopped`` event
and its catalog say, the child's peak RSS (``getrusage``), and — measured in
the same run on one bracket of the same size — OpenCV's ``MergeDebevec`` time
as the yardstick for the merge stage. Not part of the test suite.

By default the simulated camera runs with ``cache=1``: each exposure is
rendered once and its pixels copied afterwards, so the soak measures the
daemon, not the simulator (rendering a 12 MP frame — scene, shot noise,
response — takes 2–5 s on two cores, 10–25 s per 5-frame bracket, which
would make the test camera the bottleneck). ``render`` renders every frame.
"Cached frames" means no re-rendering and no pacing: the camera hands out a
copy of each exposure's frame as a driver hands out a fresh buffer. ``DELAY``
(5th argument, seconds per frame) adds a real camera's exposure, readout and
transfer time; the soak then says whether the daemon keeps up with that camera.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def opencv_merge_s(width: int, height: int, frames: int) -> float:
    from capture.bracket import capture_bracket, plan_bracket
    from capture.cameras.sim import SimCamera

    cam = SimCamera(scene="window", width=width, height=height)
    b = capture_bracket(cam, plan_bracket(1 / 60, 2.0, frames, cam.supported_exposures_s()))
    imgs = [np.ascontiguousarray(p[..., ::-1]) for p in b.pixels]
    times = b.times_s.astype(np.float32)
    resp = np.ascontiguousarray(cam.truth.inverse_response.T[:, ::-1].reshape(256, 1, 3), dtype=np.float32)
    merge = cv2.createMergeDebevec()
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        merge.process(imgs, times, resp)
        best = min(best, time.perf_counter() - t0)
    return best


def steady_state(written: list[dict]) -> tuple[float, int, dict[str, float]] | None:
    """(brackets/s, brackets counted, mean seconds per stage) from the ``bracket_written`` events after
    the first: the rate between the first and the last write, the stages' means over the later brackets."""
    if len(written) < 3:
        return None
    ts = [datetime.fromisoformat(e["ts"]).timestamp() for e in written]
    later = [json.loads(e["stage_s"]) for e in written[1:]]
    means = {k: sum(s.get(k, 0.0) for s in later) / len(later) for k in later[0]}
    return (len(written) - 1) / (ts[-1] - ts[0]), len(written) - 1, means


#: Width of the windows the written brackets are counted in (a rate that sags during the run shows there).
WINDOW_S = 20.0


def per_window(events: list[dict], t0: float, wall: float) -> list[int]:
    """Brackets written in each ``WINDOW_S`` of the run (``t0``: the run's start, epoch seconds)."""
    counts = [0] * max(1, int(-(-wall // WINDOW_S)))
    for e in events:
        if e.get("event") == "bracket_written":
            i = int((datetime.fromisoformat(e["ts"]).timestamp() - t0) // WINDOW_S)
            counts[min(max(i, 0), len(counts) - 1)] += 1
    return counts


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 180.0
    w, h = (int(v) for v in (sys.argv[2] if len(sys.argv) > 2 else "4000x3000").split("x"))
    frames = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    cache = (sys.argv[4] if len(sys.argv) > 4 else "cache") != "render"
    delay = float(sys.argv[5]) if len(sys.argv) > 5 else 0.0
    on_full = "drop_oldest" if delay > 0 else "wait"
    with tempfile.TemporaryDirectory(prefix="hdrcap-soak-") as tmp:
        cfg = Path(tmp) / "soak.toml"
        cfg.write_text(f'[pipeline]\non_full = "{on_full}"\n[retention]\nmin_free_gb = 0.5\nmin_free_percent = 0.0\n')
        cmd = [sys.executable, "-m", "capture.cli", "daemon", "--config", str(cfg), "--camera",
               f"sim://?scene=window&seed=1&curve=filmic&shake=6&width={w}&height={h}&cache={int(cache)}&delay={delay:g}",
               "--out", f"{tmp}/out",
               "--frames", str(frames), "--interval", "0", "--log-json", "--listen", "127.0.0.1:0"]
        env = {**os.environ, "HDRCAP_STORE": f"{tmp}/none.sqlite"}
        load0 = os.getloadavg()[0]
        # the log goes to a file, not a pipe read only at the end: a full pipe (64 KB of JSON lines) would block
        # the daemon's next log call and stall every stage behind it
        log_file = open(Path(tmp) / "daemon.log", "w+")
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log_file, text=True)
        t0, t_wall0 = time.monotonic(), time.time()
        time.sleep(seconds)
        proc.send_signal(signal.SIGTERM)
        t_stop = time.monotonic()
        proc.wait(timeout=120)
        log_file.seek(0)
        err = log_file.read()
        log_file.close()
        stop_s = time.monotonic() - t_stop
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        events = [json.loads(l) for l in err.splitlines() if l.startswith("{")]
        summary = next((e for e in events if e.get("event") == "stopped"), None)
        if summary is None or proc.returncode != 0:
            print(err[-2000:])
            print(f"daemon exited {proc.returncode} without a summary")
            return 1
        db = sqlite3.connect(f"{tmp}/out/catalog.sqlite")
        statuses = dict(db.execute("SELECT status, COUNT(*) FROM brackets GROUP BY status").fetchall())
        cols = {r[1] for r in db.execute("PRAGMA table_info(brackets)")}
        reasons = (dict(db.execute("SELECT reason, COUNT(*) FROM brackets WHERE status != 'written' GROUP BY reason"))
                   if "reason" in cols else {})
        db.close()
    steady = steady_state([e for e in events if e.get("event") == "bracket_written"])
    cv_s = opencv_merge_s(w, h, frames)
    wall = t_stop - t0
    written = summary["written"]
    print(f"soak: {w}x{h} ({w * h / 1e6:.1f} MP), {frames} frames/bracket, {wall:.0f} s, on_full={on_full}, "
          f"sim camera {'cached frames' if cache else 'rendering every frame'}, {delay:g} s per frame extra; "
          f"load {load0:.1f} → {os.getloadavg()[0]:.1f} (1-min average), {os.cpu_count()} CPUs")
    print(f"  brackets written {written}, dropped {summary['dropped']}, discarded {summary['discarded']} "
          f"(catalog: {statuses}); {written / wall:.3f} brackets/s over the whole run")
    print(f"  peak RSS {peak_mb:.0f} MB; SIGTERM → exit {stop_s:.1f} s, exit code {proc.returncode}")
    if reasons:
        print(f"  not written, by reason: {reasons}")
    print(f"  written per {WINDOW_S:.0f} s of the run: {' '.join(map(str, per_window(events, t_wall0, wall)))}")
    if steady is None:
        print("  fewer than three brackets written: no steady state to report (run longer)")
        return 1
    rate, n, means = steady
    # a bracket's own record is made while it is written, before its write time is known: the write
    # stage's mean is the daemon's over every bracket (the first one's write is like the others)
    means["write"] = summary["stages"].get("write", {}).get("mean_s", float("nan"))
    print(f"  sustained {rate:.3f} brackets/s: brackets 2..{n + 1}, from the first bracket written to the last "
          "(the first bracket renders the camera's frames and fits the run's curve and noise model)")
    print("  per-stage mean seconds per bracket over those brackets (write: over all):")
    for name in ("capture", "align", "merge", "write"):
        print(f"    {name:8s} {means.get(name, float('nan')):7.3f}")
    slowest = max(means, key=lambda k: means[k])
    merge_s = means.get("merge", float("nan"))
    print(f"  bottleneck: {slowest}; write / merge stage = {means.get('write', float('nan')) / merge_s:.2f}")
    print(f"  merge stage (curve, merge, tone map, stats, drift check) {merge_s:.3f} s vs OpenCV MergeDebevec "
          f"alone {cv_s:.3f} s (same run): OpenCV / hdrcap = {cv_s / merge_s:.2f}x")
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("soak", main)
