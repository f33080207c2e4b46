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


def _linear_bracket(times, seed=0, h=96, w=128, e_max=30.0):
    """Frames of a linear camera (code = E * t * 128, clipped): with times from 1 ms the darkest
    frame stays below 2 % of white everywhere, as the darkest frames of a long real bracket do."""
    rng = np.random.default_rng(seed)
    e = rng.uniform(0.5, e_max, (h, w, 3))
    frames = [np.clip(np.round(e * t * 128.0), 0, 255).astype(np.uint8) for t in times]
    curve = np.tile(np.maximum(np.arange(256.0), 0.5) / 128.0, (3, 1))
    return frames, curve


def test_a_pair_too_dark_to_measure_leaves_those_frames_unverified_and_checks_the_rest():
    """memorial's two darkest frames (1/512, 1/1024 s) share ~400 well-exposed samples: the check used to be
    skipped for the whole 16-frame bracket. Now the frames tied by measured ratios are verified (a wrong one
    among them is caught) and the others are listed as unverified, their metadata kept."""
    times = np.array([0.001, 0.004, 0.016, 0.064, 0.25])
    frames, curve = _linear_bracket(times)
    wrong = times.copy()
    wrong[2] *= OFF
    chk = verify_exposures(frames, wrong, curve)
    assert chk.unverified == [0]
    assert "frames 0 and 1" in chk.unverified_reasons[0] and "co-located well-exposed samples" in chk.unverified_reasons[0]
    assert np.isnan(chk.deviation_stops[0]) and chk.times_pixels[0] == wrong[0]
    assert chk.flagged == [2]
    assert chk.deviation_stops[2] == pytest.approx(-1.0 / 3.0, abs=0.03)
    assert np.all(np.abs(chk.deviation_stops[[1, 3, 4]]) < 0.03)
    assert "frame 0: exposure not verified" in chk.unverified_messages()[0]
    assert [p[:2] for p in chk.pair_ratios] == [(1, 2), (2, 3), (3, 4)]
    # given out of exposure order, the same frames are named
    perm = [3, 0, 4, 2, 1]
    chk2 = verify_exposures([frames[i] for i in perm], wrong[perm], curve)
    assert chk2.unverified == [perm.index(0)] and chk2.flagged == [perm.index(2)]


def test_the_longest_measured_run_is_the_verified_one():
    """A black frame in the middle cuts the chain twice: the 3-frame run above it is verified, the
    2-frame run below it (whose wrong time cannot be told from a wrong run) is listed unverified."""
    times = np.array([0.002, 0.004, 0.008, 0.016, 0.032, 0.064])
    frames, curve = _linear_bracket(times)
    frames[2] = np.zeros_like(frames[2])
    wrong = times.copy()
    wrong[[0, 4]] *= OFF
    perm = [4, 1, 5, 0, 3, 2]  # any input order
    chk = verify_exposures([frames[i] for i in perm], wrong[perm], curve)
    back = {i: perm.index(i) for i in range(6)}
    assert sorted(chk.unverified) == sorted(back[i] for i in (0, 1, 2))
    assert chk.flagged == [back[4]]
    assert np.all(np.isnan(chk.deviation_stops[[back[i] for i in (0, 1, 2)]]))
    assert np.all(np.abs(chk.deviation_stops[[back[3], back[5]]]) < 0.03)
    np.testing.assert_array_equal(chk.times_pixels[[back[i] for i in (0, 1, 2)]], wrong[[0, 1, 2]])
    assert f"frames {back[2]} and {back[3]}" in chk.unverified_reasons[back[0]]


def test_no_measurable_pair_is_an_error():
    frames, curve = _linear_bracket(np.array([0.001, 0.0011]))
    with pytest.raises(ValueError, match=r"frames 0 and 1: only \d+ co-located well-exposed samples"):
        verify_exposures(frames, [0.001, 0.0011], curve)
