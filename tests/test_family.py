"""The robustness family (bench/family_cases.py): its ground truth holds, and a fast subset of its cases meets
the accuracy bounds the defaults reach on the whole family (bench/family.py prints the whole table)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from bench.family_cases import MAX_SHIFT, N_CASES, case_indices, curve_error, make_case

# A fast subset across responses, scenes, PNG and JPEG, shifts and frame counts (global-response cases).
SUBSET = (12, 20, 24, 40, 56)


def test_family_size_and_halves():
    assert N_CASES >= 60
    a, b = case_indices("A"), case_indices("B")
    assert len(a) + len(b) == N_CASES and not set(a) & set(b)


def test_cases_are_deterministic():
    one, two = make_case(7), make_case(7)
    assert one.label == two.label
    for x, y in zip(one.frames, two.frames):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("index", (3, 12, 21))
def test_truth_explains_the_frames(index):
    """The true curve over the exposure time maps each frame's codes back to the true radiance: the median
    log2 ratio over mid codes is ~0 in every frame and channel (a wrong truth, shift or time would not be)."""
    case = make_case(index)
    assert not case.phone
    for k, frame in enumerate(case.frames):
        truth = case.radiance_at(k)
        for c in range(3):
            z = frame[..., c]
            sel = (z >= 30) & (z <= 220)
            est = case.inverse_response[c][z[sel]] / case.times_s[k]
            d = np.log2(est) - np.log2(truth[..., c][sel])
            assert abs(float(np.median(d))) < 0.03, (k, c)


def test_every_code_is_recorded_with_a_partner():
    """Each case's frames show codes 10..245 in every channel (the ramps): the curve error over those codes
    measures the solver, not codes the bracket never recorded."""
    for index in (0, 9, 22):
        case = make_case(index)
        for c in range(3):
            seen = np.zeros(256, bool)
            for f in case.frames[:-1]:  # every frame but the longest has a longer partner
                seen[np.unique(f[MAX_SHIFT:-MAX_SHIFT, MAX_SHIFT:-MAX_SHIFT, c])] = True
            assert seen[10:246].all(), (index, c, np.flatnonzero(~seen[10:246])[:5] + 10)


@pytest.fixture(scope="module")
def subset_rows():
    from bench.family import run_case

    logging.disable(logging.WARNING)  # MTB's notes about clipped frames
    try:
        return {i: {r["pipeline"]: r for r in run_case(make_case(i), ("default/debevec", "opencv/debevec"))}
                for i in SUBSET}
    finally:
        logging.disable(logging.NOTSET)


@pytest.mark.parametrize("index", SUBSET)
def test_default_pipeline_accuracy_on_the_subset(subset_rows, index):
    rows = subset_rows[index]
    ours, cv = rows["default/debevec"], rows["opencv/debevec"]
    assert "error" not in ours, ours.get("error")
    assert ours["curve"] <= CURVE_BOUND, ours
    assert ours["merge_rms"] <= MERGE_BOUND, ours
    assert not ours["bad"]
    assert ours["merge_rms"] <= cv["merge_rms"], (ours, cv)


def test_curve_error_is_scale_free():
    case = make_case(2)
    assert curve_error(case.inverse_response * 3.0, case.inverse_response) < 1e-12
    bent = case.inverse_response * np.linspace(1.0, 2.0, 256)[None, :]
    assert curve_error(bent, case.inverse_response) > 0.1
