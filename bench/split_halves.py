"""Split-halves agreement on the real brackets in ``$HDRCAP_TEST_DATA`` (default ``../shared/data``).

The ground-truth-free check of the calibration issue: calibrate on all frames,
merge the odd and the even frames (in exposure order) separately with that
curve, compare the two radiance maps. Printed per bracket and pipeline:

* RMS, median and 99th percentile of |log2(odd / even)| in stops, over the
  pixel-channels that both halves measured: each half has a frame whose code
  lies in 10..245 there, neither half fell back to a clipped value, and the
  pixel is not a registration marker (memorial's pure blue);
* ``sys``: the RMS over 20 radiance-quantile bins of each bin's mean log ratio
  — what an error of the curve produces (noise and registration average out);
* ``edges``: the share of the squared disagreement on the 20 % of pixels with
  the strongest local contrast (registration, JPEG ringing and chroma
  subsampling act there, not the curve).

Row "best any curve could do": a lower bound on what a better calibration
could reach under this protocol. With the merge's per-sample weights held
fixed (hat × Δt, the white-level cut-off and the saturation guard, as the
kernel applies them; these brackets' noise misfits the sensor model, so the
merge takes hat × Δt), each half's ``ln E`` is linear in ``ln g``, so the
log disagreement is ``A ln g - b`` and the 3 × 256 values of ``ln g`` that
minimise it are a sparse least-squares problem (``scipy.sparse.linalg.lsqr``).
That curve is fitted to the very disagreement it is judged by, with no
smoothness or monotonicity, so no calibrated curve can do better; the row also
prints the same weights with the bracket's own curve (it must equal the
``hdrcap`` row: a check of the weights).

Pipelines: hdrcap (Debevec or Robertson curve, the default merge, MTB
offsets for the hand-held bracket; also with ``sampling="pairs"`` on
MTB-registered frames, as ``hdrcap calibrate`` does for JPEG files; for the hand-held bracket also the offsets refined into a Euclidean
or perspective warp, merge_cl.registration), the same over the pixels that
the whole bracket's ghost detection finds static (the halves' frames saw
a different scene where something moved), OpenCV's curve through hdrcap's
merge, and OpenCV end to end (CalibrateX + MergeDebevec, AlignMTB for the
hand-held bracket).

    .venv/bin/python bench/split_halves.py
"""

from __future__ import annotations

import csv
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import lsqr

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]

from calib.debevec import calibrate_debevec  # noqa: E402
from calib.robertson import calibrate_robertson  # noqa: E402
from capture.frames import read_frame  # noqa: E402
from merge_cl.align import align_mtb  # noqa: E402
from merge_cl.merge import DEFAULT_WEIGHTING, merge_debevec, plan_merge  # noqa: E402
from merge_cl.registration import refine_registration, warp_frames  # noqa: E402

DATA = Path(os.environ.get("HDRCAP_TEST_DATA", ROOT / ".." / "shared" / "data"))
SETS = ("memorial", "piccante_room", "piccante_handheld")
LO, HI = 10, 245
GUARD_FACTOR = 1e-4  # merge.cl's GUARD_FACTOR: a guarded sample's weight factor


def load(name: str):
    rows = list(csv.DictReader((DATA / name / "exposure_times.csv").open()))
    frames = [read_frame(DATA / name / r["filename"]).pixels for r in rows]
    times = np.array([float(r["exposure_time_s"]) for r in rows])
    order = np.argsort(times, kind="stable")
    return [frames[i] for i in order], times[order]


def opencv_curve(frames, times, kind: str) -> np.ndarray:
    cal = cv2.createCalibrateDebevec() if kind == "debevec" else cv2.createCalibrateRobertson()
    crv = cal.process([np.ascontiguousarray(f[..., ::-1]) for f in frames], np.asarray(times, np.float32))
    inv = crv[:, 0, ::-1].T.astype(np.float64)
    for c in range(3):  # NaN / 0 at codes no pixel hit: interpolate, then non-decreasing
        ok = np.isfinite(inv[c]) & (inv[c] > 0)
        inv[c] = np.interp(np.arange(256), np.flatnonzero(ok), inv[c][ok])
    return np.maximum.accumulate(inv / inv[:, 128:129], axis=1)


def opencv_shifted(frames):
    mtb = cv2.createAlignMTB()
    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    ref = len(frames) // 2
    return [mtb.shiftMat(f, np.array(mtb.calculateShift(grey[ref], g))) for f, g in zip(frames, grey)]


