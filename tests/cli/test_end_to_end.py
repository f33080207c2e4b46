"""`hdrcap merge` / `hdrcap align` on PNG frames of the simulated camera, against its ground truth.

The foundation's acceptance test: filmic curve, 7 frames 2 stops apart, hand
shake up to ±12 px, frames written as PNG; the response is recovered from the
frames themselves. Radiance error ≤ 0.05 stops RMS (log2) over the pixels some
frame saw between codes 5 and 250, after one scale per channel; no pixel 0,
NaN or Inf; every true shift recovered exactly.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from capture.cli import main
from capture.radiance_io import read_radiance
from metrics import log2_errors_after_scale, rms, seen_mask

SHAKE = 12


@pytest.fixture(scope="module")
def png_bracket(sim_bracket, tmp_path_factory):
    cam, br = sim_bracket(curve="filmic", count=7, ev_step=2.0, shake=SHAKE, scene="window", seed=4)
    folder = tmp_path_factory.mktemp("bracket")
    paths = []
    for i, f in enumerate(br.frames):
        p = folder / f"frame{i}.png"
        assert cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    return cam, br, paths


def test_merge_recovers_radiance_within_005_stops(png_bracket, tmp_path, capsys):
    cam, br, paths = png_bracket
    out = tmp_path / "hdr.exr"
    times = [repr(float(t)) for t in br.times_s]
    assert main(["merge", *paths, "--times", *times, "--float32", "-o", str(out)]) == 0
    rad, meta = read_radiance(out)
    ref = len(paths) // 2  # the middle exposure is the default reference
    truth = cam.truth.radiance(br.frames[ref])
    assert rad.shape == truth.shape
    assert np.all(np.isfinite(rad)) and np.all(rad > 0)
    m = seen_mask(truth, br.times_s, cam.truth.inverse_response)
    m[: 2 * SHAKE] = m[-2 * SHAKE :] = False  # borders not covered by every shifted frame
    m[:, : 2 * SHAKE] = m[:, -2 * SHAKE :] = False
    err = log2_errors_after_scale(rad, truth, m)
    assert rms(err) <= 0.05, f"RMS error {rms(err):.4f} stops"
    assert meta["curve"] == "recovered"
    offsets = json.loads(meta["offsets"])
    expected = [list(cam.truth.expected_offset(f, br.frames[ref])) for f in br.frames]
    assert offsets == expected


def test_align_json_recovers_true_shifts(png_bracket, capsys):
    cam, br, paths = png_bracket
    assert main(["align", *paths, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    ref = [i for i, r in enumerate(rows) if r["reference"]]
    assert len(ref) == 1
    for row, f in zip(rows, br.frames):
        assert (row["dx"], row["dy"]) == cam.truth.expected_offset(f, br.frames[ref[0]])
        assert 0.0 <= row["confidence"] <= 1.0


@pytest.mark.slow
def test_true_curve_hat_dt_beats_hat(sim_bracket):
    """With the true curve, hat×Δt weights beat the paper's hat, by more as shot noise grows.

    Measured (window scene, 7 frames 2 stops apart, RMS stops): full well
    20000 e-: hat 0.025, hat×Δt 0.024 (quantisation-limited); 5000 e-: 0.057 vs
    0.047; 1000 e-: 0.21 vs 0.11.
    """
    from merge_cl.merge import merge_debevec

    errs = {}
    for full_well in (20000, 1000):
        cam, br = sim_bracket(curve="filmic", count=7, ev_step=2.0, scene="window", seed=5, full_well=full_well)
        truth = cam.truth.radiance(br.frames[0])
        m = seen_mask(truth, br.times_s, cam.truth.inverse_response)
        for w in ("hat", "hat_dt"):
            rad = merge_debevec(br.pixels, br.times_s, cam.truth.inverse_response, weighting=w).radiance
            errs[w, full_well] = rms(log2_errors_after_scale(rad, truth, m))
    assert errs["hat_dt", 20000] <= 0.03
    assert errs["hat_dt", 20000] < errs["hat", 20000]
    assert errs["hat_dt", 1000] < 0.6 * errs["hat", 1000]
