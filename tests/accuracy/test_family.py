"""The robustness family (bench/family_cases.py): its ground truth holds, and a fast subset of its cases meets
the accuracy bounds the defaults reach on the whole family (bench/family.py prints the whole table)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from bench.family_cases import N_CASES, case_indices, curve_error, make_case

# A fast subset from both halves across responses, scenes, PNG and JPEG, shifts 4..40 and 3..7 frames
# (global-response cases), with the bounds the defaults reach on them (the whole family's worst cases are
# far above: bench/family.py). The whole-bracket sampling for lossless frames fails the curve bound on
# case 12, and pairs with the weaker smoothness on case 28.
SUBSET = (12, 28, 40, 17, 25, 43)
CURVE_BOUND = 0.10
MERGE_BOUND = 0.11


def test_family_size_and_halves():
    assert N_CASES >= 60
    a, b = case_indices("A"), case_indices("B")
    assert len(a) + len(b) == N_CASES and not set(a) & set(b)


def test_cases_are_deterministic():
    one, two = make_case(7), make_case(7)
    assert one.label == two.label
    for x, y in zip(one.frames, two.frames):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("index", (3, 12, 22))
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


def test_both_ends_of_the_code_range_are_recorded():
    """Each case's frames but the longest (each has a longer partner) show the toe (codes 10..30) and the
    shoulder (225..245) in every channel (the ramps): the curve error over codes 10..245 measures the solver,
    not ends the bracket never recorded (the middle may have gaps: piecewise-flat scenes are spiky)."""
    for index in (0, 9, 22):
        case = make_case(index)
        for c in range(3):
            seen = np.zeros(256, bool)
            for f in case.frames[:-1]:  # every frame but the longest has a longer partner
                seen[np.unique(f[..., c])] = True
            ends = np.r_[10:31, 225:246]
            # the ramps step by under two codes per pixel: a single code may be skipped, not a run of them
            assert not (~seen[ends][:-1] & ~seen[ends][1:]).any(), (index, c, ends[~seen[ends]][:5])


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


# The worst case of half A for the default Debevec (bench/family.py): a black offset of 4.5 codes, gamma 2.48,
# 5151 e- full well and 4.3 e- read noise, so codes below ~19 record less exposure than the read noise. The
# ground truth's code oracle (the median exposure behind each recorded code) is itself far off the true
# curve, nearly all of it in the toe: what the bracket measures there is noise, not the curve.
WORST_TOE_CASE = 14


@pytest.mark.slow
def test_worst_case_error_sits_in_the_unmeasured_toe():
    """On the worst diagnosed case the default curve is within 0.35 stops RMS of the truth over the mid codes
    and shoulder (41..245), and its toe error (10..40) is no more than 0.25 stops above the code oracle's: the
    curve is as far off as the bracket's own codes are."""
    from bench.family import code_oracle, region_errors, run_case

    case = make_case(WORST_TOE_CASE)
    logging.disable(logging.WARNING)
    try:
        row = {r["pipeline"]: r for r in run_case(case, ("default/debevec",), merge=False)}["default/debevec"]
    finally:
        logging.disable(logging.NOTSET)
    oracle = region_errors(code_oracle(case), case.inverse_response)
    assert "error" not in row, row.get("error")
    assert max(row["mid"], row["shoulder"]) <= 0.35, row  # mid/shoulder carry the toe's scale offset
    assert oracle["toe"] >= 0.5  # the codes themselves are far from the truth in the toe
    assert row["toe"] <= oracle["toe"] + 0.25, (row, oracle)


@pytest.mark.slow
@pytest.mark.parametrize("index", [i for i in SUBSET if i in (12, 17, 25, 43)])
def test_mitsunaga_nayar_returns_a_curve_on_the_subset(index):
    """Every global-response case of the fast subset with at least 4 frames gets a Mitsunaga-Nayar curve
    (the paper's fit, or its monotone fallback where no order of the paper's fit is positive and increasing),
    strictly increasing and normalised at code 128."""
    from calib.mitsunaga_nayar import calibrate_mitsunaga_nayar

    case = make_case(index)
    assert len(case.frames) >= 4 and not case.phone
    curve = calibrate_mitsunaga_nayar(case.frames, case.times_s)
    assert curve.params["fit"] in ("least-squares", "monotone-bernstein-nnls")
    assert (np.diff(curve.inverse, axis=1) > 0).all()
    assert np.allclose(curve.inverse[:, 128], 1.0)
    assert curve_error(curve.inverse, case.inverse_response) <= 0.30


