"""hdrcap's solvers and merge against OpenCV on the robustness family (``bench/family_cases.py``).

Per pipeline and half of the family (A: the cases defaults are chosen on, B: the others), the worst case,
90th percentile and median of

* the curve error: stops RMS over codes 10..245 against the true inverse response, one scale per channel;
* the self-calibrated, aligned merge against the true radiance: RMS and 99th percentile of the log2 error,
  one scale per channel, over the pixels some frame saw between codes 20 and 250 (from the truth), inside a
  border of the case's largest shift; ``bad`` counts the cases whose map has a 0, NaN or Inf pixel;

and ``fail`` the cases where the solver refused the bracket, ``>cv`` those whose merge is worse than
OpenCV's Debevec pipeline (AlignMTB + CalibrateDebevec + MergeDebevec) on the same case. Phone-processed
cases (no single global response) are reported in their own rows and are not part of the targets.

Pipelines: ``debevec``/``robertson`` with ``bracket`` or ``pairs`` sampling (pairs on the MTB offsets),
``default`` (what ``hdrcap merge`` recovers for the bracket, and ``hdrcap calibrate --from``'s Robertson;
both with the MTB offsets checked through the curve, :func:`capture.pipeline.check_offsets`, the curve re-solved
where frames moved), ``mtb-only/debevec`` (the default on the MTB offsets alone),
``before/...`` (the rule these defaults replaced: whole-bracket histograms for lossless frames, pairs with
smoothness 4 for JPEG), ``mitsunaga-nayar`` (as ``hdrcap calibrate --method mitsunaga-nayar`` solves it: pairs
on the checked offsets, the whole bracket where they are refused), ``mitsunaga-nayar/bracket`` (the whole
bracket's histograms), ``true curve`` (the merge's floor with the curve known), ``code
oracle`` (:func:`code_oracle`: from the ground truth, the median exposure behind each recorded code: how far the
bracket's codes themselves stand from the true curve), OpenCV's Debevec and Robertson. The worst-case list
splits each curve error into its toe (codes 10..40), mid codes and shoulder (215..245).

    .venv/bin/python bench/family.py [--half A|B] [--cases 0,3,9] [--pipelines debevec/bracket,...] [--csv F]
                                     [--curves-only] [--weighting noise|hat_dt|hat]
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from bench.family_cases import FamilyCase, case_indices, curve_error, make_case  # noqa: E402
from capture.pipeline import align_frames, check_offsets, cut_off_range, recover_curve  # noqa: E402
from merge_cl.merge import merge_debevec  # noqa: E402
from metrics import log2_errors_after_scale, rms, seen_mask  # noqa: E402

#: Lowest code a frame must have recorded a pixel at (from the truth) for the pixel to count in the merge error:
#: the family's deep-shadow ramp reaches far below what any frame records with a usable signal (at 2000 e- and
#: gamma 2.2 code 5 holds 0.3 e-), and those pixels would measure the noise, not the curve or the merge.
MERGE_LO = 20

PIPELINES = ("default/debevec", "mtb-only/debevec", "before/debevec", "default/robertson", "before/robertson", "debevec/bracket", "debevec/pairs", "robertson/bracket",
             "robertson/pairs", "mitsunaga-nayar", "mitsunaga-nayar/bracket", "true curve", "code oracle", "opencv/debevec", "opencv/robertson")

#: Code ranges of the curve error's parts in the worst-case list: toe, mid codes, shoulder.
REGIONS = {"toe": (10, 40), "mid": (41, 214), "shoulder": (215, 245)}


def code_oracle(case: FamilyCase) -> np.ndarray:
    """Per channel and code, the median true exposure of the pixels that recorded the code (every frame).

    Not a solver: it reads the ground truth. It is the curve a solver that maps codes to exposures without a
    noise model approaches at best, so where it is far from the true curve (codes whose exposure is below the
    read noise, the toe of a lifted-shadow response) the bracket does not measure the true curve there."""
    inv = np.array(case.inverse_response, dtype=np.float64)
    x = [case.radiance_at(k) * t for k, t in enumerate(case.times_s)]
    for c in range(3):
        z = np.concatenate([f[..., c].ravel() for f in case.frames])
        e = np.concatenate([v[..., c].ravel() for v in x])
        order = np.argsort(z, kind="stable")
        z, e = z[order], e[order]
        edges = np.searchsorted(z, np.arange(257))
        for code in range(256):
            if edges[code + 1] > edges[code]:
                inv[c, code] = max(float(np.median(e[edges[code] : edges[code + 1]])), 1e-12)
    return inv


def region_errors(inverse: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """The curve error's deviation (one scale per channel over codes 10..245) as RMS over each of
    :data:`REGIONS`: where on the curve the error sits."""
    d = np.log2(inverse[:, 10:246]) - np.log2(truth[:, 10:246])
    d -= d.mean(axis=1, keepdims=True)
    return {k: float(np.sqrt(np.mean(d[:, lo - 10 : hi - 9] ** 2))) for k, (lo, hi) in REGIONS.items()}


def hdrcap_curve(name: str, case: FamilyCase, mtb_offsets):
    """The curve pipeline ``name`` recovers from the case's frames: a :class:`calib.curve.ResponseCurve`
    (its measured code range goes to the merge, as ``hdrcap merge`` passes it), or the inverse response
    itself for the true curve and the code oracle (ValueError if the solver refuses)."""
    from calib.debevec import calibrate_debevec
    from calib.mitsunaga_nayar import calibrate_mitsunaga_nayar
    from calib.robertson import calibrate_robertson
    from capture.commands.calibrate import default_sampling, solve
    from capture.pipeline import recover_curve

    frames, times = case.frames, case.times_s
    if name == "true curve":
        return case.inverse_response
    if name == "code oracle":
        return code_oracle(case)
    if name in ("default/debevec", "mtb-only/debevec"):
        return recover_curve(frames, times, case.jpeg, mtb_offsets)
    if name == "default/robertson":  # as `hdrcap calibrate --from` solves it, with its fallback
        sampling = default_sampling(case.jpeg)
        try:
            return solve("robertson", frames, times, None, sampling)
        except ValueError:
            if sampling == "bracket":
                raise
            return solve("robertson", frames, times, None, "bracket")
    if name.startswith("before/"):  # the rule these defaults replace: bracket histograms for lossless frames,
        # pairs (smoothness 4) for JPEG, bracket histograms where the pairs are too few
        fn = calibrate_debevec if name == "before/debevec" else calibrate_robertson
        if case.jpeg:
            try:
                return fn(frames, times, sampling="pairs", offsets=mtb_offsets,
                          **({"smoothness": 4.0} if fn is calibrate_debevec else {}))
            except ValueError:
                pass
        return fn(frames, times, **({"smoothness": 4.0} if fn is calibrate_debevec else {}))
    if name == "mitsunaga-nayar":  # as `hdrcap calibrate --method mitsunaga-nayar` solves it, with its fallback
        try:
            return solve("mitsunaga-nayar", frames, times, None, default_sampling(case.jpeg))
        except ValueError:
            return calibrate_mitsunaga_nayar(frames, times)
    if name == "mitsunaga-nayar/bracket":
        return calibrate_mitsunaga_nayar(frames, times)
    solver, sampling = name.split("/")
    fn = calibrate_debevec if solver == "debevec" else calibrate_robertson
    if sampling == "bracket":
        return fn(frames, times)
    return fn(frames, times, sampling="pairs", offsets=mtb_offsets)


def opencv_pipeline(case: FamilyCase, solver: str) -> tuple[np.ndarray, np.ndarray, int]:
    """OpenCV end to end: AlignMTB to the middle frame, CalibrateX, MergeDebevec. (radiance, 3×256, ref)."""
    bgr = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in case.frames]
    ref = len(bgr) // 2
    mtb = cv2.createAlignMTB()
    grey = [cv2.cvtColor(b, cv2.COLOR_BGR2GRAY) for b in bgr]
    aligned = [mtb.shiftMat(b, np.array(mtb.calculateShift(grey[ref], g))) for b, g in zip(bgr, grey)]
    t = np.asarray(case.times_s, np.float32)
    cal = cv2.createCalibrateDebevec() if solver == "debevec" else cv2.createCalibrateRobertson()
    resp = cal.process(aligned, t)
    rad = cv2.createMergeDebevec().process(aligned, t, resp)
    inv = resp.reshape(256, 3)[:, ::-1].T.astype(np.float64)
    return cv2.cvtColor(rad, cv2.COLOR_BGR2RGB), np.maximum(inv, 1e-12), ref


def merge_errors(rad: np.ndarray, case: FamilyCase, ref: int) -> tuple[float, float, bool]:
    """(RMS, 99th percentile of |log2 error|, any 0/NaN/Inf pixel) of a map in frame ``ref``'s coordinates."""
    truth = case.radiance_at(ref)
    mask = seen_mask(truth, case.times_s, case.inverse_response, MERGE_LO, 250)
    b = max(abs(v) for s in case.shifts for v in s) + 2
    inner = np.zeros(mask.shape[:2], bool)
    inner[b:-b, b:-b] = True
    mask &= inner[..., None]
    bad = bool((~np.isfinite(rad) | (rad <= 0)).any())
    e = log2_errors_after_scale(np.where(np.isfinite(rad) & (rad > 0), rad, 1e-30), truth, mask)
    return rms(e), float(np.percentile(np.abs(e), 99)), bad


