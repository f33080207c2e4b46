"""The MTB offsets checked in the log-radiance domain (merge_cl.translation): exact shifts on the robustness
family's brackets that MTB misregisters, MTB's offsets kept where they are right, and the pipeline's merge
on the checked offsets."""

from __future__ import annotations

import numpy as np
import pytest

from bench.family_cases import make_case
from capture.pipeline import align_frames, process_bracket
from merge_cl.translation import check_translations


def _truth(case, ref):
    rx, ry = case.shifts[ref]
    return [(dx - rx, dy - ry) for dx, dy in case.shifts]


@pytest.mark.parametrize("index", (33, 36, 38))
def test_exact_shifts_where_mtb_misses(index):
    """Gradient, memorial and textured-block scenes whose extreme or gradient-lit frames MTB puts 20-65 px
    off: through the true curve every frame lands on its true shift, and only the missed frames move."""
    case = make_case(index)
    _, mtb, ref = align_frames(case.frames, case.times_s)
    truth = _truth(case, ref)
    assert mtb != truth  # the premise: MTB misses at least one frame here
    got = check_translations(case.frames, case.times_s, case.inverse_response, mtb, ref)
    assert got.offsets == truth
    assert got.moved == tuple(m != t for m, t in zip(mtb, truth))


def test_reduced_search_then_full_resolution():
    """With a search side below the frame's the reduced search finds the shift and the full-resolution
    refinement makes it exact; frames whose reduced search agrees with MTB keep MTB's offset."""
    case = make_case(38)
    _, mtb, ref = align_frames(case.frames, case.times_s)
    got = check_translations(case.frames, case.times_s, case.inverse_response, mtb, ref, max_side=160)
    assert got.offsets == _truth(case, ref)


def test_right_offsets_are_kept():
    """A bracket MTB registers exactly (8 frames, shifts up to 12 px): nothing moves."""
    case = make_case(2)
    _, mtb, ref = align_frames(case.frames, case.times_s)
    assert mtb == _truth(case, ref)
    got = check_translations(case.frames, case.times_s, case.inverse_response, mtb, ref)
    assert got.offsets == mtb and not got.any_moved


def test_links_without_a_common_range_keep_mtb():
    """Exposure times 2**12 apart per frame: no two frames share a stop of trusted radiance, so no link is
    judged and every offset stays MTB's (relative to the reference)."""
    case = make_case(38)
    _, mtb, ref = align_frames(case.frames, case.times_s)
    times = 4096.0 ** np.arange(len(case.frames))
    got = check_translations(case.frames, times, case.inverse_response, mtb, ref)
    assert got.offsets == mtb and not got.any_moved


def test_offsets_made_relative_to_the_reference():
    case = make_case(2)
    _, mtb, ref = align_frames(case.frames, case.times_s)
    absolute = [(dx + 5, dy - 3) for dx, dy in mtb]
    got = check_translations(case.frames, case.times_s, case.inverse_response, absolute, ref)
    assert got.offsets == mtb and got.offsets[ref] == (0, 0)


def test_sixteen_bit_frames():
    """Linear 16-bit frames (codes × 257 through a linear curve): the same exact shifts."""
    case = make_case(38)
    _, mtb, ref = align_frames(case.frames, case.times_s)
    wide = [f.astype(np.uint16) * 257 for f in case.frames]
    got = check_translations(wide, case.times_s, case.inverse_response, mtb, ref)
    assert got.offsets == _truth(case, ref)


def test_self_calibrated_merge_uses_the_checked_offsets():
    """`hdrcap merge`'s path recovers the curve on MTB's offsets, checks them, re-solves and merges on the
    true shifts: the map in the reference's coordinates matches the truth far better than the MTB-only
    merge (whose missed frame smears a quarter of the frame's structure)."""
    from bench.family import merge_errors

    case = make_case(38)
    res = process_bracket(case.frames, case.times_s, preview=False)
    assert res.offsets == _truth(case, res.reference)
    rms, _, bad = merge_errors(res.radiance, case, res.reference)
    assert not bad and rms < 0.05
    mtb = process_bracket(case.frames, case.times_s, case.inverse_response, preview=False,
                          aligned=align_frames(case.frames, case.times_s))
    assert mtb.offsets == _truth(case, mtb.reference)  # a given curve: the check runs as well


