"""A response curve's measured code range: found, recorded, kept by the store and its files, drawn, and the
extrapolation beyond it bounded by what the samples support (calib.curve.bound_extrapolation)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pytest

from calib.curve import ResponseCurve, bound_extrapolation, measured_codes
from calib.curve_file import export_curve, read_curve_file
from calib.store import CalibrationStore, CameraKey

DATA = Path(os.environ.get("HDRCAP_TEST_DATA", Path(__file__).resolve().parents[2] / ".." / "shared" / "data"))


def _runaway_toe() -> ResponseCurve:
    """A gamma-like curve whose lowest constrained codes (10..17) fall 1.5 stops per code, as Debevec's
    solve puts memorial's film floor, and whose codes 0..9 continue that line (the solver's extrapolation)."""
    z = np.arange(256, dtype=np.float64)
    g = 2.2 * np.log((z + 1.0) / 129.0)  # ln g, a gamma-2.2-like response
    g[:18] = g[18] - 1.5 * np.log(2.0) * (18 - z[:18])  # the runaway toe
    unc = np.zeros((3, 256), bool)
    unc[:, :10] = True
    unc[:, 250:] = True
    return ResponseCurve(inverse=np.exp(np.tile(g - g[128], (3, 1))), method="test", residual=0.1,
                         unconstrained=unc)


def test_measured_range_stops_at_steps_of_more_than_a_stop():
    c = _runaway_toe()
    rng = measured_codes(np.log(c.inverse), ~c.unconstrained)
    # codes 10..17 step 1.5 stops: not measurements; from 18 up the curve is gamma-like; 249 the last constrained
    assert rng.tolist() == [[18, 249]] * 3


def test_extrapolation_is_bounded_by_the_measured_toe_and_recorded():
    c = bound_extrapolation(_runaway_toe())
    g = np.log2(c.inverse)
    lo, hi = 18, 249
    assert c.measured.tolist() == [[lo, hi]] * 3 and c.summary["measured_codes"] == [[lo, hi]] * 3
    # the runaway line falls faster than a linear toe from code 18 everywhere: clipped to that bound
    zz = np.arange(lo)
    np.testing.assert_allclose(g[0, :lo], g[0, lo] + np.log2((zz + 1.0) / (lo + 1.0)), atol=1e-9)
    assert g[0, lo] - g[0, 0] < 4.3  # log2(19); the runaway line put code 0 27 stops below code 18
    # inside the measured range the values are the solver's (up to the renormalisation at code 128)
    src = np.log2(_runaway_toe().inverse)
    np.testing.assert_allclose(g[:, lo : hi + 1], src[:, lo : hi + 1], atol=1e-12)
    assert np.all(np.diff(c.inverse, axis=1) > 0) and np.allclose(c.inverse[:, 128], 1.0)
    assert c.unconstrained[:, :lo].all() and c.unconstrained[:, hi + 1 :].all()
    # the shoulder: the solver's own (gentle) values stay, under the mirrored bound
    np.testing.assert_allclose(g[:, hi:], src[:, hi:], atol=1e-12)
    assert np.all(g[0, hi:] <= g[0, hi] + np.log2((256 - hi) / (256.0 - np.arange(hi, 256))) + 1e-12)


def test_a_gentle_toe_is_kept():
    """A solver's extrapolation that falls no faster than a linear sensor's toe is not touched."""
    c = _runaway_toe()
    g = np.log(c.inverse.copy())
    g[:, :18] = g[:, 18:19] - 0.01 * (18 - np.arange(18))
    gentle = ResponseCurve(inverse=np.exp(g), method="t", residual=0.0, unconstrained=c.unconstrained)
    b = bound_extrapolation(gentle)
    np.testing.assert_allclose(b.inverse, gentle.inverse, rtol=1e-12)
    assert b.measured.tolist() == [[10, 249]] * 3


def test_a_bounded_curve_is_unchanged_by_bounding_again():
    c = bound_extrapolation(_runaway_toe())
    again = bound_extrapolation(c)
    np.testing.assert_allclose(again.inverse, c.inverse, rtol=1e-12)
    assert again.measured.tolist() == c.measured.tolist()


def test_file_curves_are_measured_everywhere_and_bad_records_refused():
    c = ResponseCurve(inverse=np.tile(np.linspace(0.01, 2.0, 256), (3, 1)), method="file:csv",
                      residual=float("nan"), unconstrained=np.zeros((3, 256), bool))
    assert c.measured.tolist() == [[0, 255]] * 3
    with pytest.raises(ValueError, match="measured_codes"):
        ResponseCurve(inverse=c.inverse, method="x", residual=0.0, unconstrained=c.unconstrained,
                      summary={"measured_codes": [[10, 5], [0, 255], [0, 255]]})


def test_store_and_json_keep_the_measured_range(tmp_path):
    c = bound_extrapolation(_runaway_toe())
    key = CameraKey("Make", "Model", "1")
    with CalibrationStore(tmp_path / "s.db") as store:
        store.add_curve(key, c)
        stored = store.current_curve(key)
    assert stored.curve.measured.tolist() == [[18, 249]] * 3
    path = export_curve(stored, tmp_path / "c.json")
    back, _, _ = read_curve_file(path)
    assert back.measured.tolist() == [[18, 249]] * 3


def test_sim_camera_curve_is_measured_over_its_codes(sim_bracket):
    """A bracket that measures its codes: the range spans the codes its frames showed, and the bound
    leaves the recovered curve as close to the truth as before inside it."""
    from calib.debevec import calibrate_debevec

    cam, br = sim_bracket(curve="filmic", count=7, ev_step=1.5, scene="window", width=240, height=180)
    c = calibrate_debevec(br.pixels, br.times_s)
    lo, hi = c.measured[:, 0], c.measured[:, 1]
    assert np.all(lo <= 12) and np.all(hi >= 240)
    truth = cam.truth.inverse_response / cam.truth.inverse_response[:, 128:129]
    for ch in range(3):
        z = np.arange(lo[ch], hi[ch] + 1)
        err = np.log2(c.inverse[ch, z] / truth[ch, z])
        assert np.sqrt(np.mean(err**2)) < 0.1


def test_memorial_toe_stays_near_the_measured_codes():
    """memorial's Debevec curve: code 0 used to lie at 2^-31..2^-35.6 (the solver's toe ran 1.5 stops per
    code below the film's floor); bounded, it stays within a few stops of the lowest measured code."""
    from calib.debevec import calibrate_debevec
    from capture.frames import read_frame

    folder = DATA / "memorial"
    listing = folder / "exposure_times.csv"
    if not listing.is_file():
        pytest.skip(f"real data 'memorial' not found under {DATA} (set HDRCAP_TEST_DATA)")
    rows = list(csv.DictReader(listing.open()))
    px = [read_frame(folder / r["filename"]).pixels for r in rows]
    times = np.array([float(r["exposure_time_s"]) for r in rows])
    marker = np.zeros(px[0].shape[:2], bool)
    for p in px:
        marker |= np.all(p == (0, 0, 255), axis=2)
    c = calibrate_debevec(px, times, mask=~marker)
    g = np.log2(c.inverse)
    for ch in range(3):
        lo, hi = (int(v) for v in c.measured[ch])
        assert 5 <= lo <= 40 and hi >= 250, (ch, lo, hi)
        assert g[ch, lo] - g[ch, 0] <= np.log2(lo + 1) + 1e-9 and g[ch, 0] > -13.0, (ch, g[ch, 0], g[ch, lo])
        assert np.all(np.diff(g[ch, lo : hi + 1]) <= 1.0 + 1e-9)  # no step of more than a stop inside