def run_case(case: FamilyCase, pipelines, merge: bool = True, weighting: str = "noise") -> list[dict]:
    """One row per pipeline: curve error (and its toe / mid / shoulder parts), merge RMS / p99 / bad, or the
    refusal (hdrcap's merges with ``weighting``). ``merge=False``: the curves only (the merge columns stay
    empty)."""
    _, offsets, ref = align_frames(case.frames, case.times_s)
    mtb = offsets  # relative to the reference: pair sampling needs only the frames' relative shifts
    rows = []
    for name in pipelines:
        row = dict(case=case.index, half=case.half, phone=case.phone, pipeline=name, label=case.label)
        try:
            if name.startswith("opencv/"):
                rad, inv, r = opencv_pipeline(case, name.split("/")[1])
            else:
                got = hdrcap_curve(name, case, mtb)
                inv, measured = (got.inverse, got.measured) if hasattr(got, "inverse") else (got, None)
                offs = offsets
                if name == "default/debevec":  # as `hdrcap merge` self-calibrates: the check, the curve re-solved
                    offs, again = check_offsets(case.frames, case.times_s, inv, offsets, ref,
                                                lambda o: recover_curve(case.frames, case.times_s, case.jpeg, o))
                    if again is not None:
                        inv, measured = again.inverse, again.measured
                elif not name.startswith(("mtb-only/", "before/", "opencv/")):  # a given curve: checked offsets
                    offs, _ = check_offsets(case.frames, case.times_s, inv, offsets, ref)
                rad = merge_debevec(case.frames, case.times_s, inv, offs, weighting=weighting,
                                    measured=cut_off_range(measured)).radiance if merge else None
                r = ref
        except ValueError as exc:
            row.update(error=" ".join(str(exc).split())[:120])
            rows.append(row)
            continue
        m_rms, m_p99, bad = merge_errors(rad, case, r) if rad is not None else (np.nan, np.nan, False)
        row.update(curve=curve_error(inv, case.inverse_response), merge_rms=m_rms, merge_p99=m_p99, bad=bad,
                   **region_errors(inv, case.inverse_response))
        rows.append(row)
    return rows