def test_curve_error_is_scale_free():
    case = make_case(2)
    assert curve_error(case.inverse_response * 3.0, case.inverse_response) < 1e-12
    bent = case.inverse_response * np.linspace(1.0, 2.0, 256)[None, :]
    assert curve_error(bent, case.inverse_response) > 0.1


def test_phone_bracket_is_reported_in_the_merged_file(tmp_path, capsys):
    """A phone-processed case (its long frames darker than their metadata): `hdrcap merge` prints the frames
    the pixels disagree with and records them in the map's attributes."""
    from PIL import Image

    from capture.cli import EXIT_OK, main
    from capture.radiance_io import read_radiance

    case = make_case(5)
    assert case.phone
    paths = []
    for k, f in enumerate(case.frames):
        p = tmp_path / f"p{k}.png"
        Image.fromarray(f).save(p)
        paths.append(str(p))
    out = tmp_path / "phone.exr"
    assert main(["merge", *paths, "--times", *[repr(float(t)) for t in case.times_s], "-o", str(out)]) == EXIT_OK
    printed = capsys.readouterr().out
    _, meta = read_radiance(out)
    assert "exposure_check" in meta
    named = [p.split(":")[0] for p in meta["exposure_check"].split("; ")]
    assert named and all(n in printed for n in named)


def test_clipped_surroundings_narrow_where_they_leave_too_few_samples():
    """Case 57 (three frames of sunlit flat blocks, PNG): outside 8 px of every clipped pixel the pairs keep
    too few tuples for the solve; the default takes them again 4 px out, not the whole bracket's
    histograms, whose curve is 0.35 stops off here."""
    from calib.debevec import calibrate_debevec
    from capture.pipeline import align_frames, recover_curve

    case = make_case(57)
    _, offsets, _ = align_frames(case.frames, case.times_s)
    with pytest.raises(ValueError, match="under-determined"):
        calibrate_debevec(list(case.frames), case.times_s, sampling="pairs", offsets=offsets, clip_radius=8)
    curve = recover_curve(case.frames, case.times_s, False, offsets)
    assert curve.params["sampling"].endswith("clip-radius-4"), curve.params
    assert curve_error(curve.inverse, case.inverse_response) <= 0.05
    assert curve_error(calibrate_debevec(list(case.frames), case.times_s).inverse, case.inverse_response) > 0.2


@pytest.mark.slow
def test_mitsunaga_nayar_pairs_on_registered_frames():
    """Mitsunaga-Nayar on the pairs of registered frames (``hdrcap calibrate``'s default): case 43 (blocks
    shifted up to 40 px, JPEG) has whole-bracket histograms that no shift-free correspondence explains; case
    38's two longest frames keep no tuple away from their clipping, so that ratio stays nominal instead of
    the bracket being refused; on case 33 (raw MTB offsets, some frames misregistered) the fit, left free, ran
    one ratio to a seventh of its mark: the ratios stay within their span of the nominal ones."""
    from calib.mitsunaga_nayar import RATIO_SPAN_STOPS, calibrate_mitsunaga_nayar
    from capture.pipeline import align_frames

    def both(index):
        case = make_case(index)
        _, offsets, _ = align_frames(case.frames, case.times_s)
        return case, calibrate_mitsunaga_nayar(case.frames, case.times_s), \
            calibrate_mitsunaga_nayar(case.frames, case.times_s, sampling="pairs", offsets=offsets)

    case, bracket, pairs = both(43)
    assert curve_error(pairs.inverse, case.inverse_response) <= 0.03 < 0.2 < curve_error(bracket.inverse,
                                                                                          case.inverse_response)
    assert np.allclose(pairs.summary["ratios_estimated"], pairs.summary["ratios_nominal"], rtol=0.05)
    assert pairs.params["sampling"].endswith("pairs/clip-radius-8") and pairs.params["ratios_nominal_kept"] == []
    case, _, pairs = both(38)
    assert pairs.params["ratios_nominal_kept"] == [len(case.frames) - 2]
    assert pairs.summary["ratios_estimated"][-1] == pytest.approx(pairs.summary["ratios_nominal"][-1], rel=1e-12)
    assert curve_error(pairs.inverse, case.inverse_response) <= 0.02
    case, _, pairs = both(33)
    stops = np.log2(np.divide(pairs.summary["ratios_estimated"], pairs.summary["ratios_nominal"]))
    assert np.abs(stops).max() <= RATIO_SPAN_STOPS + 1e-9 and np.abs(stops).max() > 0.9 * RATIO_SPAN_STOPS
