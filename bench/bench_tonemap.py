"""Tone mappers at 12 MP against OpenCV's of the same names, same input, same run.

Input: the simulated camera's noise-free radiance (window scene: a lamp and a
sunlit window, ~9 decades), 4000×3000 float32 RGB. Each time is the best of
``--repeats`` after one warm-up (program build); numpy in → uint8 out.

* hdrcap ``reinhard`` (2002 global), ``reinhard-local`` (2002 dodging and
  burning) vs ``cv2.createTonemapReinhard()``. Note: OpenCV's "Reinhard" is
  Reinhard & Devlin 2005 (photoreceptor model), not the 2002 photographic
  operator, so agreement is expected to be loose.
* hdrcap ``drago`` vs ``cv2.createTonemapDrago(gamma=1, saturation=1, bias=0.85)``
  (OpenCV drops the 1/log10(Lwmax+1) factor and renormalises min..max).
* hdrcap ``durand``: OpenCV's TonemapDurand lives in opencv-contrib's xphoto,
  which opencv-python-headless does not ship — reported as unavailable when
  ``cv2.xphoto`` is missing; the float64 reference check still runs.

Agreement with OpenCV (OpenCV's float output, linear, taken to 8-bit sRGB like
ours): PSNR and mean |Δ| in 8-bit levels, raw and after matching exposure
(one scale on OpenCV's linear output, the median luminance ratio over pixels
neither side clips). Accuracy against the float64 numpy references
(tests/reference_tonemap.py) is measured in the same run on a 1 MP
downscale (the reference is too slow at 12 MP). Device memory is the buffers
each operator allocates, per pixel (the RGB input is used in place on CPU
devices); peak RSS of the whole process is printed at the end.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import reference_tonemap as ref  # noqa: E402
from capture.cameras.sim.camera import SimCamera  # noqa: E402
from merge_cl.context import runtime  # noqa: E402
from merge_cl.tonemap import tonemap  # noqa: E402
from timing import best_of  # noqa: E402

# bytes per pixel of device buffers (float32 images, uint8 flags, uint8 RGB out), from the modules
# reinhard-local: padded luminance (+ 2·pad columns per row, not counted), row scratch (reused as k),
# two blur levels, chosen, done flags, uint8 out; drago: k, out; durand: log I, base, k, out (grid is tiny)
DEVICE_BYTES_PER_PX = {"reinhard": 3, "reinhard-local": 5 * 4 + 1 + 3, "drago": 4 + 3, "durand": 3 * 4 + 3}


def srgb_decode(v8: np.ndarray) -> np.ndarray:
    v = v8.astype(np.float64) / 255.0
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def agreement(ours8: np.ndarray, cv_bgr: np.ndarray) -> dict[str, float]:
    cv_lin = np.nan_to_num(cv2.cvtColor(cv_bgr, cv2.COLOR_BGR2RGB).astype(np.float64), nan=0.0)
    raw = ref.encode_srgb8(cv_lin)
    ours_lin = srgb_decode(ours8)
    lo, lc = ref.luminance(ours_lin), ref.luminance(cv_lin)
    ok = (lo > 0.01) & (lo < 0.95) & (lc > 1e-4) & (lc < 0.95)
    scale = float(np.median(lo[ok] / lc[ok])) if ok.any() else 1.0
    matched = ref.encode_srgb8(cv_lin * scale)
    d_raw = np.abs(ours8.astype(np.int16) - raw)
    d_m = np.abs(ours8.astype(np.int16) - matched)
    return {"psnr_raw": psnr(ours8, raw), "mad_raw": float(d_raw.mean()),
            "psnr": psnr(ours8, matched), "mad": float(d_m.mean()), "scale": scale}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=4000)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    cam = SimCamera(scene="window", seed=11, width=args.width, height=args.height)
    rad = np.ascontiguousarray(cam.truth.radiance(0), dtype=np.float32)
    bgr = np.ascontiguousarray(cv2.cvtColor(rad, cv2.COLOR_RGB2BGR))
    small = cv2.resize(rad, (1000, 750), interpolation=cv2.INTER_AREA)
    mp = rad.shape[0] * rad.shape[1] / 1e6
    print(f"input: {rad.shape[1]}×{rad.shape[0]} ({mp:.1f} MP) float32, window scene, "
          f"dynamic range {rad.max() / max(rad[rad > 0].min(), 1e-30):.1e}")
    print(f"OpenCL: {runtime().description}; OpenCV {cv2.__version__}; numpy threads as configured\n")

    references = {"reinhard": ref.reinhard_global, "reinhard-local": ref.reinhard_local,
                  "drago": ref.drago, "durand": ref.durand}
    cv_ops = {
        "reinhard": ("TonemapReinhard (2005)", lambda: cv2.createTonemapReinhard()),
        "reinhard-local": ("TonemapReinhard (2005)", lambda: cv2.createTonemapReinhard()),
        "drago": ("TonemapDrago", lambda: cv2.createTonemapDrago(1.0, 1.0, 0.85)),
    }
    if hasattr(cv2, "xphoto") and hasattr(cv2.xphoto, "createTonemapDurand"):
        cv_ops["durand"] = ("xphoto.TonemapDurand", lambda: cv2.xphoto.createTonemapDurand(gamma=1.0))
    cv_times: dict[str, float] = {}
    cv_outs: dict[str, np.ndarray] = {}

    header = (f"{'operator':<15} {'hdrcap ms':>10} {'OpenCV op':<24} {'OpenCV ms':>10} {'CV/ours':>8} "
              f"{'vs ref max|Δ|':>13} {'≠ref %':>7} {'PSNR raw':>9} {'PSNR exp':>9} {'|Δ| exp':>8} {'dev B/px':>8}")
    print(header)
    print("-" * len(header))
    for name, reference in references.items():
        t_ours, ours = best_of(lambda: tonemap(rad, name), args.repeats, warmup=True)
        r_ours = tonemap(small, name)
        r_ref = ref.encode_srgb8(reference(small.astype(np.float64)))
        d = np.abs(r_ours.astype(np.int16) - r_ref)
        cv_label, t_cv, agree = "not available", None, None
        if name in cv_ops:
            cv_label, make = cv_ops[name]
            if cv_label not in cv_times:
                op = make()
                cv_times[cv_label], cv_outs[cv_label] = best_of(lambda: op.process(bgr), args.repeats, warmup=True)
            t_cv = cv_times[cv_label]
            agree = agreement(ours, cv_outs[cv_label])
        cv_ms = f"{1e3 * t_cv:10.0f}" if t_cv else f"{'—':>10}"
        ratio = f"{t_cv / t_ours:7.2f}×" if t_cv else f"{'—':>8}"
        ag = (f"{agree['psnr_raw']:8.1f}dB {agree['psnr']:8.1f}dB {agree['mad']:8.1f}" if agree
              else f"{'—':>9} {'—':>9} {'—':>8}")
        print(f"{name:<15} {1e3 * t_ours:10.0f} {cv_label:<24} {cv_ms} {ratio} "
              f"{int(d.max()):13d} {100 * np.mean(d > 0):6.3f}% {ag} {DEVICE_BYTES_PER_PX[name]:8d}")
    if "durand" not in cv_ops:
        print("\nOpenCV TonemapDurand: cv2.xphoto is not importable in opencv-python-headless "
              "(it is in opencv-contrib); durand checked against the float64 reference only.")
    print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB "
          f"(input {rad.nbytes / 2**20:.0f} MiB)")
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("tonemap", main)
