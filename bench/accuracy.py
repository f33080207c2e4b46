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
from capture.cameras.sim import SimCamera  # noqa: E402
from merge_cl.merge import merge_debevec  # noqa: E402
from metrics import log2_errors_after_scale, rms, seen_mask  # noqa: E402
from noise_bound import bound_variance  # noqa: E402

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


def weighting_table(seeds: int, width: int, height: int) -> None:
    """hat, hat×Δt, noise-optimal and the noise bound at equal input (same frames, true curve, no shake).

    The bound per pixel is 1 / Σ Fisher information of the unclipped frames
    (shot, read, quantisation; tests/noise_bound.py); its "99th pct" is that of
    |N(0, bound variance)| drawn once per pixel (seeded).
    """
    settings = [
        ("8-bit filmic, 20000 e-", dict(curve="filmic"), 0),
        ("8-bit filmic, 1000 e-", dict(curve="filmic", full_well=1000.0), 0),
        ("12-bit raw, 20000 e-", dict(curve="linear", raw_bits=12), 12),
    ]
    from capture.pipeline import linear_inverse_response

    print(f"weightings at equal input: window scene, 7 frames 2 stops apart, no shake, true curve, "
          f"{width}×{height}, {seeds} seeds (RMS / 99th pct, stops)")
    print("| sensor | hat | hat×Δt | noise-optimal | noise bound | noise-optimal / bound |")
    print("|---|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(0)
    for label, opts, bits in settings:
        acc: dict[str, list[tuple[float, float]]] = {k: [] for k in ("hat", "hat_dt", "noise", "bound")}
        for seed in range(seeds):
            cam = SimCamera(scene="window", seed=seed, width=width, height=height, **opts)
            br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 7, cam.supported_exposures_s()))
            truth = cam.truth.radiance(br.frames[0])
            if bits:
                inv, inv_true = linear_inverse_response(), None
                m = np.zeros(truth.shape, bool)
                for t in br.times_s:
                    x = truth * t
                    m |= (x * (2**bits - 1) >= 20) & (x < 0.98)
            else:
                inv = inv_true = cam.truth.inverse_response
                m = seen_mask(truth, br.times_s, inv)
            for w in ("hat", "hat_dt", "noise"):
                e = log2_errors_after_scale(merge_debevec(br.pixels, br.times_s, inv, weighting=w).radiance, truth, m)
                acc[w].append((rms(e), float(np.percentile(np.abs(e), 99))))
            sd = np.sqrt(bound_variance(truth, br.times_s, cam.sensor, inv_true, bits)[m]) / np.log(2.0)
            acc["bound"].append((float(np.sqrt(np.mean(sd**2))),
                                 float(np.percentile(np.abs(rng.standard_normal(sd.shape) * sd), 99))))
        a = {k: np.mean(np.array(v), axis=0) for k, v in acc.items()}
        cells = " | ".join(f"{a[k][0]:.4f} / {a[k][1]:.3f}" for k in ("hat", "hat_dt", "noise", "bound"))
        print(f"| {label} | {cells} | {a['noise'][0] / a['bound'][0]:.3f} |")
    print()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--weightings-only", action="store_true", help="only the weighting table")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    weighting_table(args.seeds, args.width, args.height)
    if args.weightings_only:
        return 0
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
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("accuracy", main)
