"""Per-frame processing detection (merge_cl.processing) on the robustness family's cases with their ground
truth: it fires on phone-processed brackets (per-frame gain, noise reduction, local tone mapping) and not on
brackets of one global response, and the merged file records it."""

from __future__ import annotations

import numpy as np
import pytest

from bench.family_cases import case_indices, make_case
from capture.pipeline import align_frames, process_bracket
from merge_cl.exposure import verify_exposures
from merge_cl.processing import EXPOSURE_STOPS, check_processing


def _check(index: int):
    case = make_case(index)
    _, offsets, _ = align_frames(case.frames, case.times_s)
    inv = case.inverse_response
    return case, check_processing(case.frames, case.times_s, inv, offsets,
                                  verify_exposures(case.frames, case.times_s, inv, offsets))


@pytest.mark.parametrize("index", (13, 29))
def test_fires_on_phone_cases(index):
    case, check = _check(index)
    assert case.phone and check.detected
    assert check.exposure_stops > EXPOSURE_STOPS and check.exposure_frame is not None
    assert "stop" in check.describe() and "exposure_stops=" in check.attribute()


@pytest.mark.parametrize("index", (3, 16, 7))
def test_silent_on_global_response_cases(index):
    """With the true curve a global-response bracket keeps its ratios: both measures stay small."""
    case, check = _check(index)
    assert not case.phone and not check.detected
    assert check.exposure_stops < 0.2 and check.local_gain_stops < 0.06


def test_the_file_records_it():
    phone, plain = make_case(29), make_case(16)
    for case, expect in ((phone, True), (plain, False)):
        r = process_bracket(case.frames, case.times_s, case.inverse_response, preview=False, verify=True)
        meta, _ = r.attributes("sim")
        assert ("per_frame_processing" in meta) == expect
        assert r.processing is not None and r.processing.detected == expect


def test_both_halves_hold_phone_cases():
    for half in ("A", "B"):
        phones = [i for i in case_indices(half) if i % 8 == 5]  # the generator's phone cases
        assert len(phones) == 4
    assert make_case(13).phone and make_case(13).half == "A" and make_case(5).half == "B"
    assert np.isclose(len(case_indices("A")), len(case_indices("B")))


@pytest.mark.parametrize("index, expect", ((14, False), (5, True)))
def test_calibrate_notes_processing_on_the_offsets_merge_would_use(tmp_path, capsys, index, expect):
    """``hdrcap calibrate --from`` judges the bracket on the offsets checked through its curve, as ``hdrcap
    merge`` does: case 14 (one global response) has frames MTB puts pixels off, which on raw MTB offsets
    read as per-frame processing; case 5 is phone-processed."""
    import cv2

    from capture.cli import main

    case = make_case(index)
    assert case.phone == expect and not case.jpeg
    paths = []
    for k, f in enumerate(case.frames):
        paths.append(tmp_path / f"f{k}.png")
        assert cv2.imwrite(str(paths[-1]), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    rc = main(["calibrate", "--from", *map(str, paths), "--times", *(repr(float(t)) for t in case.times_s),
               "--camera-id", "fam/case/1", "--store", str(tmp_path / "s.sqlite")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert ("note: the frames do not follow one global response" in out) == expect, out
