"""Response-curve recovery on a 12-megapixel 5-frame 8-bit bracket, against OpenCV, same run, same input.

``calib.robertson.calibrate_robertson`` and ``calib.debevec.calibrate_debevec``
against OpenCV's ``CalibrateRobertson`` and ``CalibrateDebevec`` (defaults:
Robertson 30 iterations over every pixel, Debevec 70 grid samples) on the
frames of one simulated bracket (window scene, filmic curve, hand shake ±8 px,
2 stops apart).  Ours: best of ``--repeats`` runs; OpenCV's Robertson runs
once (it takes over a minute at 12 MP), its Debevec best of ``--repeats``.
Ratios are OpenCV time / our time.  Targets (issue 3): Robertson at least
35× faster than OpenCV's and under 2 s; Debevec no slower than OpenCV's while
using many more samples.

Checked in the same run: every curve's error against the camera's true
inverse response (RMS stops over codes 10..245 after one scale per channel).
Every pixel is counted (no spatial subsampling: under hand shake it would
break the correspondence-free histogram matching — it moved the curves by up
to 0.06 stops here), by ``merge_cl.histogram``'s OpenCL kernel; its time and
``cv2.calcHist``'s for the same counts are printed too.

``.venv/bin/python bench/bench_calib.py [--width 4000 --height 3000 --frames 5 --repeats 3]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calib.debevec import calibrate_debevec  # noqa: E402
from merge_cl.align import align_mtb  # noqa: E402
from calib.robertson import calibrate_robertson  # noqa: E402
from capture.bracket import capture_bracket, plan_bracket  # noqa: E402
from capture.cameras.sim.camera import SimCamera  # noqa: E402
from merge_cl.histogram import code_histograms  # noqa: E402
from timing import best_of  # noqa: E402


def curve_error(inv: np.ndarray, truth: np.ndarray) -> float:
    d = np.log2(inv[:, 10:246]) - np.log2(truth[:, 10:246])
    d -= d.mean(axis=1, keepdims=True)
    return float(np.sqrt(np.mean(d**2)))


def opencv_inverse(crv: np.ndarray) -> np.ndarray:
    """OpenCV's 256×1×3 BGR curve as 3×256 RGB, non-finite codes interpolated, normalised at 128."""
    inv = crv[:, 0, ::-1].T.astype(np.float64)
    for c in range(3):
        ok = np.isfinite(inv[c]) & (inv[c] > 0)
        inv[c] = np.interp(np.arange(256), np.flatnonzero(ok), inv[c][ok])
    return inv / inv[:, 128:129]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=4000)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    cam = SimCamera(scene="window", seed=11, curve="filmic", width=args.width, height=args.height, shake=8)
    br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, args.frames, cam.supported_exposures_s()))
    px, times = br.pixels, br.times_s
    truth = cam.truth.inverse_response
    bgr = [np.ascontiguousarray(p[..., ::-1]) for p in px]
    t32 = np.asarray(times, np.float32)
    print(f"input: {args.frames} frames {args.width}x{args.height} "
          f"({args.width * args.height / 1e6:.1f} MP) 8-bit, filmic, shake ±8 px; OpenCV {cv2.__version__}")

    t_rob, rob = best_of(lambda: calibrate_robertson(px, times), args.repeats)
    t_deb, deb = best_of(lambda: calibrate_debevec(px, times), args.repeats)
    offsets = align_mtb(px, times=times).offsets  # hdrcap calibrate --sampling pairs registers by MTB first
    t_pairs, pairs = best_of(lambda: calibrate_debevec(px, times, sampling="pairs", offsets=offsets), args.repeats)
    t_rpairs, rpairs = best_of(lambda: calibrate_robertson(px, times, sampling="pairs", offsets=offsets),
                               args.repeats)
    t_hist, hist = best_of(lambda: code_histograms(px), args.repeats)
    t_calchist, calchist = best_of(lambda: np.stack([[cv2.calcHist([f], [c], None, [256], [0, 256]).ravel()
                                                       for c in range(3)] for f in px]), args.repeats)
    assert np.array_equal(hist, calchist.astype(np.int64)), "histogram kernel disagrees with calcHist"
    t_cv_deb, cv_deb = best_of(lambda: cv2.createCalibrateDebevec().process(bgr, t32), args.repeats)
    t0 = time.perf_counter()
    cv_rob = cv2.createCalibrateRobertson().process(bgr, t32)
    t_cv_rob = time.perf_counter() - t0

    print(f"{'operation':28s} {'hdrcap (ms)':>12s} {'OpenCV (ms)':>12s} {'OpenCV/hdrcap':>14s}  curve error (stops RMS) ours / OpenCV")
    print(f"{'Robertson':28s} {t_rob * 1e3:12.0f} {t_cv_rob * 1e3:12.0f} {t_cv_rob / t_rob:13.1f}x  "
          f"{curve_error(rob.inverse, truth):.4f} / {curve_error(opencv_inverse(cv_rob), truth):.4f}")
    print(f"{'Debevec':28s} {t_deb * 1e3:12.0f} {t_cv_deb * 1e3:12.0f} {t_cv_deb / t_deb:13.1f}x  "
          f"{curve_error(deb.inverse, truth):.4f} / {curve_error(opencv_inverse(cv_deb), truth):.4f}")
    print(f"{'Robertson, pairs sampling':28s} {t_rpairs * 1e3:12.0f} {t_cv_rob * 1e3:12.0f} {t_cv_rob / t_rpairs:13.1f}x  "
          f"{curve_error(rpairs.inverse, truth):.4f} / {curve_error(opencv_inverse(cv_rob), truth):.4f}")
    print(f"{'Debevec, pairs sampling':28s} {t_pairs * 1e3:12.0f} {t_cv_deb * 1e3:12.0f} {t_cv_deb / t_pairs:13.1f}x  "
          f"{curve_error(pairs.inverse, truth):.4f} / {curve_error(opencv_inverse(cv_deb), truth):.4f}"
          f"  (pairs: the MTB offsets given, not timed)")
    print(f"samples per channel: hdrcap Debevec {deb.summary['n_samples']}, Robertson "
          f"{rob.summary['n_samples']}+ histogram tuples (pixel-share weighted); OpenCV Debevec 70, "
          f"Robertson every pixel ({args.width * args.height})")
    print(f"Robertson rounds {rob.params['iterations']} converged {rob.params['converged']}")
    print(f"the {len(px) * 3} channel histograms both of ours start from: OpenCL kernel {t_hist * 1e3:.0f} ms, "
          f"cv2.calcHist {t_calchist * 1e3:.0f} ms ({t_calchist / t_hist:.1f}x; counts equal)")
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("calibration", main)
