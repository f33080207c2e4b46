"""MTB bracket alignment (merge_cl/align.py) after Ward 2003, J. Graphics Tools 8(2).

The synthetic brackets are rendered from one HDR radiance field (log-uniform
over 1:1e5, texture and edges at every brightness) cut at a different integer
position per frame, so the true offsets are exact and every exposure sees its
own clipping.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from merge_cl.align import AlignResult, align, align_mtb
from tests import reference_mtb

MARGIN = 16
TOE = 0.004  # black level: linear values below it clip to 0, as after black subtraction


def radiance_field(h: int, w: int, seed: int) -> np.ndarray:
    """Linear radiance, log-uniform over [10**-2.5, 10**2.5], with blobs and edges."""
    rng = np.random.default_rng(seed)
    f = np.zeros((h, w), np.float32)
    for sigma, weight in ((1.2, 0.5), (4.0, 1.0), (16.0, 1.5)):
        n = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma)
        f += weight * n / n.std()
    for _ in range(40):  # hard edges at random levels
        y0, x0 = rng.integers(0, h), rng.integers(0, w)
        y1, x1 = y0 + rng.integers(8, h // 3), x0 + rng.integers(8, w // 3)
        f[y0:y1, x0:x1] += rng.normal(0.0, 2.0)
    ranks = np.argsort(np.argsort(f.ravel())).reshape(h, w)
    u = (ranks + 0.5) / ranks.size
    return (10.0 ** (-2.5 + 5.0 * u)).astype(np.float32)


def render(field: np.ndarray, h: int, w: int, sx: int, sy: int, t: float, rng: np.random.Generator) -> np.ndarray:
    """8-bit RGB of the field seen at integer position (sx, sy), exposure t, S-shaped gamma response."""
    crop = field[MARGIN + sy: MARGIN + sy + h, MARGIN + sx: MARGIN + sx + w]
    out = np.empty((h, w, 3), np.uint8)
    for c, gain in enumerate((1.0, 0.8, 0.6)):
        v = np.clip((crop * (t * gain) - TOE) / (1.0 - TOE), 0.0, 1.0)
        s = v ** (1 / 2.2)
        y = 255.0 * (0.5 * s + 0.5 * s * s * (3.0 - 2.0 * s)) + rng.normal(0.0, 0.6, size=(h, w))
        out[..., c] = np.clip(np.rint(y), 0, 255).astype(np.uint8)
    return out


def hdr_bracket(h: int, w: int, n: int = 7, stops: float = 2.0, max_shift: int = 12, seed: int = 0):
    """(frames, times, positions): n exposures `stops` apart, middle one at 0.18 / median radiance."""
    rng = np.random.default_rng(seed + 1000)
    field = radiance_field(h + 2 * MARGIN, w + 2 * MARGIN, seed)
    times = [0.18 * 2.0 ** (stops * (i - n // 2)) for i in range(n)]
    pos = [(int(a), int(b)) for a, b in rng.integers(-max_shift, max_shift + 1, size=(n, 2))]
    frames = [render(field, h, w, sx, sy, t, rng) for (sx, sy), t in zip(pos, times)]
    return frames, times, pos


def expected(pos: list[tuple[int, int]], ref: int) -> list[tuple[int, int]]:
    """Offset to apply to each frame (shifted(x+dx, y+dy) = frame(x, y)) to land on frame ref."""
    return [(sx - pos[ref][0], sy - pos[ref][1]) for sx, sy in pos]


def texture(h: int, w: int, seed: int, sigmas: tuple[float, ...] = (1.5, 6.0)) -> np.ndarray:
    """Grey random texture, blurred noise at the given scales."""
    rng = np.random.default_rng(seed)
    f = sum(cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), s) * s for s in sigmas)
    return np.clip(128 + 40 * f / f.std(), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def bracket_480():
    return hdr_bracket(480, 640, seed=3)


@pytest.mark.slow
def test_hdr_bracket_exact_recovery(bracket_480):
    frames, times, pos = bracket_480
    res = align_mtb(frames, times=times)
    assert isinstance(res, AlignResult)
    assert res.reference == 3
    assert res.offsets == expected(pos, 3)
    assert res.offsets[3] == (0, 0) and res.confidence[3] == 1.0 and res.disagreement[3] == 0.0
    assert all(c > 0.8 for c in res.confidence), res.confidence


@pytest.mark.parametrize("seed", [11, 12])
def test_hdr_bracket_exact_recovery_more_seeds(seed):
    frames, times, pos = hdr_bracket(240, 320, seed=seed)
    res = align_mtb(frames, times=times)
    assert res.offsets == expected(pos, 3)


def test_sim_camera_window_bracket_exact(sim_bracket):
    camera, bracket = sim_bracket(scene="window", curve="filmic", ev_step=2, count=7, shake=12)
    frames = list(bracket.pixels)
    assert len(frames) == 7
    res = align_mtb(frames, times=bracket.times_s)
    ref = res.reference
    assert res.offsets == [tuple(camera.truth.expected_offset(i, ref)) for i in range(7)]


def test_chain_mode_exact(bracket_480):
    frames, times, pos = bracket_480
    res = align_mtb(frames, times=times, chain=True)
    assert res.offsets == expected(pos, 3)
    direct = align_mtb(frames, times=times)
    assert res.disagreement == direct.disagreement  # same final offsets -> same level-0 score


def test_reference_choice_without_times(bracket_480):
    frames, times, pos = bracket_480
    order = [6, 0, 3, 5, 1, 4, 2]  # shuffled: mean grey must still pick the middle exposure
    res = align_mtb([frames[i] for i in order])
    assert order[res.reference] == 3
    assert res.offsets == [expected(pos, 3)[i] for i in order]


@pytest.mark.parametrize("case", ["bracket_odd", "bracket_far_ref", "grey_same_exposure", "small_params",
                                  "tall_sampled_stats", "tall_grey_sampled_stats"])
def test_identical_to_numpy_reference(case):
    if case == "bracket_odd":
        frames, times, _ = hdr_bracket(333, 517, seed=5)
        kw = dict(times=times)
    elif case == "bracket_far_ref":  # every pair far apart: darkest frame is the reference
        frames, times, _ = hdr_bracket(161, 243, n=5, seed=6, max_shift=10)
        kw = dict(reference=0)
    elif case == "grey_same_exposure":
        base = texture(300, 400, 7)
        rng = np.random.default_rng(7)
        frames = [np.ascontiguousarray(base[20 + b: 220 + b, 20 + a: 321 + a])
                  for a, b in rng.integers(-20, 21, size=(4, 2))]
        kw = {}
    elif case in ("tall_sampled_stats", "tall_grey_sampled_stats"):
        # 780 rows: level 1 has 390, so the statistics take every 3rd of its rows (stat_row_step)
        frames, times, _ = hdr_bracket(780, 150, n=5, seed=9, max_shift=8)
        if case == "tall_grey_sampled_stats":
            frames = [reference_mtb.grey(f) for f in frames]
        kw = dict(times=times)
    else:
        frames, times, _ = hdr_bracket(97, 130, n=3, seed=8, max_shift=6)
        kw = dict(times=times, max_bits=4, exclude_range=2)
    ours = align_mtb(frames, **kw)
    ref_kw = {k: v for k, v in kw.items() if k not in ("times", "reference")}
    theirs = reference_mtb.align_mtb(frames, reference=ours.reference, **ref_kw)
    assert ours.offsets == theirs
    assert ours.reference == (kw.get("reference") if "reference" in kw
                              else reference_mtb.reference_index(frames, kw.get("times"), kw.get("max_bits", 6)))
    for i, (dx, dy) in enumerate(ours.offsets):
        if i != ours.reference:
            want = reference_mtb.disagreement(frames[ours.reference], frames[i], dx, dy,
                                              kw.get("exclude_range", 4), kw.get("max_bits", 6))
            assert ours.disagreement[i] == pytest.approx(want, abs=1e-12)


def test_same_exposure_random_shifts_match_truth_and_opencv():
    rng = np.random.default_rng(21)
    base = texture(480 + 80, 640 + 80, 21, sigmas=(3.0, 10.0))  # OpenCV's decimation aliases finer ones
    mtb = cv2.createAlignMTB()
    ref = np.ascontiguousarray(base[40:520, 40:680])
    for _ in range(6):
        sx, sy = (int(v) for v in rng.integers(-40, 41, size=2))
        moved = np.ascontiguousarray(base[40 + sy: 520 + sy, 40 + sx: 680 + sx])
        res = align_mtb([ref, moved], reference=0)
        assert res.offsets[1] == (sx, sy)
        assert tuple(int(v) for v in mtb.calculateShift(ref, moved)) == (sx, sy)  # same convention
        assert res.confidence[1] > 0.9
    # applying the offset with OpenCV's shiftMat lines the frame up with the reference
    shifted = mtb.shiftMat(moved, np.array(res.offsets[1]))
    m = 41
    assert np.array_equal(shifted[m:-m, m:-m], ref[m:-m, m:-m])


def test_percentile_fix_needed_for_far_pair(bracket_480):
    frames, times, pos = bracket_480
    dark, ref = frames[0], frames[3]
    want = expected(pos, 3)[0]
    res = align_mtb([ref, dark], reference=0)
    assert res.offsets[1] == want
    assert reference_mtb.align_pair(ref, dark) == want
    g_dark = reference_mtb.grey(dark)
    assert np.median(g_dark) <= 8  # the textbook median is clipped in the far frame


def test_pair_percentile_rule():
    from merge_cl.align import pair_percentile
    assert pair_percentile((0.0, 0.0), (0.0, 0.0)) == (0.5, True)
    # darkest frame: 60 % black -> unclipped (0.6, 0.9); median pulled into its middle half
    assert pair_percentile((0.6, 0.0), (0.0, 0.1)) == pytest.approx((0.6 + 0.075, True))
    assert pair_percentile((0.0, 0.7), (0.1, 0.0)) == pytest.approx((0.3 - 0.05, True))
    assert pair_percentile((0.7, 0.0), (0.0, 0.5)) == (0.5, False)  # nothing unclipped in both


def test_confidence_high_on_match_low_with_warning_on_unrelated(bracket_480, caplog):
    frames, times, _ = bracket_480
    with caplog.at_level(logging.WARNING, logger="hdrcap.align"):
        good = align_mtb([frames[3], frames[2]], reference=0)
    assert good.confidence[1] > 0.9
    assert good.confidence[1] == pytest.approx(1.0 - good.disagreement[1])
    assert not caplog.records
    a = np.repeat(texture(240, 320, 31)[..., None], 3, axis=2)
    b = np.repeat(texture(240, 320, 32)[..., None], 3, axis=2)
    with caplog.at_level(logging.WARNING, logger="hdrcap.align"):
        bad = align_mtb([a, b], reference=0)
    assert bad.confidence[1] < 0.75
    assert any(r.name == "hdrcap.align" and "disagree" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_medium_size_and_buffer_reuse_across_sizes():
    frames, times, pos = hdr_bracket(1200, 1600, n=5, seed=41)
    small, stimes, spos = hdr_bracket(120, 150, n=3, seed=42, max_shift=5)
    big1 = align_mtb(frames, times=times)
    s1 = align_mtb(small, times=stimes)
    big2 = align_mtb(frames, times=times)
    assert big1 == big2
    assert big1.offsets == expected(pos, 2)
    assert s1.offsets == expected(spos, 1)


def test_align_wrapper_and_grey_input(bracket_480):
    frames, _, pos = bracket_480
    greys = [reference_mtb.grey(f) for f in frames[2:5]]
    assert align(frames[2:5], reference=1) == expected(pos[2:5], 1)
    assert align(greys, reference=1) == align(frames[2:5], reference=1)


@pytest.mark.parametrize("bad, match", [
    ([np.zeros((40, 50, 3), np.uint8)], "at least two"),
    ([np.zeros((40, 50, 3), np.uint8), np.zeros((40, 51, 3), np.uint8)], "same size"),
    ([np.zeros((40, 50, 3), np.uint8), np.zeros((40, 50), np.uint8)], "same size"),
    ([np.zeros((40, 50, 3), np.float32)] * 2, "uint8"),
    ([np.zeros((40, 50, 4), np.uint8)] * 2, "H x W x 3"),
    ([np.zeros((4, 50, 3), np.uint8)] * 2, ">= 8"),
])
def test_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        align_mtb(bad)


def test_bad_arguments():
    f = [np.zeros((40, 50, 3), np.uint8)] * 3
    with pytest.raises(ValueError, match="reference"):
        align_mtb(f, reference=3)
    with pytest.raises(ValueError, match="exposure times"):
        align_mtb(f, times=[1.0, 2.0])
    with pytest.raises(ValueError, match="max_bits"):
        align_mtb(f, max_bits=0)


@pytest.mark.parametrize("h, w, max_bits, misalign", [(333, 517, 6, 0), (97, 130, 4, 0), (9, 11, 1, 0), (17, 15, 2, 0),
                                                       (64, 48, 3, 0), (241, 320, 5, 0), (241, 320, 5, 1),
                                                       (100, 96, 4, 8), (600, 72, 6, 0), (517, 90, 5, 3)])
def test_fused_pass_levels_histograms_and_bitmaps_match_numpy(h, w, max_bits, misalign):
    """stat_hist (the statistics rows), grey_pyr_pack (RGB -> level 1 and the level-0 bitmaps in
    one pass) and the later levels are bit-identical to the numpy reference, including odd
    sides, widths that are not a multiple of its 16- and 32-pixel steps (or below them), an odd
    last row, a sampled statistics level (every 2nd row at 600 and 517 rows), thresholds at the
    ends of the grey range, and the single-level pyramid (level-1 target unused)."""
    import pyopencl as cl
    import sys
    A = sys.modules["merge_cl.align"]
    rng = np.random.default_rng(h * w)
    frames = []
    for _ in range(2):  # misalign > 0: frames that start off a 16-byte boundary take the vload path
        buf = np.empty(h * w * 3 + 64, np.uint8)
        start = (-buf.ctypes.data) % 16 + misalign
        f = buf[start:start + h * w * 3].reshape(h, w, 3)
        f[...] = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        frames.append(f)
    frames[1][: h // 2] = 255  # a clipped block: many equal bins in a row
    dims = A.pyramid_dims(h, w, max_bits)
    wanted = {0: {0, 97, 128}, 1: {3, 200, 255}}
    excl = 4
    with A._lock:
        br = A._Bracket(frames, dims, excl)
        levels = [reference_mtb.pyramid(reference_mtb.grey(f), max_bits) for f in frames]
        for i in range(2):
            want = np.bincount(reference_mtb.stat_sample(levels[i]).ravel(), minlength=256)
            assert np.array_equal(br.hist[i][br.stat_level], want), i
        assert br.stat_step == (2 if h in (600, 517) else 1)
        br.build(wanted)
        ws = br.ws
        wpr, bstride = ws.wpr[0], ws.bstride[0]
        bm = np.empty(ws.bm_cap[0] * bstride, np.uint32)
        cl.enqueue_copy(br.q, bm, ws.bm[0], is_blocking=True)
        for i, f in enumerate(frames):
            want = levels[i]
            assert len(want) == len(dims)
            for l, (hl, wl) in enumerate(dims[1:], 1):
                got = np.empty(hl * wl, np.uint8)
                cl.enqueue_copy(br.q, got, br.levels[i][l], is_blocking=True)
                assert np.array_equal(got.reshape(hl, wl), want[l]), (i, l)
                if l >= 2:
                    assert np.array_equal(br.hist[i][l], np.bincount(want[l].ravel(), minlength=256)), (i, l)
            assert br.levels[i][0] is None  # level 0 exists only as bitmaps
            g = want[0].astype(int)
            for t in wanted[i]:
                b = br._bitmap_index[0][(i, t)]
                words = bm[b * bstride: b * bstride + 2 * h * wpr].reshape(2, h, wpr)
                bits = np.unpackbits(words.view(np.uint8).reshape(2, h, wpr * 4), axis=2, bitorder="little")
                assert np.array_equal(bits[0, :, :w], g > t), (i, t)
                assert np.array_equal(bits[1, :, :w], np.abs(g - t) > excl), (i, t)
                assert not bits[:, :, w:].any()  # bits past the right edge are 0
        br.frames = []


def test_bitmaps_added_to_a_level_keep_the_earlier_ones(bracket_480):
    """The bracket's bitmaps of a level live in one buffer that grows when later pairs need more:
    the counts after growing equal those of a bracket that made all its bitmaps in one go, for the
    earlier and the later pairs."""
    import sys
    A = sys.modules["merge_cl.align"]
    frames, _, _ = bracket_480
    fr = A.validate_frames(frames[:4])
    dims = A.pyramid_dims(*fr[0].shape[:2], 6)
    first = [(0, 1, 100, 110, 0, 0), (0, 2, 101, 90, 1, -1)]
    later = [(3, 1, 120, 80, -2, 3), (0, 1, 100, 110, 4, 0), (2, 3, 60, 140, 0, 0)]
    with A._lock:
        A._workspaces.clear()
        br = A._Bracket(fr, dims, 4)
        br.build({})
        a = br.score(1, first)
        cap = br.ws.bm_cap[1]
        old = br.ws.bm[1]  # kept alive, so that the grown buffer cannot reuse its memory
        b = br.score(1, later)
        assert br.ws.bm_cap[1] > cap  # the buffer did grow
        c = br.score(1, first)
        A._workspaces.clear()
        fresh = A._Bracket(fr, dims, 4)
        fresh.build({})
        want = fresh.score(1, first + later)
        br.frames = fresh.frames = []
        del old
    assert np.array_equal(a, want[:2]) and np.array_equal(c, want[:2]) and np.array_equal(b, want[2:])
    assert (want[:, :, 1] > 0).all() and (want[:, :, 0] > 0).any()
