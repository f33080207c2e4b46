"""Radiance accuracy on the simulated camera: hdrcap against OpenCV on the same frames.

The foundation's acceptance setting: window scene, filmic curve, 7 frames
2 stops apart, hand shake up to ±12 px. Errors are log2 (stops) over the pixels
some frame saw between codes 5 and 250 (from the ground truth), after one
scale per channel, inside a 24 px border; "bad" counts pixels that are 0, NaN
or Inf anywhere in the map.

    .venv/bin/python bench/accuracy.py [--seeds 4]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from capture.bracket import capture_bracket, plan_bracket  # noqa: E402
from capture.pipeline import process_bracket  # noqa: E402
from capture.sim import SimCamera  # noqa: E402
from metrics import log2_errors_after_scale, rms, seen_mask  # noqa: E402

SHAKE = 12


def opencv_pipeline(frames_rgb, times):
    bgr = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in frames_rgb]
    mtb = cv2.createAlignMTB()
    ref = len(bgr) // 2  # AlignMTB.process aligns every frame to the middle one
    grey = [cv2.cvtColor(b, cv2.COLOR_BGR2GRAY) for b in bgr]
    offsets = [tuple(int(v) for v in mtb.calculateShift(grey[ref], g)) for g in grey]
    aligned = [mtb.shiftMat(b, np.array(o)) for b, o in zip(bgr, offsets)]
    t = np.asarray(times, np.float32)
    resp = cv2.createCalibrateDebevec().process(aligned, t)
    rad = cv2.createMergeDebevec().process(aligned, t, resp)
    return cv2.cvtColor(rad, cv2.COLOR_BGR2RGB), offsets


def evaluate(rad, truth, mask):
    bad = int(np.count_nonzero(~np.isfinite(rad) | (rad <= 0)))
    e = log2_errors_after_scale(np.where(np.isfinite(rad) & (rad > 0), rad, 1e-30), truth, mask)
    return rms(e), float(np.percentile(np.abs(e), 99)), bad


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    rows = {"hdrcap (curve recovered)": [], "hdrcap (true curve)": [], "OpenCV AlignMTB+CalibrateDebevec+MergeDebevec": []}
    for seed in range(args.seeds):
        cam = SimCamera(scene="window", seed=seed, curve="filmic", width=args.width, height=args.height, shake=SHAKE)
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 7, cam.supported_exposures_s()))
        ref = len(br.frames) // 2
        truth = cam.truth.radiance(br.frames[ref])
        m = seen_mask(truth, br.times_s, cam.truth.inverse_response)
        b = 2 * SHAKE
        m[:b] = m[-b:] = False
        m[:, :b] = m[:, -b:] = False
        expected = [cam.truth.expected_offset(f, br.frames[ref]) for f in br.frames]
        for name, res in (
            ("hdrcap (curve recovered)", process_bracket(br.pixels, br.times_s, preview=False)),
            ("hdrcap (true curve)", process_bracket(br.pixels, br.times_s, cam.truth.inverse_response, preview=False)),
        ):
            exact = sum(tuple(o) == e for o, e in zip(res.alignment.offsets, expected))
            rows[name].append((*evaluate(res.radiance, truth, m), exact))
        rad, offs = opencv_pipeline(br.pixels, br.times_s)
        exact = sum(tuple(o) == e for o, e in zip(offs, expected))
        rows["OpenCV AlignMTB+CalibrateDebevec+MergeDebevec"].append((*evaluate(rad, truth, m), exact))
    n = args.seeds * 7
    print(f"window scene, filmic, 7 frames 2 stops apart, shake ±{SHAKE} px, {args.width}×{args.height}, {args.seeds} seeds")
    print("| pipeline | RMS error (stops) | 99th pct (stops) | pixels 0/NaN/Inf | shifts exact |")
    print("|---|---:|---:|---:|---:|")
    for name, vals in rows.items():
        a = np.array(vals, dtype=np.float64)
        print(f"| {name} | {a[:, 0].mean():.3f} | {a[:, 1].mean():.3f} | {int(a[:, 2].sum())} | {int(a[:, 3].sum())}/{n} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
