"""`hdrcap reprocess` throughput: brackets/s with 1 and 2 local workers against a sequential loop of
`hdrcap merge` (one process per bracket, as a shell loop runs it), in the same run; peak memory per
worker; and the scheduler's overhead per task (no-op tasks through the same submission path).

    python bench/reprocess.py                      # 12 MP × 5 frames, 12 brackets (the issue's figure)
    python bench/reprocess.py --width 640 --height 480 --brackets 6   # a quick run

The frames are one simulated bracket (``sim://…&cache=1``) saved as 8-bit PNG and linked under a name
per bracket, so every bracket reads and decodes its own files. Every engine merges with the same
curve (the simulator's true one), so the timings compare the same work. The engines run interleaved
(``--rounds``: each round a share of the brackets through all three, in a rotating order) so that a
load drifting during the run (a shared machine) weighs on each alike; the load averages before and
after are printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from capture.batch.engine import cluster_client, map_brackets, run_batch  # noqa: E402
from capture.batch.run_catalog import FILE_NAME, RunCatalog  # noqa: E402
from capture.batch.sources import BracketSpec, read_sources  # noqa: E402
from capture.batch.task import MergeSettings  # noqa: E402


def make_archive(folder: Path, width: int, height: int, frames: int, brackets: int) -> tuple[Path, Path]:
    from capture.bracket import capture_bracket, plan_bracket
    from capture.cameras.sim import SimCamera
    from capture.cameras.sim.response import inverse_response

    cam = SimCamera(width=width, height=height, curve="filmic", seed=1, cache=True)
    br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, frames, cam.supported_exposures_s()))
    src = []
    for j, f in enumerate(br.frames):
        p = folder / f"src_f{j}.png"
        cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        src.append(p)
    times = " ".join(repr(float(t)) for t in br.times_s)
    rows = []
    for i in range(brackets):
        names = []
        for j, p in enumerate(src):
            q = folder / f"b{i:03d}_f{j}.png"
            os.link(p, q)
            names.append(q.name)
        rows.append(",".join(names) + f",times={times}")
    listing = folder / "archive.csv"
    listing.write_text("\n".join(rows) + "\n")
    curve = folder / "curve.npy"
    np.save(curve, inverse_response("filmic"))
    return listing, curve


def merge_loop(specs: list[BracketSpec], curve: Path, out: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    for s in specs:
        subprocess.run([sys.executable, "-m", "capture.cli", "merge", *s.frames, "--times",
                        *map(repr, s.times_s), "--curve", str(curve), "-o", str(out / f"{s.key}.exr")],
                       check=True, env=env, capture_output=True)
    return time.perf_counter() - t0


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _noop(spec: BracketSpec) -> str:
    return spec.key


def _batch(client, specs: list[BracketSpec], settings: MergeSettings, out: Path) -> float:
    catalog = RunCatalog(out / FILE_NAME)
    catalog.start("bench", [], {})
    t0 = time.perf_counter()
    outcomes = run_batch(client, specs, settings, out, catalog)
    seconds = time.perf_counter() - t0
    catalog.close()
    assert all(o.status == "written" for o in outcomes), [o.reason for o in outcomes if o.status != "written"]
    return seconds


def _scheduler_ms_per_task(client) -> float:
    noop = [BracketSpec(f"noop{i}", ()) for i in range(400)]
    t0 = time.perf_counter()
    for _ in map_brackets(client, _noop, noop, prefix="noop"):
        pass
    return (time.perf_counter() - t0) / len(noop) * 1e3


def interleaved(specs: list[BracketSpec], settings: MergeSettings, curve: Path, tmp: Path, rounds: int) -> dict:
    """The engines (the loop; 1 worker; 2 workers; and, for reference, 1 worker with one task thread) on the
    same brackets, round after round in a rotating order (each round a share of the brackets, every engine
    writing its own folder), so a load that drifts during the run weighs on all alike; every cluster is
    started (and set up) before the first round."""
    t0 = time.perf_counter()
    with cluster_client(workers=1) as one, cluster_client(workers=2) as two, \
            cluster_client(workers=1, threads=1) as serial:
        for c in (one, two, serial):
            c.run(lambda: None)  # the workers are up and set up (plugin ran)
        started = time.perf_counter() - t0
        engines = {"loop": lambda chunk, out: merge_loop(chunk, curve, out),
                   "w1": lambda chunk, out: _batch(one, chunk, settings, out),
                   "w2": lambda chunk, out: _batch(two, chunk, settings, out),
                   "w1t1": lambda chunk, out: _batch(serial, chunk, settings, out)}
        seconds = dict.fromkeys(engines, 0.0)
        order = list(engines)
        for r in range(rounds):
            chunk = specs[r::rounds]
            for name in order[r % len(order):] + order[:r % len(order)]:
                out = tmp / f"out_{name}_{r}"
                out.mkdir()
                seconds[name] += engines[name](chunk, out)
        result = {name: {"run_s": round(s, 2), "brackets_per_s": round(len(specs) / s, 3)}
                  for name, s in seconds.items()}
        for name, c in (("w1", one), ("w2", two), ("w1t1", serial)):
            result[name]["peak_rss_mb_per_worker"] = sorted(c.run(_peak_rss_mb).values())
            result[name]["scheduler_ms_per_task"] = round(_scheduler_ms_per_task(c), 2)
    result["startup_s"] = round(started, 2)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=4000)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--brackets", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (each engine, a share of the brackets)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hdrcap-bench-reprocess-"))
    try:
        listing, curve = make_archive(tmp, args.width, args.height, args.frames, args.brackets)
        specs = read_sources([str(listing)])
        settings = MergeSettings(inverse_response=np.load(curve), curve_label=str(curve))
        load = os.getloadavg()
        r = interleaved(specs, settings, curve, tmp, max(1, args.rounds))
        results = {"size": f"{args.width}x{args.height}x{args.frames}", "brackets": len(specs),
                   "rounds": args.rounds, "cores": os.cpu_count(), "load_before": [round(v, 2) for v in load],
                   "load_after": [round(v, 2) for v in os.getloadavg()], "merge_loop": r["loop"],
                   "reprocess_1": r["w1"], "reprocess_2": r["w2"], "reprocess_1_one_thread": r["w1t1"],
                   "cluster_startup_s": r["startup_s"]}
        loop = r["loop"]["brackets_per_s"]
        one, two = r["w1"]["brackets_per_s"], r["w2"]["brackets_per_s"]
        results["ratio_2_over_1"] = round(two / one, 3)
        results["ratio_1_over_loop"] = round(one / loop, 3)
        if args.json:
            print(json.dumps(results, indent=1))
        else:
            print(f"{results['size']}, {len(specs)} brackets in {args.rounds} interleaved rounds, "
                  f"{results['cores']} cores, load {results['load_before'][0]:.1f} -> {results['load_after'][0]:.1f}")
            print(f"  hdrcap merge loop : {loop:.3f} brackets/s")
            for n in (1, 2):
                w = r[f"w{n}"]
                print(f"  reprocess {n} worker(s): {w['brackets_per_s']:.3f} brackets/s (peak RSS per worker "
                      f"{', '.join(f'{m:.0f}' for m in w['peak_rss_mb_per_worker'])} MB, "
                      f"scheduler {w['scheduler_ms_per_task']} ms/task)")
            w = r["w1t1"]
            print(f"  (1 worker, --threads-per-worker 1: {w['brackets_per_s']:.3f} brackets/s, peak RSS "
                  f"{w['peak_rss_mb_per_worker'][0]:.0f} MB)")
            print(f"  2 workers / 1 worker: {results['ratio_2_over_1']:.2f}×; 1 worker / merge loop: "
                  f"{results['ratio_1_over_loop']:.2f}×")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
