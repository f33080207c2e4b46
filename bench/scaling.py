"""Merge time and peak memory against megapixels × frames; writes a table and ``bench/scaling.png``.

Each case (megapixels × frames, 8-bit) runs in a fresh child process, so its
peak resident memory (``VmHWM`` from ``/proc/self/status``) belongs to that
merge alone; the child reports:

* ``merge_s``: :func:`merge_cl.merge.merge_debevec`, default (noise-optimal)
  weighting with a given noise model (a calibrated camera: the per-bracket
  noise fit, a fixed ~0.2 s in numpy, is left out), numpy in → numpy out into
  a reused ``out=``, best of ``--repeats`` after a warm-up; ``kernel_s`` from
  OpenCL profiling;
* ``opencv_s``: ``cv2.createMergeDebevec().process`` on the same frames, same
  response, same run (``--no-opencv`` skips it);
* ``floor_s``: ``np.copyto`` of the same bytes (inputs once, float32 output
  once) into already-touched buffers;
* ``peak_mb`` and ``budget_mb``: VmHWM above the process's resident size
  before the inputs existed (interpreter, numpy, OpenCL context, the program
  built on a small crop; the high-water mark is reset after that), and
  1.25 × (inputs + output) — issue 7's memory target;
* ``max_rel``: the merge against the float64 reference
  (``tests/reference_merge.py``) on a 96×128 crop.

Input: a 1000×1000, 9-frame bracket from the simulated camera (window scene,
filmic curve, shake ±8 px), tiled to the case's size (``np.tile``), the first
``frames`` frames of it by exposure; offsets are the camera's true shifts.
Simulating every size directly would take minutes per case; a tiled bracket
has the same code statistics, and merge cost does not depend on content.

Usage: ``.venv/bin/python bench/scaling.py [--mp 1 4 12 24 48] [--frames 3 5 9]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("HDRCAP_BENCH_CACHE", "/tmp")) / "hdrcap_scaling_base.npz"


def _vm(field: str) -> float:
    """A /proc/self/status field (VmHWM, VmRSS) in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"/proc/self/status has no {field}")


