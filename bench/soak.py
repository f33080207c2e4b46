"""Soak run of the capture daemon: sustained brackets/s, peak memory, drops, per-stage durations.

    .venv/bin/python bench/soak.py [SECONDS=60] [WIDTHxHEIGHT=4000x3000] [FRAMES=5] [cache|render]

Runs ``hdrcap daemon`` as a subprocess on the simulated camera (12 MP, 5-frame
brackets by default) with ``pipeline.on_full = "drop_oldest"`` — so a stage
that cannot keep up shows as dropped brackets rather than a slower camera —
for SECONDS, then SIGTERM. Reports what the daemon's final ``stopped`` event
and its catalog say, the child's peak RSS (``getrusage``), and — measured in
the same run on one bracket of the same size — OpenCV's ``MergeDebevec`` time
as the yardstick for the merge stage. Not part of the test suite.

By default the simulated camera runs with ``cache=1``: each exposure is
rendered once and its pixels copied afterwards, so the soak measures the
daemon, not the simulator (rendering a 12 MP frame — scene, shot noise,
response — takes 2–5 s on two cores, 10–25 s per 5-frame bracket, which
would make the test camera the bottleneck). ``render`` renders every frame.
``DELAY`` (5th argument, default 0.5 s) paces the camera like a real one
(exposure + readout + transfer of a 12 MP frame); 0 lets a cached camera run
flat out, which only measures how fast it can drop brackets.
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


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 60.0
    w, h = (int(v) for v in (sys.argv[2] if len(sys.argv) > 2 else "4000x3000").split("x"))
    frames = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    cache = (sys.argv[4] if len(sys.argv) > 4 else "cache") != "render"
    delay = float(sys.argv[5]) if len(sys.argv) > 5 else 0.5
    with tempfile.TemporaryDirectory(prefix="hdrcap-soak-") as tmp:
        cfg = Path(tmp) / "soak.toml"
        cfg.write_text('[pipeline]\non_full = "drop_oldest"\n[retention]\nmin_free_gb = 0.5\nmin_free_percent = 0.0\n')
        cmd = [sys.executable, "-m", "capture.cli", "daemon", "--config", str(cfg), "--camera",
               f"sim://?scene=window&seed=1&curve=filmic&shake=6&width={w}&height={h}&cache={int(cache)}&delay={delay:g}",
               "--out", f"{tmp}/out",
               "--frames", str(frames), "--interval", "0", "--log-json", "--listen", "127.0.0.1:0"]
        env = {**os.environ, "HDRCAP_STORE": f"{tmp}/none.sqlite"}
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        t0 = time.monotonic()
        time.sleep(seconds)
        proc.send_signal(signal.SIGTERM)
        t_stop = time.monotonic()
        _, err = proc.communicate(timeout=120)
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
        db.close()
    cv_s = opencv_merge_s(w, h, frames)
    wall = t_stop - t0
    written = summary["written"]
    print(f"soak: {w}x{h} ({w * h / 1e6:.1f} MP), {frames} frames/bracket, {wall:.0f} s, on_full=drop_oldest, "
          f"sim camera {'cached frames' if cache else 'rendering every frame'}, {delay:g} s per frame extra")
    print(f"  brackets written {written}, dropped {summary['dropped']}, discarded {summary['discarded']} "
          f"(catalog: {statuses}); sustained {written / wall:.3f} brackets/s")
    print(f"  peak RSS {peak_mb:.0f} MB; SIGTERM → exit {stop_s:.1f} s, exit code {proc.returncode}")
    print("  per-stage mean seconds per bracket:")
    stages = summary["stages"]
    for name in ("capture", "align", "merge", "write"):
        s = stages.get(name, {})
        print(f"    {name:8s} {s.get('mean_s', float('nan')):7.3f}  (n={s.get('count', 0)})")
    slowest = max(stages, key=lambda k: stages[k]["mean_s"])
    merge_s = stages.get("merge", {}).get("mean_s", float("nan"))
    print(f"  bottleneck: {slowest}; merge stage / slowest stage = {merge_s / stages[slowest]['mean_s']:.2f}")
    print(f"  merge stage (curve, merge, tone map, stats, drift check) {merge_s:.3f} s vs OpenCV MergeDebevec "
          f"alone {cv_s:.3f} s (same run): OpenCV / hdrcap = {cv_s / merge_s:.2f}x")
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("soak", main)
