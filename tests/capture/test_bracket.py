import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from capture.bracket import (
    Bracket,
    capture_bracket,
    nominal_shutter_speeds,
    parse_exposure_time,
    plan_bracket,
    snap_to_supported,
    true_time_for_nominal,
)
from capture.cameras.sim import SimCamera

SPEEDS = nominal_shutter_speeds()


@pytest.mark.parametrize("text,expected", [("1/60", 1 / 60), ("0.5", 0.5), ("2", 2.0), (" 1/8000 ", 1 / 8000),
                                            ("30s", 30.0), ("1e-3", 1e-3)])
def test_parse_exposure_time_valid(text, expected):
    assert parse_exposure_time(text) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("text", ["", "abc", "1/", "/60", "0", "0/1", "-1/60", "nan", "inf", "1/0", "1/60/2", "1,5"])
def test_parse_exposure_time_rejects_junk(text):
    with pytest.raises(ValueError, match="exposure time"):
        parse_exposure_time(text)


def test_third_stop_series_is_the_marked_series():
    assert SPEEDS[0] == 1 / 8000 and SPEEDS[-1] == 30.0
    for mark in (1 / 60, 1 / 80, 1 / 100, 1 / 125, 1 / 250, 1 / 15, 0.3, 1.3, 2.5):
        assert mark in SPEEDS
    assert SPEEDS == sorted(SPEEDS) and len(set(SPEEDS)) == len(SPEEDS)
    exponents = [round(3 * math.log2(s)) for s in SPEEDS]
    assert exponents == list(range(-39, -39 + len(SPEEDS)))  # exactly one mark per third stop


def test_full_and_half_stop_series():
    full = nominal_shutter_speeds(stops_fraction=1)
    assert 1 / 60 in full and 1 / 125 in full and 1 / 80 not in full
    assert [true_time_for_nominal(s) for s in full] == [2.0**k for k in range(-13, 6)]
    half = nominal_shutter_speeds(stops_fraction=2)
    assert 1 / 90 in half and 1 / 45 in half
    assert [round(2 * math.log2(s)) for s in half] == list(range(-26, -26 + len(half)))
    assert true_time_for_nominal(1 / 90, stops_fraction=2) == 2.0**-6.5
    assert nominal_shutter_speeds(1 / 100, 1 / 50) == [1 / 100, 1 / 80, 1 / 60, 1 / 50]
    with pytest.raises(ValueError):
        nominal_shutter_speeds(stops_fraction=4)
    with pytest.raises(ValueError):
        nominal_shutter_speeds(1.0, 0.5)


def test_true_times_are_powers_of_two():
    assert true_time_for_nominal(1 / 60) == 1 / 64
    assert true_time_for_nominal(1 / 125) == 1 / 128
    assert true_time_for_nominal(1 / 15) == 1 / 16
    assert true_time_for_nominal(30) == 32.0
    assert true_time_for_nominal(1 / 80) == pytest.approx(2.0 ** (-19 / 3), rel=1e-15)
    for s in SPEEDS:
        t = true_time_for_nominal(s)
        assert abs(math.log2(t / s)) < 1 / 6  # within half a third-stop of its marking
        assert 3 * math.log2(t) == pytest.approx(round(3 * math.log2(t)), abs=1e-9)
    with pytest.raises(ValueError):
        true_time_for_nominal(0.0)


def test_snap_to_supported_is_nearest_in_log():
    assert snap_to_supported(1 / 64, SPEEDS) == 1 / 60
    assert snap_to_supported(0.27, SPEEDS) == 1 / 4  # log2: 0.11 from 1/4, 0.15 from 0.3
    assert snap_to_supported(1e-6, SPEEDS) == 1 / 8000
    assert snap_to_supported(1e4, SPEEDS) == 30.0
    assert snap_to_supported(3.0, [1.0, 9.0]) == 1.0  # equal log distance -> shorter
    with pytest.raises(ValueError):
        snap_to_supported(1.0, [])
    with pytest.raises(ValueError):
        snap_to_supported(-1.0, SPEEDS)


def test_plan_bracket_default_seven_frames_two_stops():
    plan = plan_bracket(1 / 60, 2, 7, SPEEDS)
    assert plan == [1 / 4000, 1 / 1000, 1 / 250, 1 / 60, 1 / 15, 1 / 4, 1.0]
    true = np.log2([true_time_for_nominal(s) for s in plan])
    np.testing.assert_allclose(np.diff(true), 2.0, atol=1e-12)


def test_plan_bracket_collapses_at_camera_limits():
    plan = plan_bracket(1 / 8000, 1, 5, SPEEDS)
    assert plan == [1 / 8000, 1 / 4000, 1 / 2000]
    assert plan_bracket(1 / 60, 1, 1, SPEEDS) == [1 / 60]
    assert plan_bracket(1, 2, 4, [0.5, 1.0]) == [0.5, 1.0]


@pytest.mark.parametrize("args", [(1 / 60, 2, 0), (1 / 60, 0, 3), (1 / 60, -1, 3), (0, 2, 3), (-1, 2, 3),
                                  (float("nan"), 2, 3), (1 / 60, 2, 2.5)])
def test_plan_bracket_rejects_bad_arguments(args):
    with pytest.raises(ValueError):
        plan_bracket(*args, SPEEDS)


@settings(max_examples=60, deadline=None)
@given(center=st.floats(1e-5, 100), ev=st.floats(0.1, 4), count=st.integers(1, 11))
def test_plan_bracket_properties(center, ev, count):
    plan = plan_bracket(center, ev, count, SPEEDS)
    assert 1 <= len(plan) <= count
    assert plan == sorted(set(plan))
    assert all(p in SPEEDS for p in plan)
    assert snap_to_supported(center, SPEEDS) in plan or count % 2 == 0


def test_capture_bracket_sorts_and_records_times():
    cam = SimCamera(width=64, height=48)
    bracket = capture_bracket(cam, [1 / 15, 1 / 1000, 1 / 60])
    assert isinstance(bracket, Bracket) and len(bracket) == 3
    assert bracket.times_s.dtype == np.float64
    np.testing.assert_array_equal(bracket.times_s, [1 / 1024, 1 / 64, 1 / 16])
    assert [f.meta.nominal_exposure_s for f in bracket.frames] == [1 / 1000, 1 / 60, 1 / 15]
    assert [f.meta.sequence for f in bracket.frames] == [1, 2, 0]
    assert bracket.pixels[0] is bracket.frames[0].pixels
    means = [p.mean() for p in bracket.pixels]
    assert means == sorted(means)
    with pytest.raises(ValueError):
        capture_bracket(cam, [])
