"""Exposure times verified from the pixels: a frame whose metadata is 1/3 stop off is caught."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.cli import main
from capture.radiance_io import read_radiance
from merge_cl.exposure import verify_exposures
from merge_cl.merge import merge_debevec
from metrics import log2_errors_after_scale, rms, seen_mask

OPTS = {"curve": "filmic", "count": 7, "ev_step": 2.0, "scene": "window", "seed": 6}
WRONG = 3
OFF = 2.0 ** (1.0 / 3.0)


def _wrong(times):
    t = np.array(times, dtype=np.float64)
    t[WRONG] *= OFF  # metadata says 1/3 stop longer than the frame really had
    return t


def test_correct_metadata_passes(sim_bracket):
    cam, br = sim_bracket(**OPTS)
    chk = verify_exposures(br.pixels, br.times_s, cam.truth.inverse_response)
    assert chk.flagged == []
    assert np.max(np.abs(chk.deviation_stops)) < 0.03


def test_frame_off_by_a_third_of_a_stop_is_caught_and_trust_pixels_restores_the_error(sim_bracket):
    cam, br = sim_bracket(**OPTS)
    inv = cam.truth.inverse_response
    chk = verify_exposures(br.pixels, _wrong(br.times_s), inv)
    assert chk.flagged == [WRONG]
    assert chk.deviation_stops[WRONG] == pytest.approx(-1.0 / 3.0, abs=0.03)
    assert "frame 3" in chk.messages()[0] and "-0.33 stop" in chk.messages()[0]
    truth = cam.truth.radiance(br.frames[0])
    m = seen_mask(truth, br.times_s, inv)
    err = {}
    for name, t in (("true", br.times_s), ("wrong", _wrong(br.times_s)), ("pixels", chk.times_pixels)):
        err[name] = rms(log2_errors_after_scale(merge_debevec(br.pixels, t, inv).radiance, truth, m))
    assert err["wrong"] > 1.5 * err["true"]
    assert err["pixels"] <= 1.05 * err["true"]


@pytest.fixture(scope="module")
def png_bracket(sim_bracket, tmp_path_factory):
    cam, br = sim_bracket(**OPTS)
    folder = tmp_path_factory.mktemp("exposure")
    paths = []
    for i, f in enumerate(br.frames):
        p = folder / f"frame{i}.png"
        assert cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    return cam, br, paths


def _cli_error(cam, br, paths, times, out, extra=()):
    assert main(["merge", *paths, "--times", *(repr(float(t)) for t in times), "--no-align", "--float32",
                 "-o", str(out), *extra]) == 0
    rad, meta = read_radiance(out)
    truth = cam.truth.radiance(br.frames[0])
    m = seen_mask(truth, br.times_s, cam.truth.inverse_response)
    return rms(log2_errors_after_scale(rad, truth, m)), meta


def test_cli_reports_the_frame_and_trust_pixels_merges_with_the_measured_ratios(png_bracket, tmp_path, capsys):
    cam, br, paths = png_bracket
    e_true, _ = _cli_error(cam, br, paths, br.times_s, tmp_path / "a.exr")
    assert "warning" not in capsys.readouterr().out
    e_wrong, _ = _cli_error(cam, br, paths, _wrong(br.times_s), tmp_path / "b.exr")
    out = capsys.readouterr().out
    assert "warning: frame3.png: exposure from the pixels" in out and "--trust-pixels" in out
    e_trust, meta = _cli_error(cam, br, paths, _wrong(br.times_s), tmp_path / "c.exr", ["--trust-pixels"])
    assert meta["exposure_source"] == "pixels"
    assert e_wrong > 1.3 * e_true
    assert e_trust <= 1.1 * e_true, (e_true, e_wrong, e_trust)
