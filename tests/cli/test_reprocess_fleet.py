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
                           "--workers", "2", "--json"], env={**os.environ, "PYTHONPATH": str(ROOT)},
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert [b["status"] for b in doc["brackets"]] == ["reduced"] * 20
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
    assert _log_error(stored.curve.inverse, core) <= min(_log_error(inv, core) for inv in singles)
    whole = slice(3, 253)
    assert _log_error(stored.curve.inverse, whole) <= np.median([_log_error(inv, whole) for inv in singles])