def stats(a, b, valid, frames):
    """The figures above for maps ``a``, ``b`` (H×W×3) over ``valid`` (H×W×3 bool)."""
    d = np.log2(a[valid] / b[valid])
    level = np.log2(a[valid] * b[valid])
    bins = np.digitize(level, np.quantile(level, np.linspace(0, 1, 21)[1:-1]))
    sys_part = np.sqrt(np.mean([d[bins == k].mean() ** 2 for k in range(20) if np.any(bins == k)]))
    grey = cv2.cvtColor(frames[len(frames) // 2], cv2.COLOR_RGB2GRAY)
    contrast = cv2.morphologyEx(grey, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(np.float64)
    edge = np.repeat((contrast >= np.quantile(contrast, 0.8))[..., None], 3, axis=2)[valid]
    return {"rms": float(np.sqrt(np.mean(d**2))), "median": float(np.median(np.abs(d))),
            "p99": float(np.quantile(np.abs(d), 0.99)), "sys": float(sys_part),
            "edges": float(np.sum(d[edge] ** 2) / np.sum(d**2)), "n": int(d.size)}


def measured(frames, halves, keep):
    """Pixel-channels each half saw between codes LO and HI, outside the markers."""
    m = np.repeat(keep[..., None], 3, axis=2)
    for half in halves:
        m &= np.any([(frames[i] >= LO) & (frames[i] <= HI) for i in half], axis=0)
    return m


def _shifted(frame: np.ndarray, offset) -> tuple[np.ndarray, np.ndarray]:
    """``frame`` at (x - dx, y - dy), as the merge reads a shifted frame, and where that lies inside it."""
    h, w = frame.shape[:2]
    dx, dy = (0, 0) if offset is None else (int(offset[0]), int(offset[1]))
    ys, xs = np.arange(h)[:, None] - dy, np.arange(w)[None, :] - dx
    inside = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
    return frame[np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)], inside


class CurveDependentWeights(Exception):
    """The bound does not apply: the merge's weights depend on the curve (its frames fit the sensor model)."""


def _bound_row(label: str, frames, times, halves, inv, offsets, valid) -> tuple[str, dict]:
    """The "best any curve could do" row, or the reason it does not apply."""
    try:
        now, best = best_curve_bound(frames, times, halves, inv, offsets, valid)
    except CurveDependentWeights as exc:
        return label, {"skip": str(exc)}
    return label, {"rms": best, "check": now}


def _sample_weights(frames, times, inv, offsets):
    """Per frame: the shifted codes and the weight the merge gives each sample (H×W×3), guard included."""
    plan = plan_merge(frames, times, inv, None if offsets is None else np.asarray(offsets), DEFAULT_WEIGHTING,
                      None, None)
    if plan.weighting == "noise" and len(frames) > 1:  # (one frame: its weight cancels)
        raise CurveDependentWeights("this half is merged with the two-pass noise weights, which depend on the "
                                    "curve; the bound holds the weights fixed")
    ch = np.arange(3)
    codes, weights, prev = [None] * len(frames), [None] * len(frames), None
    for k in plan.order:
        z, inside = _shifted(frames[k], None if offsets is None else offsets[k])
        z = z.astype(np.intp)
        wk = plan.wtab[k][ch, z] * inside[..., None]
        if prev is not None:  # the saturation guard, as merge.cl applies it (any channel, all channels)
            pz, pin, pk = prev
            reach = (pz >= plan.cutoff) | ((pz > 0) & (plan.tab[pk][ch, pz] >= plan.guard[k]))
            wk = wk * np.where(np.any(reach, axis=2) & pin, GUARD_FACTOR, 1.0)[..., None]
        codes[k], weights[k], prev = z, wk, (z, inside, k)
    return codes, weights


def best_curve_bound(frames, times, halves, inv, offsets, valid) -> tuple[float, float]:
    """(RMS with ``inv``, RMS with the curve that minimises the disagreement itself), stops; see the docstring."""
    per_half = [_sample_weights([frames[i] for i in h], times[h], inv, None if offsets is None else
                                [offsets[i] for i in h]) for h in halves]
    sq_now = sq_best = 0.0
    n = 0
    for c in range(3):
        v = valid[..., c]
        m = int(v.sum())
        rows, cols, vals, rhs, now = [], [], [], np.zeros(m), np.zeros(m)
        for sign, h, (codes, weights) in zip((1.0, -1.0), halves, per_half):
            w = np.stack([wk[..., c][v] for wk in weights])
            w /= w.sum(axis=0)
            for j, i in enumerate(h):
                z = codes[j][..., c][v]
                rows.append(np.arange(m))
                cols.append(z)
                vals.append(sign * w[j])
                rhs += sign * w[j] * np.log(times[i])
                now += sign * w[j] * (np.log(inv[c][z]) - np.log(times[i]))
        a = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, 256))
        x = lsqr(a, rhs, atol=1e-14, btol=1e-14, iter_lim=20000)[0]
        sq_now += float(np.sum(now**2))
        sq_best += float(np.sum((a @ x - rhs) ** 2))
        n += m
    return float(np.sqrt(sq_now / n) / np.log(2)), float(np.sqrt(sq_best / n) / np.log(2))