def test_offsets_checked_beforehand_are_not_checked_again():
    """The daemon's align stage checks the offsets through the run's curve (`offsets_checked=True`): the merge
    then takes them as they are for that curve, but checks again when it recovers a curve of its own."""
    case = make_case(38)
    aligned = align_frames(case.frames, case.times_s)
    truth = _truth(case, aligned[2])
    assert aligned[1] != truth
    given = process_bracket(case.frames, case.times_s, case.inverse_response, preview=False, aligned=aligned,
                            offsets_checked=True)
    assert given.offsets == aligned[1]  # taken as checked
    fresh = process_bracket(case.frames, case.times_s, preview=False, aligned=aligned, offsets_checked=True)
    assert fresh.offsets == truth  # a curve recovered here: checked through it


def test_curve_and_offsets_settle_together():
    """A wide gradient bracket whose extreme frames MTB puts 40-62 px off (case 18): the curve solved on those
    offsets is bent, so one check through it leaves frames several px off; re-solving and checking until
    nothing moves (capture.pipeline.CHECK_ROUNDS) puts every frame within 1 px."""
    case = make_case(18)
    res = process_bracket(case.frames, case.times_s, preview=False, jpeg=case.jpeg)
    truth = _truth(case, res.reference)
    assert max(max(abs(a - b) for a, b in zip(o, t)) for o, t in zip(res.offsets, truth)) <= 1


def test_a_second_start_through_the_whole_brackets_curve():
    """Case 19 (three frames of a gradient, S-curve, shifts to 40 px): MTB puts two frames 16-35 px off
    along the gradient, the pairs' curve bends to match, and the rounds from there settle 25 px off. The MTB
    offsets checked through the whole bracket's curve (no correspondence needed) start the rounds closer;
    their result agrees far better through its own curve (link_msd), so it is kept: every frame within 1 px,
    the curve within 0.05 stops."""
    from bench.family_cases import curve_error
    from capture.pipeline import _check_rounds, check_offsets, recover_curve
    from merge_cl.translation import link_msd

    case = make_case(19)
    _, mtb, ref = align_frames(case.frames, case.times_s)
    truth = _truth(case, ref)

    def resolve(offsets):
        return recover_curve(case.frames, case.times_s, case.jpeg, offsets)

    first = resolve(mtb)
    alone = _check_rounds(case.frames, case.times_s, check_translations(case.frames, case.times_s, first.inverse,
                                                                        mtb, ref), ref, resolve)
    assert max(max(abs(a - b) for a, b in zip(o, t)) for o, t in zip(alone[0], truth)) > 10  # the premise
    offsets, curve = check_offsets(case.frames, case.times_s, first.inverse, mtb, ref, resolve)
    assert max(max(abs(a - b) for a, b in zip(o, t)) for o, t in zip(offsets, truth)) <= 1
    assert curve_error(curve.inverse, case.inverse_response) <= 0.05
    assert link_msd(case.frames, case.times_s, curve.inverse, offsets) < \
        0.5 * link_msd(case.frames, case.times_s, alone[1].inverse, alone[0])


def test_link_msd_is_least_at_the_true_offsets():
    """Through the true curve, a frame moved 3 px off its true shift makes its link disagree clearly more."""
    case = make_case(33)
    _, _, ref = align_frames(case.frames, case.times_s)
    truth = _truth(case, ref)
    from merge_cl.translation import link_msd

    at = link_msd(case.frames, case.times_s, case.inverse_response, truth)
    for k in (0, len(truth) - 1):
        off = [(x + (3 if j == k else 0), y) for j, (x, y) in enumerate(truth)]
        assert link_msd(case.frames, case.times_s, case.inverse_response, off) > 1.5 * at
    ends = [0, len(truth) - 1]  # 21 stops apart: no range in common, no link to judge
    assert link_msd([case.frames[k] for k in ends], case.times_s[ends], case.inverse_response,
                    [truth[k] for k in ends]) == float("inf")