def base_bracket() -> dict:
    """The 1 MP 9-frame base bracket (cached on disk between runs)."""
    if CACHE.exists():
        d = np.load(CACHE)
        return {k: d[k] for k in d.files}
    sys.path.insert(0, str(ROOT))
    from capture.bracket import capture_bracket, plan_bracket
    from capture.cameras.sim.camera import SimCamera

    cam = SimCamera(scene="window", seed=11, curve="filmic", width=1000, height=1000, shake=8)
    br = capture_bracket(cam, plan_bracket(1 / 60, 1.0, 9, cam.supported_exposures_s()))
    order = np.argsort(br.times_s)
    ref = br.frames[int(order[len(order) // 2])]
    offs = np.array([cam.truth.expected_offset(f, ref) for f in br.frames])
    d = {"frames": np.stack(br.pixels)[order], "times": np.asarray(br.times_s)[order],
         "inv": cam.truth.inverse_response, "offsets": offs[order]}
    np.savez(CACHE, **d)
    return d


def child(mp: float, n: int, repeats: int, opencv: bool) -> dict:
    """One case, in this (fresh) process."""
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "tests"))
    from merge_cl.context import runtime
    from merge_cl.merge import merge_debevec
    from merge_cl.noise import DEFAULT_NOISE

    runtime()
    d = base_bracket()
    # middle frames of the 9 around the centre exposure
    lo = (9 - n) // 2
    base, times, inv, offs = d["frames"][lo:lo + n], d["times"][lo:lo + n], d["inv"], d["offsets"][lo:lo + n]
    # build the program (LLVM's compile heap is not the merge's memory) on a small crop first,
    # then reset the high-water mark (Linux: "5" > /proc/self/clear_refs)
    merge_debevec([np.ascontiguousarray(f[:64, :64]) for f in base], times, inv, offs, noise=DEFAULT_NOISE)
    Path("/proc/self/clear_refs").write_text("5")
    rss0 = _vm("VmRSS")
    hwm0 = _vm("VmHWM")
    h = w = int(round(np.sqrt(mp * 1e6) / 8)) * 8
    h = int(round(mp * 1e6 / w))
    ty, tx = -(-h // base.shape[1]), -(-w // base.shape[2])
    frames = [np.ascontiguousarray(np.tile(f, (ty, tx, 1))[:h, :w]) for f in base]
    out = np.empty((h, w, 3), np.float32)
    in_mb = sum(f.nbytes for f in frames) / 2**20
    out_mb = out.nbytes / 2**20

    def run():
        return merge_debevec(frames, times, inv, offs, noise=DEFAULT_NOISE, out=out)

    run()
    best, kern = float("inf"), float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = run()
        best = min(best, time.perf_counter() - t0)
        kern = min(kern, r.kernel_s)
    peak = _vm("VmHWM")
    res = {"mp": h * w / 1e6, "frames": n, "merge_s": best, "kernel_s": kern,
           "peak_mb": max(peak, hwm0) - rss0, "budget_mb": 1.25 * (in_mb + out_mb),
           "in_mb": in_mb, "out_mb": out_mb}
    src = np.concatenate([f.ravel() for f in frames])
    dst_in = np.empty_like(src)
    dst_out = np.empty_like(out)
    np.copyto(dst_in, src)
    np.copyto(dst_out, out)
    fl = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst_in, src)
        np.copyto(dst_out, out)
        fl = min(fl, time.perf_counter() - t0)
    res["floor_s"] = fl
    del src, dst_in, dst_out
    if opencv:
        import cv2

        bgr = [np.ascontiguousarray(f[..., ::-1]) for f in frames]
        resp = np.ascontiguousarray(inv[::-1].T.reshape(256, 1, 3), dtype=np.float32)
        cvm = cv2.createMergeDebevec()
        ts = np.asarray(times, np.float32)
        t0 = time.perf_counter()
        cvm.process(bgr, ts, resp)
        res["opencv_s"] = time.perf_counter() - t0
    from reference_merge import merge_reference

    crop = (slice(200, 296), slice(300, 428))
    sub = [f[crop] for f in frames]
    got = merge_debevec(sub, times, inv, offs, noise=DEFAULT_NOISE)
    ref, _ = merge_reference(sub, times, inv, offs, white=got.white, cutoff=got.cutoff, noise=DEFAULT_NOISE)
    res["max_rel"] = float(np.max(np.abs(got.radiance - ref) / ref))
    return res


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for n in sorted({r["frames"] for r in rows}):
        rs = sorted((r for r in rows if r["frames"] == n), key=lambda r: r["mp"])
        mp = [r["mp"] for r in rs]
        ax[0].plot(mp, [r["merge_s"] * 1e3 for r in rs], "o-", label=f"hdrcap, {n} frames")
        if all("opencv_s" in r for r in rs):
            ax[0].plot(mp, [r["opencv_s"] * 1e3 for r in rs], "x--", label=f"OpenCV, {n} frames")
        ax[1].plot([m * n for m in mp], [r["merge_s"] / (r["mp"] * n) * 1e3 for r in rs], "o-", label=f"{n} frames")
    ax[0].set(xscale="log", yscale="log", xlabel="megapixels", ylabel="merge, numpy in → out (ms)",
              title="merge time (8-bit, noise-optimal weights)")
    ax[1].set(xscale="log", xlabel="megapixels × frames", ylabel="ms per megapixel-frame",
              title="cost per megapixel-frame (flat = linear)")
    ax[1].set_ylim(bottom=0)
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mp", type=float, nargs="+", default=[1, 4, 12, 24, 48])
    ap.add_argument("--frames", type=int, nargs="+", default=[3, 5, 9])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-opencv", action="store_true")
    ap.add_argument("--plot", default=str(ROOT / "bench" / "scaling.png"))
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--child", nargs=2, metavar=("MP", "FRAMES"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(float(args.child[0]), int(args.child[1]), args.repeats, not args.no_opencv)))
        return 0
    base_bracket()
    rows = []
    print("| MP | frames | hdrcap (ms) | kernel (ms) | OpenCV (ms) | OpenCV / hdrcap | floor (ms) | × floor "
          "| peak (MB) | budget (MB) | max rel err |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for mp in args.mp:
        for n in args.frames:
            cmd = [sys.executable, __file__, "--child", str(mp), str(n), "--repeats", str(args.repeats)]
            if args.no_opencv:
                cmd.append("--no-opencv")
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                tail = (p.stderr.strip().splitlines() or ["no output"])[-1]
                print(f"| {mp:g} | {n} | failed: {tail} |")
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            rows.append(r)
            cv = r.get("opencv_s")
            cv_ms = "" if cv is None else f"{cv * 1e3:.0f}"
            ratio = "" if cv is None else f"{cv / r['merge_s']:.1f}×"
            print(f"| {r['mp']:.1f} | {n} | {r['merge_s'] * 1e3:.0f} | {r['kernel_s'] * 1e3:.0f} | {cv_ms} | {ratio} | "
                  f"{r['floor_s'] * 1e3:.0f} | {r['merge_s'] / r['floor_s']:.1f}× | {r['peak_mb']:.0f} | "
                  f"{r['budget_mb']:.0f} | {r['max_rel']:.1e} |", flush=True)
    if rows:
        plot(rows, Path(args.plot))
        print(f"wrote {args.plot}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("scaling", main)