def _q(values, q):
    return float(np.percentile(values, q)) if len(values) else float("nan")


def summarise(rows: list[dict], half: str, phone: bool) -> None:
    sel = [r for r in rows if r["half"] == half and r["phone"] == phone]
    if not sel:
        return
    cv = {r["case"]: r.get("merge_rms") for r in sel if r["pipeline"] == "opencv/debevec"}
    kind = "phone-processed" if phone else "global-response"
    n = len({r["case"] for r in sel})
    print(f"\nhalf {half}, {kind} cases ({n}); curve: stops RMS 10..245; merge: stops, RMS and p99")
    print("| pipeline | curve worst | p90 | median | merge RMS worst | p90 | median | p99 worst | bad | fail | >cv |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in dict.fromkeys(r["pipeline"] for r in sel):
        ok = [r for r in sel if r["pipeline"] == name and "error" not in r]
        fail = sum(1 for r in sel if r["pipeline"] == name and "error" in r)
        c = [r["curve"] for r in ok]
        m = [r["merge_rms"] for r in ok]
        p = [r["merge_p99"] for r in ok]
        worse = sum(1 for r in ok if cv.get(r["case"]) is not None and r["merge_rms"] > cv[r["case"]])
        print(f"| {name} | {max(c, default=np.nan):.3f} | {_q(c, 90):.3f} | {_q(c, 50):.3f} | "
              f"{max(m, default=np.nan):.3f} | {_q(m, 90):.3f} | {_q(m, 50):.3f} | {max(p, default=np.nan):.3f} | "
              f"{sum(r['bad'] for r in ok)} | {fail} | {worse} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--half", choices=("A", "B"), default=None)
    ap.add_argument("--cases", default=None, help="comma-separated case indices")
    ap.add_argument("--pipelines", default=",".join(PIPELINES))
    ap.add_argument("--csv", default=None, help="write every row to this CSV file")
    ap.add_argument("--worst", type=int, default=5, help="list the N worst cases of the first pipeline")
    ap.add_argument("--curves-only", action="store_true", help="recover the curves, skip the merges")
    ap.add_argument("--weighting", default="noise", help="hdrcap's merge weighting (default noise)")
    args = ap.parse_args(argv)
    idx = [int(v) for v in args.cases.split(",")] if args.cases else case_indices(args.half)
    pipelines = args.pipelines.split(",")
    rows: list[dict] = []
    t0 = time.perf_counter()
    for i in idx:
        rows += run_case(make_case(i), pipelines, merge=not args.curves_only, weighting=args.weighting)
        print(f"case {i} done, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    print(f"{len(idx)} cases, {time.perf_counter() - t0:.0f} s")
    for half in ("A", "B"):
        for phone in (False, True):
            summarise(rows, half, phone)
    key = pipelines[0]
    ranked = sorted((r for r in rows if r["pipeline"] == key and "error" not in r), key=lambda r: -r["curve"])
    print(f"\nworst cases of {key} (curve, its toe/mid/shoulder RMS, merge RMS):")
    for r in ranked[: args.worst]:
        print(f"  #{r['case']} {r['curve']:.3f} ({r['toe']:.3f}/{r['mid']:.3f}/{r['shoulder']:.3f}) "
              f"{r['merge_rms']:.3f}  {r['label']}")
    for r in rows:
        if "error" in r:
            print(f"  refused: #{r['case']} {r['pipeline']}: {r['error']}")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["case", "half", "phone", "pipeline", "curve", *REGIONS,
                                              "merge_rms", "merge_p99", "bad", "error", "label"])
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
