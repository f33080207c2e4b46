"""``make bench``: merge and align of a 12-megapixel 5-frame 8-bit bracket, against OpenCV, same run, same input.

The bracket comes from the simulated camera (window scene, filmic curve, hand
shake up to ±8 px). Each figure is the best of ``--repeats`` runs after one
warm-up (program build, buffer set-up), ours and OpenCV's called in turn
(a, b, a, b, …) so that load from other tenants of the machine hits both
alike; ratios are OpenCV time / our time.

* merge: ``merge_cl.merge_debevec`` with alignment offsets applied in the kernel
  (default noise weighting with the noise model fitted to the bracket; with a
  given model, as for a calibrated camera; and with OpenCV's hat weights),
  numpy arrays in → numpy array out (transfers included), kernel time from
  OpenCL profiling reported separately; OpenCV: ``MergeDebevec.process`` with
  the same response (BGR, float32 times, 256×1×3 curve). OpenCV cannot apply
  offsets, so it is timed on the unshifted frames (a lower bound of its cost:
  a real OpenCV pipeline also shifts copies of the frames).
* memory floor: a plain ``np.copyto`` of the same bytes (inputs read once,
  a float32 output written once) into already-touched buffers.
* align: ``merge_cl.align_mtb`` vs ``cvtColor`` + ``AlignMTB.calculateShift`` of
  every frame against the same reference (what ``AlignMTB.process`` does).

Outputs are checked in the same run: our merge against OpenCV's is not
expected to agree (different weights), so the merge is checked against the
float64 reference on a crop, and the offsets against the camera's true shifts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from capture.bracket import capture_bracket, plan_bracket  # noqa: E402
from capture.cameras.sim.camera import SimCamera  # noqa: E402
from merge_cl.align import align_mtb  # noqa: E402
from merge_cl.context import runtime  # noqa: E402
from merge_cl.merge import merge_debevec, vector_lanes  # noqa: E402
from report import cpu_name  # noqa: E402
from timing import interleaved  # noqa: E402


def best_of(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def make_bracket(width: int, height: int, frames: int):
    cam = SimCamera(scene="window", seed=11, curve="filmic", width=width, height=height, shake=8)
    plan = plan_bracket(1 / 60, 2.0, frames, cam.supported_exposures_s())
    br = capture_bracket(cam, plan)
    return cam, br


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=4000)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args()

    rt = runtime()
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs; OpenCL: {rt.description} "
          f"(native float vector {rt.device.native_vector_width_float}, merge kernels {vector_lanes()} lanes); "
          f"OpenCV {cv2.__version__}")
    t0 = time.perf_counter()
    cam, br = make_bracket(args.width, args.height, args.frames)
    frames = br.pixels
    times = br.times_s
    mp = args.width * args.height / 1e6
    print(f"input: {args.frames} frames {args.width}×{args.height} ({mp:.1f} MP) 8-bit, "
          f"simulated in {time.perf_counter() - t0:.1f} s")
    inv = cam.truth.inverse_response

    # --- align
    res = align_mtb(frames, times=times)  # warm-up (build, buffers)
    ref = res.reference
    mtb = cv2.createAlignMTB()

    def cv_align():
        grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
        return [(0, 0) if i == ref else tuple(mtb.calculateShift(grey[ref], g)) for i, g in enumerate(grey)]

    cv_align()
    best, last = interleaved({"ours": lambda: align_mtb(frames, reference=ref, times=times), "cv": cv_align},
                             args.repeats)
    ours_align_s, cv_align_s = best["ours"], best["cv"]
    res, cv_offsets = last["ours"], last["cv"]
    truth = [cam.truth.expected_offset(f, br.frames[ref]) for f in br.frames]
    align_exact = [tuple(o) == tuple(t) for o, t in zip(res.offsets, truth)]
    cv_exact = [tuple(int(v) for v in o) == tuple(t) for o, t in zip(cv_offsets, truth)]

    # --- merge
    out = np.empty((args.height, args.width, 3), np.float32)
    merge_debevec(frames, times, inv, res.offsets, out=out)  # warm-up
    from merge_cl.noise import DEFAULT_NOISE

    kernel_runs: dict[str, list[float]] = {"fit": [], "given": [], "hat": []}

    def ours(key, **kw):
        def run():
            r = merge_debevec(frames, times, inv, res.offsets, out=out, **kw)
            kernel_runs[key].append(r.kernel_s)
            return r
        return run

    bgr = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in frames]
    cv_resp = np.ascontiguousarray(inv[::-1].T.reshape(256, 1, 3), dtype=np.float32)
    cvm = cv2.createMergeDebevec()
    cv_times = np.asarray(times, np.float32)
    merges = {
        "fit": ours("fit"),  # the default: noise model fitted to the bracket
        "given": ours("given", noise=DEFAULT_NOISE),  # a calibrated camera: no per-bracket fit
        "hat": ours("hat", weighting="hat"),  # OpenCV's own weighting (triangle), like for like
        "cv": lambda: cvm.process(bgr, cv_times, cv_resp),
    }
    for fn in merges.values():  # warm-up: builds, buffers
        fn()
    for v in kernel_runs.values():
        v.clear()
    best, _ = interleaved(merges, args.repeats)
    ours_merge_s, given_s, hat_s, cv_merge_s = best["fit"], best["given"], best["hat"], best["cv"]
    kernel_s, given_kernel_s, hat_kernel_s = (min(kernel_runs[k]) for k in ("fit", "given", "hat"))

    # 16-bit frames (a linear RAW camera's path, merge16): the same bracket scaled to 16 bits, noise model
    # given; OpenCV's MergeDebevec takes 8-bit frames only
    frames16 = [f.astype(np.uint16) * np.uint16(257) for f in frames]
    out16 = np.empty_like(out)
    k16: list[float] = []

    def ours16():
        r = merge_debevec(frames16, times, inv, res.offsets, out=out16, noise=DEFAULT_NOISE)
        k16.append(r.kernel_s)

    ours16()
    k16.clear()
    m16_s, _ = best_of(ours16, args.repeats)
    m16_kernel_s = min(k16)
    del frames16, out16

    # memory floor: read the inputs once, write the output once, into touched buffers
    src = np.stack(frames)
    dst_in = np.empty_like(src)
    dst_out = np.empty_like(out)
    np.copyto(dst_in, src)
    np.copyto(dst_out, out)

    def floor():
        np.copyto(dst_in, src)
        np.copyto(dst_out, out)

    floor_s, _ = best_of(floor, args.repeats)

    # preview: Reinhard 2002 global (OpenCV's TonemapReinhard is Reinhard & Devlin 2005: a
    # different operator, timed only as a yardstick on the same map)
    from merge_cl.tonemap import reinhard_global

    reinhard_global(out)
    tm_s, _ = best_of(lambda: reinhard_global(out), args.repeats)
    cvt = cv2.createTonemapReinhard()
    cv_tm_s, _ = best_of(lambda: cvt.process(out), args.repeats)

    # peak memory of a 12 MP × 5 merge in a fresh process (bench/scaling.py's child)
    import subprocess

    mem = None
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "scaling.py"), "--child", f"{mp:g}", str(args.frames),
                        "--repeats", "1", "--no-opencv"], capture_output=True, text=True)
    if p.returncode == 0:
        mem = json.loads(p.stdout.strip().splitlines()[-1])

    # check the fast path against the float64 reference on a crop
    from reference_merge import merge_reference

    crop = (slice(1000, 1256), slice(1500, 1756))
    sub = [f[crop] for f in frames]
    ref_rad, _ = merge_reference(sub, times, inv, res.offsets)
    got = merge_debevec(sub, times, inv, res.offsets).radiance
    max_rel = float(np.max(np.abs(got - ref_rad) / ref_rad))

    rows = [
        ("merge (numpy in → numpy out)", ours_merge_s, cv_merge_s),
        ("merge kernel only", kernel_s, cv_merge_s),
        ("merge, noise model given (numpy in → numpy out)", given_s, cv_merge_s),
        ("merge kernel only, noise model given", given_kernel_s, cv_merge_s),
        ("merge, hat weights as OpenCV's (numpy in → numpy out)", hat_s, cv_merge_s),
        ("merge kernel only, hat weights", hat_kernel_s, cv_merge_s),
        ("align (MTB, 5 frames)", ours_align_s, cv_align_s),
    ]
    print()
    print(f"| operation | hdrcap (ms) | OpenCV (ms) | OpenCV / hdrcap |")
    print(f"|---|---:|---:|---:|")
    for name, ours, theirs in rows:
        print(f"| {name} | {ours * 1e3:.0f} | {theirs * 1e3:.0f} | {theirs / ours:.1f}× |")
    print(f"| merge, 16-bit frames (merge16), noise model given / kernel only | {m16_s * 1e3:.0f} / "
          f"{m16_kernel_s * 1e3:.0f} | (8-bit only) | |")
    print(f"| preview (Reinhard global; OpenCV: Reinhard–Devlin) | {tm_s * 1e3:.0f} | {cv_tm_s * 1e3:.0f} | "
          f"{cv_tm_s / tm_s:.1f}× |")
    print(f"| memory floor (copy of the merge's bytes) | {floor_s * 1e3:.0f} | | merge = {ours_merge_s / floor_s:.1f}× floor, "
          f"given-noise merge = {given_s / floor_s:.1f}× floor |")
    if mem is not None:
        print(f"\npeak memory of a merge (fresh process, VmHWM): {mem['peak_mb']:.0f} MB above the idle process; "
              f"inputs + output + 25 % = {mem['budget_mb']:.0f} MB")
    print()
    print(f"merge vs float64 reference (256×256 crop): max relative error {max_rel:.2e}")
    print(f"align: hdrcap exact {sum(align_exact)}/{len(align_exact)} true shifts, "
          f"OpenCV exact {sum(cv_exact)}/{len(cv_exact)}")
    print(f"offsets hdrcap {res.offsets}")
    print(f"offsets OpenCV {[tuple(int(v) for v in o) for o in cv_offsets]}")
    print(f"true           {truth}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "megapixels": mp, "frames": args.frames, "merge_s": ours_merge_s, "merge_kernel_s": kernel_s,
            "opencv_merge_s": cv_merge_s, "align_s": ours_align_s, "opencv_align_s": cv_align_s,
            "merge_given_s": given_s, "merge_hat_s": hat_s, "merge16_s": m16_s, "floor_s": floor_s,
            "max_rel_error": max_rel,
        }, indent=1))
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("speed", main)