def run_set(name: str) -> list[tuple[str, dict]]:
    frames, times = load(name)
    keep = np.ones(frames[0].shape[:2], bool)
    if name == "memorial":
        for f in frames:
            keep &= ~np.all(f == (0, 0, 255), axis=2)
    halves = (list(range(0, len(frames), 2)), list(range(1, len(frames), 2)))
    offsets = align_mtb(frames, times=times).offsets if name == "piccante_handheld" else None
    rows = []
    if name == "piccante_handheld":  # the MTB offsets refined into rotation + sub-pixel shift / perspective
        inv = calibrate_debevec(frames, times, mask=keep).inverse
        ref = align_mtb(frames, times=times).reference
        rel = [(dx - offsets[ref][0], dy - offsets[ref][1]) for dx, dy in offsets]
        for model in ("euclidean", "homography"):
            warped = warp_frames(frames, refine_registration(frames, times, inv, rel, ref, model))
            res = [merge_debevec([warped[i] for i in h], times[h], inv) for h in halves]
            valid = measured(frames, halves, keep) & np.repeat(
                ((res[0].clipped == 0) & (res[1].clipped == 0))[..., None], 3, axis=2)
            rows.append((f"debevec   hdrcap, {model} registration", stats(res[0].radiance, res[1].radiance, valid,
                                                                           frames)))
            if model == "homography":
                rows.append(_bound_row("debevec   best any curve, homography", warped, times, halves, inv, None,
                                       valid))
    for kind, solver in (("debevec", calibrate_debevec), ("robertson", calibrate_robertson)):
        curves = {"hdrcap": solver(frames, times, mask=keep).inverse,
                  "opencv curve, hdrcap merge": opencv_curve(frames, times, kind)}
        for label, inv in curves.items():
            res = [merge_debevec([frames[i] for i in h], times[h],  inv,
                                 None if offsets is None else [offsets[i] for i in h]) for h in halves]
            valid = measured(frames, halves, keep) & np.repeat(
                ((res[0].clipped == 0) & (res[1].clipped == 0))[..., None], 3, axis=2)
            rows.append((f"{kind:9s} {label}", stats(res[0].radiance, res[1].radiance, valid, frames)))
            if label == "hdrcap":  # hdrcap calibrate --sampling pairs (MTB-registered)
                pinv = solver(frames, times, mask=keep, sampling="pairs",
                              offsets=align_mtb(frames, times=times).offsets).inverse
                res_p = [merge_debevec([frames[i] for i in h], times[h], pinv,
                                       None if offsets is None else [offsets[i] for i in h]) for h in halves]
                valid_p = measured(frames, halves, keep) & np.repeat(
                    ((res_p[0].clipped == 0) & (res_p[1].clipped == 0))[..., None], 3, axis=2)
                rows.append((f"{kind:9s} hdrcap, pairs sampling", stats(res_p[0].radiance, res_p[1].radiance,
                                                                         valid_p, frames)))
            if label == "hdrcap":
                rows.append(_bound_row(f"{kind:9s} best any curve could do", frames, times, halves, inv, offsets,
                                       valid))  # the same, over the pixels the whole bracket's ghost detection finds static
                ghost = merge_debevec(frames, times, inv, offsets, deghost=True).ghost
                rows.append((f"{kind:9s} hdrcap, static ({ghost.mean():.1%} ghost)",
                             stats(res[0].radiance, res[1].radiance, valid & ~ghost[..., None], frames)))
        src = opencv_shifted(frames) if name == "piccante_handheld" else frames
        cal = opencv_curve(frames, times, kind)
        crv = np.ascontiguousarray(cal.T[:, None, ::-1]).astype(np.float32)
        maps = []
        for h in halves:
            bgr = [np.ascontiguousarray(src[i][..., ::-1]) for i in h]
            maps.append(cv2.createMergeDebevec().process(bgr, times[h].astype(np.float32), crv)[..., ::-1])
        ok = np.all(np.isfinite(maps[0]) & np.isfinite(maps[1]) & (maps[0] > 0) & (maps[1] > 0), axis=2)
        valid = measured(frames, halves, keep & ok)
        rows.append((f"{kind:9s} opencv end to end", stats(maps[0], maps[1], valid, frames)))
    return rows


def main() -> int:
    if not (DATA / "memorial" / "exposure_times.csv").is_file():
        print(f"split halves: real data not found under {DATA} (set HDRCAP_TEST_DATA); skipped")
        return 0
    print(f"Split halves (odd vs even frames in exposure order, codes {LO}..{HI}; stops)")
    print(f"{'bracket':18s} {'pipeline':40s} {'RMS':>6s} {'median':>7s} {'p99':>6s} {'sys':>6s} {'edges':>6s}")
    for name in SETS:
        if not (DATA / name / "exposure_times.csv").is_file():
            print(f"{name:18s} not found, skipped")
            continue
        for label, s in run_set(name):
            if "skip" in s:
                print(f"{name:18s} {label:40s}      —   ({s['skip']})")
                continue
            if "check" in s:
                print(f"{name:18s} {label:40s} {s['rms']:6.3f}   (same weights, this curve: {s['check']:.3f})")
                continue
            print(f"{name:18s} {label:40s} {s['rms']:6.3f} {s['median']:7.3f} {s['p99']:6.3f} "
                  f"{s['sys']:6.3f} {s['edges']:6.2f}")
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's tables into docs/benchmarks.md

    exit_published("split-halves", main)
