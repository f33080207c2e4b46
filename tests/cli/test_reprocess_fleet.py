"""Fleet calibration (`hdrcap calibrate --from-archive`) on a 2-worker LocalCluster: 20 simulated brackets
of one exposure series, reduced to histograms by the workers, summed, one Debevec solve; the stored curve
is compared with the simulator's ground truth and with every single bracket's own curve."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.debevec import calibrate_debevec, calibrate_debevec_histograms
from calib.robertson import calibrate_robertson_histograms
from calib.sampling import pair_counts
from merge_cl.align import align_mtb
from calib.store import CalibrationStore, CameraKey
from capture.bracket import capture_bracket, plan_bracket
from capture.cameras.sim import SimCamera
from capture.cameras.sim.response import inverse_response
from merge_cl.histogram import code_histograms

pytestmark = pytest.mark.slow  # a Dask LocalCluster of worker processes per module

ROOT = Path(__file__).resolve().parents[2]
SCENES = ("window", "sky", "lamp", "checker")


def _log_error(inverse: np.ndarray, codes: slice) -> float:
    """RMS of ln(inverse response) against the simulator's truth, both normalised at code 128."""
    truth = inverse_response("filmic")
    truth = truth / truth[:, 128:129]
    return float(np.sqrt(np.mean((np.log(inverse[:, codes]) - np.log(truth[:, codes])) ** 2)))


def test_fleet_curve_from_20_brackets_beats_the_best_single_bracket(tmp_path):
    rows, brackets = [], []
    for i in range(20):  # a camera's archive: one exposure series, the scene changing between brackets
        cam = SimCamera(scene=SCENES[i % 4], width=160, height=120, curve="filmic", seed=100 + i)
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 3, cam.supported_exposures_s()))
        names = []
        for j, f in enumerate(br.frames):
            p = tmp_path / f"b{i:02d}_f{j}.png"
            cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
            names.append(p.name)
        rows.append(",".join(names) + ",times=" + " ".join(repr(float(t)) for t in br.times_s))
        brackets.append(([f.pixels for f in br.frames], br.times_s))
    (tmp_path / "archive.csv").write_text("\n".join(rows) + "\n")
    store = tmp_path / "store.sqlite"
    proc = subprocess.run([sys.executable, "-m", "capture.cli", "calibrate", "--from-archive",
                           str(tmp_path / "archive.csv"), "--camera-id", "Sim/Fleet/1", "--store", str(store),
                           "--workers", "2", "--sampling", "bracket", "--json"],
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert [b["status"] for b in doc["brackets"]] == ["reduced"] * 20
    assert doc["sampling"] == "bracket"
    with CalibrationStore(store, readonly=True) as s:
        stored = s.current_curve(CameraKey.parse("Sim/Fleet/1"))
    assert stored.id == doc["curve_id"]
    assert stored.curve.summary["archive"]["brackets_used"] == 20
    assert stored.curve.summary["archive"]["frames"] == 60
    # the workers' reduction is exact: the same curve as summing the histograms here
    total = np.sum([code_histograms(px).transpose(1, 0, 2) for px, _ in brackets], axis=0)
    np.testing.assert_array_equal(stored.curve.inverse,
                                  calibrate_debevec_histograms(total, brackets[0][1], (120, 160)).inverse)
    core = slice(10, 246)  # the codes every frame of a series constrains; the ends are extrapolated
    singles = [calibrate_debevec(px, t).inverse for px, t in brackets]
    # as good as the best single bracket's (both at the prior's floor, ~0.003 stop: within 0.1 %)
    assert _log_error(stored.curve.inverse, core) <= 1.001 * min(_log_error(inv, core) for inv in singles)
    whole = slice(3, 253)
    assert _log_error(stored.curve.inverse, whole) <= np.median([_log_error(inv, whole) for inv in singles])


def _jpeg_archive(tmp_path: Path, n: int) -> list[tuple[list[np.ndarray], np.ndarray]]:
    """``n`` simulated 3-frame brackets saved as JPEG (quality 90, as a camera's JPEG) in a bracket list;
    returns the decoded frames and times of each."""
    rows, brackets = [], []
    for i in range(n):
        cam = SimCamera(scene=SCENES[i % 4], width=160, height=120, curve="filmic", seed=100 + i)
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 3, cam.supported_exposures_s()))
        names, pixels = [], []
        for j, f in enumerate(br.frames):
            p = tmp_path / f"b{i:02d}_f{j}.jpg"
            cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
            names.append(p.name)
            pixels.append(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB))
        rows.append(",".join(names) + ",times=" + " ".join(repr(float(t)) for t in br.times_s))
        brackets.append((pixels, br.times_s))
    (tmp_path / "archive.csv").write_text("\n".join(rows) + "\n")
    return brackets


