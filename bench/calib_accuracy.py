"""Response-curve accuracy against OpenCV's CalibrateDebevec and CalibrateRobertson on the simulated camera.

For every response curve of the simulated camera (window scene, 7 frames 2 stops apart, hand shake ±4 px,
240×180: OpenCV's Robertson is slow), the curve recovered by hdrcap's Debevec–Malik and Robertson solvers
(Grossberg–Nayar histogram sampling) and by OpenCV's, each compared with the camera's true inverse response:
RMS in stops over codes 10..245 after one scale per channel. Also the change of each curve between the full
frames and their top-left quarter (a solver whose samples depend on the pixels it reads changes more).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_calib import opencv_inverse as opencv_curve_rgb  # noqa: E402
from calib.debevec import calibrate_debevec  # noqa: E402
from calib.robertson import calibrate_robertson  # noqa: E402
from capture.bracket import capture_bracket, plan_bracket  # noqa: E402
from capture.cameras.sim import CURVES, SimCamera, inverse_response  # noqa: E402

SOLVERS = {"debevec": calibrate_debevec, "robertson": calibrate_robertson}


def curve_error(inv: np.ndarray, reference: np.ndarray) -> float:
    """RMS stops over codes 10..245 after one scale per channel."""
    d = np.log2(inv[:, 10:246]) - np.log2(reference[:, 10:246])
    d -= d.mean(axis=1, keepdims=True)
    return float(np.sqrt(np.mean(d**2)))


def opencv_inverse(frames: list[np.ndarray], times: np.ndarray, kind: str) -> np.ndarray:
    """OpenCV's inverse response as 3×256 RGB, normalised at code 128 (codes no pixel hit interpolated)."""
    cal = cv2.createCalibrateDebevec() if kind == "debevec" else cv2.createCalibrateRobertson()
    return opencv_curve_rgb(cal.process([np.ascontiguousarray(f[..., ::-1]) for f in frames],
                                        np.asarray(times, np.float32)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=240)
    ap.add_argument("--height", type=int, default=180)
    args = ap.parse_args()
    print(f"simulated window scene, 7 frames 2 stops apart, shake ±4 px, {args.width}×{args.height}; "
          "curve error in stops RMS over codes 10..245 (full frames; in brackets: full against quarter)")
    print()
    print("| true curve | hdrcap Debevec | OpenCV Debevec | hdrcap Robertson | OpenCV Robertson |")
    print("|---|---:|---:|---:|---:|")
    for name in CURVES:
        cam = SimCamera(scene="window", seed=1, curve=name, shake=4, width=args.width, height=args.height)
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 7, cam.supported_exposures_s()))
        frames, times = br.pixels, br.times_s
        quarter = [np.ascontiguousarray(f[: args.height // 2, : args.width // 2]) for f in frames]
        truth = inverse_response(name)
        cells = []
        for kind, solve in SOLVERS.items():
            ours, ours_q = solve(frames, times).inverse, solve(quarter, times).inverse
            cv, cv_q = opencv_inverse(frames, times, kind), opencv_inverse(quarter, times, kind)
            cells += [f"{curve_error(ours, truth):.4f} ({curve_error(ours_q, ours):.4f})",
                      f"{curve_error(cv, truth):.4f} ({curve_error(cv_q, cv):.4f})"]
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("calibration-accuracy", main)