def _calibrate(tmp_path: Path, store: Path, *extra: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "capture.cli", "calibrate", "--from-archive",
                           str(tmp_path / "archive.csv"), "--camera-id", "Sim/Fleet/1", "--store", str(store),
                           "--workers", "2", "--json", *extra], env={**os.environ, "PYTHONPATH": str(ROOT)},
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_jpeg_fleet_takes_pairs_on_registered_frames_and_robertson(tmp_path):
    """JPEG brackets: `hdrcap calibrate`'s default (pairs on MTB-registered frames) from the workers' pair
    counts, the same curve as from the counts summed here; with 20 brackets about as good as a typical
    single bracket's curve; Robertson from the same counts."""
    brackets = _jpeg_archive(tmp_path, 20)
    store = tmp_path / "store.sqlite"
    doc = _calibrate(tmp_path, store)
    assert doc["sampling"] == "pairs" and [b["status"] for b in doc["brackets"]] == ["reduced"] * 20
    hists, counts, singles = [], [], []
    for px, t in brackets:
        offsets = align_mtb(px, times=t).offsets
        hists.append(code_histograms(px).transpose(1, 0, 2))
        counts.append(pair_counts(px, t, offsets=offsets)[1])
        singles.append(calibrate_debevec(px, t, sampling="pairs", offsets=offsets).inverse)
    pairs = (np.array([[0, 1], [1, 2]]), np.sum(counts, axis=0))
    expected = calibrate_debevec_histograms(np.sum(hists, axis=0), brackets[0][1], (120, 160), sampling="pairs",
                                            pair_counts=pairs)
    with CalibrationStore(store, readonly=True) as s:
        stored = s.current_curve(CameraKey.parse("Sim/Fleet/1"))
    np.testing.assert_allclose(stored.curve.inverse, expected.inverse, rtol=1e-12)
    core = slice(10, 246)
    errors = sorted(_log_error(inv, core) for inv in singles)
    # a typical single's: within 10 % of the median (the 3-frame brackets' toe is set by the smoothness
    # prior, which pooling does not change) and better than the worse quarter (0.014–0.067 stop)
    fleet = _log_error(stored.curve.inverse, core)
    assert fleet <= 1.1 * np.median(errors) and fleet < np.percentile(errors, 75)
    # one bracket's counts are that bracket's own pair calibration, bit for bit (the reduction loses nothing)
    one = calibrate_debevec_histograms(hists[0], brackets[0][1], (120, 160), sampling="pairs",
                                       pair_counts=(pairs[0], counts[0]))
    np.testing.assert_array_equal(one.inverse, singles[0])
    rob = _calibrate(tmp_path, store, "--method", "robertson")
    assert rob["method"] == "robertson" and rob["sampling"] == "pairs"
    with CalibrationStore(store, readonly=True) as s:
        stored = s.current_curve(CameraKey.parse("Sim/Fleet/1"))
    np.testing.assert_allclose(stored.curve.inverse, calibrate_robertson_histograms(
        np.sum(hists, axis=0), brackets[0][1], (120, 160), sampling="pairs", pair_counts=pairs).inverse, rtol=1e-12)
    assert _log_error(stored.curve.inverse, core) < np.percentile(errors, 75)  # than the worse quarter of Debevec's
