"""Tests for calib.debevec and calib.sampling: the Debevec solver and its samples.

On the synthetic camera of ``tests/synthetic_response.py`` (a known per-channel
response with toe and shoulder, shot and read noise, 7 exposures 2 stops apart)
and on the project's simulated camera; the curve type and its files are
``tests/test_curve_files.py``'s.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib.debevec import calibrate_debevec, hat_weights, solve_debevec_channel
from calib.sampling import sample_grossberg
from synthetic_response import (
    H,
    HI,
    LO,
    TIMES,
    TINT,
    make_scene,
    opencv_log2,
    radiance,
    shoot,
    stops_error,
    true_log2_inverse,
)


@pytest.fixture(scope="module")
def scene() -> dict[str, object]:
    return make_scene()


# --------------------------------------------------------------------------
# accuracy
# --------------------------------------------------------------------------


def test_recovers_known_per_channel_response(scene):
    curve = scene["curve"]
    truth = true_log2_inverse()
    rms, mx = stops_error(np.log2(curve.inverse), truth)
    assert rms <= 0.05, f"RMS error {rms:.4f} stops"
    assert mx <= 0.15, f"max error {mx:.4f} stops"
    # The three channels really differ and are told apart: each recovered
    # channel is closer to its own truth than to any other channel's.
    got = np.log2(curve.inverse)[:, LO : HI + 1]
    ref = truth[:, LO : HI + 1]
    dist = np.sqrt(((got[:, None, :] - ref[None, :, :]) ** 2).mean(axis=2))
    assert (np.argmin(dist, axis=1) == np.arange(3)).all(), dist


def test_curve_invariants(scene):
    curve = scene["curve"]
    inv = curve.inverse
    assert inv.shape == (3, 256) and inv.dtype == np.float64
    assert np.isfinite(inv).all() and (inv > 0).all()
    assert (np.diff(inv, axis=1) > 0).all(), "not strictly increasing"
    np.testing.assert_array_equal(inv[:, 128], 1.0)
    # Clipped codes are censored, never constrained; the bulk is constrained.
    assert curve.unconstrained[:, 0].all() and curve.unconstrained[:, 255].all()
    # Codes only the shortest frame reaches, on scene points clipped in every longer frame, are tied
    # to nothing (one unclipped code per row): flagged unconstrained (here one code of blue).
    assert curve.unconstrained[:, 3:253].sum() <= 3
    assert 0.0 < curve.residual < 0.1
    s = curve.summary
    assert s["n_frames"] == 7 and s["image_size"] == (H, H)
    assert s["times_s"] == TIMES.tolist() and s["n_samples"] == 512
    assert curve.params["smoothness"] == 4.0
    with pytest.raises(ValueError):
        curve.inverse[0, 0] = 2.0  # read-only


def test_robust_to_misalignment(scene):
    assert np.abs(scene["offsets"]).max() >= 8  # the crops really differ
    ref = np.log2(scene["curve"].inverse)
    got = np.log2(calibrate_debevec(scene["shifted"], TIMES).inverse)
    rms, mx = stops_error(got, ref)
    assert rms <= 0.02, f"misaligned bracket changed the curve by {rms:.4f} stops RMS"
    assert mx <= 0.06, f"misaligned bracket changed the curve by {mx:.4f} stops max"
    # The same bracket ruins pixel-correspondence sampling (OpenCV): the
    # scenario is a real test, not a no-op.
    cv_rms, _ = stops_error(opencv_log2(scene["shifted"]), true_log2_inverse())
    assert cv_rms > 10 * stops_error(got, true_log2_inverse())[0]


def test_invariant_to_image_size(scene):
    ref = np.log2(scene["curve"].inverse)
    got = calibrate_debevec(scene["half"], TIMES)
    assert got.summary["image_size"] == (H // 2, H // 2)
    rms, mx = stops_error(np.log2(got.inverse), ref)
    assert mx <= 0.03, f"half-size bracket changed the curve by {mx:.4f} stops max (rms {rms:.4f})"


def test_grey_frames_give_identical_rows():
    e = radiance(256, seed=3)[..., 1:2] / TINT[1]
    frames = [f[..., 0] for f in shoot(e, seed=4, exponents=(0.9,))]
    assert frames[0].ndim == 2
    curve = calibrate_debevec(frames, TIMES)
    np.testing.assert_array_equal(curve.inverse[0], curve.inverse[1])
    np.testing.assert_array_equal(curve.inverse[0], curve.inverse[2])
    truth = np.repeat(true_log2_inverse((0.9,)), 3, axis=0)
    rms, mx = stops_error(np.log2(curve.inverse), truth)
    assert rms <= 0.05 and mx <= 0.15, (rms, mx)
    assert curve.summary["channels"] == 1


def test_monotonicity_is_enforced_when_the_raw_solve_is_not_monotone():
    frames = shoot(radiance(32, seed=5), seed=6)[::3]
    times = TIMES[::3]
    samples = sample_grossberg(frames, 512)
    raw, _ = solve_debevec_channel(samples[1], np.log(times), 0.05, hat_weights())
    assert (np.diff(raw) < 0).sum() > 10  # precondition: the bare LSQ wiggles
    curve = calibrate_debevec(frames, times, smoothness=0.05)
    assert (np.diff(curve.inverse, axis=1) > 0).all()
    np.testing.assert_array_equal(curve.inverse[:, 128], 1.0)


@pytest.mark.parametrize(
    ("times", "n", "floor"), [((0.01, 0.04, 0.16), 120, 1.0), ((0.002, 0.008, 0.03, 0.12, 0.5, 2.0), 400, 0.25)]
)
@pytest.mark.slow
def test_solver_matches_dense_least_squares(times, n, floor):
    """The solve (ln E eliminated from the normal equations) equals a dense lstsq of the whole system,
    smoothness rows in log code below the middle code included."""
    rng = np.random.default_rng(2)
    log_t = np.log(times)
    ln_e = rng.uniform(-4.0, 4.5, n) - log_t.mean() - 3.2
    codes = np.clip(np.round(255 * (1 - np.exp(-np.exp(ln_e[:, None] + log_t)))), 0, 255).astype(np.uint8)
    codes = codes[((codes > 0) & (codes < 255)).any(axis=1)]
    assert ((codes == 0) | (codes == 255)).any()  # censored readings are part of the case
    w = hat_weights(floor)
    lam = 3.0
    g, e = solve_debevec_channel(codes, log_t, lam, w)
    n, p = codes.shape
    a = np.zeros((n * p + 254 + 1, 256 + n))
    b = np.zeros(a.shape[0])
    k = 0
    for i in range(n):
        for j in range(p):
            z = codes[i, j]
            wij = 0.0 if z in (0, 255) else w[z]
            a[k, z], a[k, 256 + i], b[k] = wij, -wij, wij * log_t[j]
            k += 1
    lam_eff = lam * np.sqrt(n * p / 256)
    for z in range(1, 255):
        # below code 128 the prior in log code, d2g/d(ln z)2 / z2 = g'' + g'/z by central differences,
        # weighted twice (calib.debevec.TOE_PRIOR)
        h, f = (0.5 / z, 2.0) if z < 128 else (0.0, 1.0)
        a[k, z - 1 : z + 2] = lam_eff * w[z] * f * np.array([1.0 - h, -2.0, 1.0 + h])
        k += 1
    a[k, 128] = 1e6  # g(128) = 0
    x = np.linalg.lstsq(a, b, rcond=None)[0]
    np.testing.assert_allclose(g, x[:256] - x[128], atol=1e-6)
    np.testing.assert_allclose(e, x[256:] - x[128], atol=1e-6)


def test_frame_order_does_not_matter(scene):
    order = [3, 0, 6, 1, 5, 2, 4]
    frames = [scene["frames"][j] for j in order]
    got = calibrate_debevec(frames, TIMES[order])
    np.testing.assert_allclose(got.inverse, scene["curve"].inverse, rtol=1e-6)


# --------------------------------------------------------------------------
# refusal and input validation
# --------------------------------------------------------------------------


def test_refuses_under_determined_system(scene):
    frames = scene["frames"][:3]
    with pytest.raises(ValueError, match=r"under-determined.*N=100.*\(P-1\)=2.*200 < 255"):
        calibrate_debevec(frames, TIMES[:3], n_samples=100)
    # Enough samples requested, but a flat scene has too few distinct tuples.
    flat = [np.full((16, 16, 3), v, np.uint8) for v in (40, 90)]
    flat[1][0, 0] = 91
    with pytest.raises(ValueError, match="under-determined"):
        calibrate_debevec(flat, [1.0, 2.0])
    # per pair a row ties two frames: 2 pairs of at most 100 rows each give fewer than 255
    with pytest.raises(ValueError, match=r"under-determined.*samples x 1 \(one pair per row\) = \d+ < 255"):
        calibrate_debevec(frames, TIMES[:3], n_samples=100, sampling="pairs")


def _ok_frames() -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    return [rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for _ in range(3)]


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda f, t: (f[:1], t[:1]), "at least 2 frames"),
        (lambda f, t: ([f[0], f[1][:4]], t[:2]), "same shape"),
        (lambda f, t: ([x.astype(np.float32) for x in f], t), "uint8"),
        (lambda f, t: ([x.astype(np.uint16) for x in f], t), "uint8"),
        (lambda f, t: ([np.zeros((8, 8, 4), np.uint8)] * 3, t), "HxW or HxWx3"),
        (lambda f, t: (f, t[:2]), "3 frames but 2 exposure times"),
        (lambda f, t: (f, [0.0, 1.0, 2.0]), "> 0"),
        (lambda f, t: (f, [-1.0, 1.0, 2.0]), "> 0"),
        (lambda f, t: (f, [np.nan, 1.0, 2.0]), "finite"),
        (lambda f, t: (f, [np.inf, 1.0, 2.0]), "finite"),
        (lambda f, t: (f, [1.0, 1.0, 2.0]), "distinct"),
        (lambda f, t: (f, ["a", 1, 2]), "numbers"),
    ],
)
def test_bad_inputs(mutate, match):
    frames, times = mutate(_ok_frames(), [0.01, 0.04, 0.16])
    with pytest.raises(ValueError, match=match):
        calibrate_debevec(frames, times)


@pytest.mark.parametrize("kw", [{"smoothness": 0.0}, {"smoothness": np.nan}, {"n_samples": 0}])
def test_bad_parameters(kw):
    with pytest.raises(ValueError):
        calibrate_debevec(_ok_frames(), [0.01, 0.04, 0.16], **kw)


# --------------------------------------------------------------------------
# Grossberg-Nayar sampling
# --------------------------------------------------------------------------


def test_sampling_shape_and_content(scene):
    frames = scene["frames"]
    s = sample_grossberg(frames, n_samples=300)
    assert s.shape == (3, 300, 7) and s.dtype == np.uint8
    # No row is clipped in every frame.
    assert (((s > 0) & (s < 255)).any(axis=2)).all()
    # Common quantiles: every frame's codes are non-decreasing along the rows,
    # and a longer exposure never reads darker.
    assert (np.diff(s.astype(int), axis=1) >= 0).all()
    assert (np.diff(s.astype(int), axis=2) >= 0).all()
    # The code range is covered: in every channel almost all of 1..254 occur.
    for c in range(3):
        hit = np.zeros(256, bool)
        hit[s[c].ravel()] = True
        assert hit[1:255].mean() > 0.9
    np.testing.assert_array_equal(s, sample_grossberg(frames, n_samples=300))


def test_sampling_needs_no_correspondence(scene):
    """Scrambling each frame's pixels independently changes nothing."""
    rng = np.random.default_rng(7)
    frames = scene["frames"]
    scrambled = [rng.permutation(f.reshape(-1, 3)).reshape(f.shape) for f in frames]
    np.testing.assert_array_equal(sample_grossberg(scrambled, 256), sample_grossberg(frames, 256))


def test_sampling_caps_at_available_tuples():
    # Rank-matched: frame a = 4 x 0, 12 x 100; frame b = 4 x 0, 4 x 200, 8 x 255.
    a = np.full((4, 4), 100, np.uint8)
    a[0] = 0
    b = np.full((4, 4), 255, np.uint8)
    b[0] = 0
    b[1] = 200
    s = sample_grossberg([a, b], n_samples=50)
    assert s.shape == (1, 2, 2)
    # The tuple (0, 0) is clipped everywhere and dropped.
    assert s[0].tolist() == [[100, 200], [100, 255]]
    assert sample_grossberg([a, b], n_samples=1).tolist() == [[[100, 200]]]


# --------------------------------------------------------------------------
# the project's simulated camera (shared fixture from tests/conftest.py)
# --------------------------------------------------------------------------


@pytest.mark.parametrize(("curve_name", "shake"), [("filmic", 0), ("perchannel", 0), ("perchannel", 4)])
def test_sim_camera_bracket(sim_bracket, curve_name, shake):
    from capture.cameras.sim import inverse_response

    _, bracket = sim_bracket(curve=curve_name, shake=shake)
    curve = calibrate_debevec(bracket.pixels, bracket.times_s)
    truth = np.log2(inverse_response(curve_name))
    truth -= truth[:, 128:129]
    d = (np.log2(curve.inverse) - truth)[:, 10:251]
    rms, mx = float(np.sqrt(np.mean(d**2))), float(np.abs(d).max())
    assert rms <= 0.05 and mx <= 0.1, (rms, mx)
    assert (np.diff(curve.inverse, axis=1) > 0).all()


def test_precomputed_cdfs_give_the_same_samples_and_curve(sim_bracket):
    """bracket_cdfs computed once and passed on (as calibrate_robertson does for its Debevec start)
    gives exactly what the frames give; cdfs of another bracket's shape are refused."""
    from calib.sampling import bracket_cdfs, quantile_tuples, sample_grossberg

    _, br = sim_bracket(curve="srgb", shake=4)
    frames, mask = list(br.pixels), np.ones(br.pixels[0].shape[:2], bool)
    mask[:10] = False
    cdfs = bracket_cdfs(frames, mask)
    assert cdfs.shape == (3, len(frames), 256) and np.all(cdfs[..., -1] == 1.0)
    assert np.array_equal(sample_grossberg(frames, mask=mask, cdfs=cdfs), sample_grossberg(frames, mask=mask))
    for (c1, w1), (c2, w2) in zip(quantile_tuples(frames, mask, cdfs), quantile_tuples(frames, mask)):
        assert np.array_equal(c1, c2) and np.array_equal(w1, w2)
    a = calibrate_debevec(frames, br.times_s, mask=mask, cdfs=cdfs)
    b = calibrate_debevec(frames, br.times_s, mask=mask)
    assert np.array_equal(a.inverse, b.inverse)
    with pytest.raises(ValueError, match="cdfs has shape"):
        sample_grossberg(frames[:3], cdfs=cdfs)


def test_a_row_with_only_zero_weight_codes_ties_nothing():
    """Caller-given weights may be 0 at some codes: a row that has only those contributes nothing to g
    (the solution is the one without it) and its ln E is undetermined (NaN), not all of g NaN."""
    rng = np.random.default_rng(4)
    log_t = np.log([0.01, 0.04, 0.16, 0.64])
    ln_e = rng.uniform(-1.0, 3.0, 300)
    codes = np.clip(np.round(255 * (1 - np.exp(-np.exp(ln_e[:, None] + log_t)))), 1, 254).astype(np.uint8)
    w = hat_weights()
    w[5] = 0.0
    lone = np.array([[5, 5, 5, 5]], np.uint8)
    g, e = solve_debevec_channel(np.vstack((codes, lone)), log_t, 3.0, w)
    g0, e0 = solve_debevec_channel(codes, log_t, 3.0, w)
    # the same up to lambda's scaling by the row count (sqrt(301 / 300))
    np.testing.assert_allclose(g, g0, atol=1e-3)
    np.testing.assert_allclose(e[:-1], e0, atol=1e-3)
    assert np.isnan(e[-1]) and np.isfinite(g).all()


# --------------------------------------------------------------------------
# sampling="pairs": per pair of neighbouring exposures, clipped surroundings left out
# --------------------------------------------------------------------------


def _jpeg_q90(frames):
    return [cv2.imdecode(cv2.imencode(".jpg", f[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])[1], 1)[..., ::-1].copy()
            for f in frames]


def _sim_error(sim_bracket, curve_name, jpeg, shake=0, **kw):
    """Curve error (stops RMS over codes 10..245 after one scale per channel) against the simulated truth."""
    from capture.cameras.sim import inverse_response
    from merge_cl.align import align_mtb

    _, br = sim_bracket(curve=curve_name, scene="window", seed=5, width=640, height=480, shake=shake)
    frames = _jpeg_q90(br.pixels) if jpeg else list(br.pixels)
    if kw.get("sampling") == "pairs" and shake:
        kw["offsets"] = align_mtb(frames, times=br.times_s).offsets
    curve = calibrate_debevec(frames, br.times_s, **kw)
    assert (np.diff(curve.inverse, axis=1) > 0).all()
    truth = np.log2(inverse_response(curve_name))
    d = (np.log2(curve.inverse) - truth)[:, 10:246]
    d -= d.mean(axis=1, keepdims=True)
    return float(np.sqrt(np.mean(d**2)))


@pytest.mark.slow
@pytest.mark.parametrize("curve_name", ["srgb", "filmic", "gamma"])
def test_pairs_sampling_recovers_the_curve_from_jpeg_frames(sim_bracket, curve_name):
    """JPEG blur and ringing around clipped areas put pixels the scene would have clipped at 230–254:
    the whole bracket's histograms then match the wrong quantiles at the top of every clipping frame
    (measured 0.08–0.12 stops RMS on this bracket). Per pair without the longer frame's clipped surroundings
    the curve is within 0.03 here (0.008–0.031 over 18 simulated JPEG brackets, bench/NOTES.md item 43);
    and on the PNG frames it stays within 0.02 (the pair rows' smoothness is chosen on the robustness
    family, docs/accuracy.md, not on this camera alone)."""
    bracket = _sim_error(sim_bracket, curve_name, jpeg=True)
    pairs = _sim_error(sim_bracket, curve_name, jpeg=True, sampling="pairs")
    print(f"\n[jpeg q90 {curve_name} window] bracket sampling {bracket:.4f}, pairs {pairs:.4f} stops RMS", end="")
    assert bracket > 0.07  # the failure is real on this bracket
    assert pairs < 0.03
    assert _sim_error(sim_bracket, curve_name, jpeg=False, sampling="pairs") < 0.02


def test_pairs_sampling_needs_the_offsets_of_a_shaken_bracket(sim_bracket):
    """Not correspondence-free: the left-out pixels must be the same scene points in both frames. With the
    MTB offsets an 8 px shake costs nothing; without them the top of the curve is wrong."""
    from capture.cameras.sim import inverse_response

    with_offsets = _sim_error(sim_bracket, "srgb", jpeg=False, shake=8, sampling="pairs")

    _, br = sim_bracket(curve="srgb", scene="window", seed=5, width=640, height=480, shake=8)
    unregistered = calibrate_debevec(list(br.pixels), br.times_s, sampling="pairs")
    truth = np.log2(inverse_response("srgb"))
    d = (np.log2(unregistered.inverse) - truth)[:, 10:246]
    without = float(np.sqrt(np.mean((d - d.mean(axis=1, keepdims=True)) ** 2)))
    assert with_offsets < 0.015
    assert without > 5 * with_offsets


def test_sample_pairs_rows_tie_neighbouring_exposures(scene):
    from calib.sampling import sample_pairs

    frames = scene["frames"]
    shuffled = [3, 0, 6, 1, 5, 2, 4]
    times = TIMES[shuffled]
    s = sample_pairs([frames[i] for i in shuffled], times, n_samples=100)
    assert s.shape[0] == 3 and s.shape[2] == 7 and s.dtype == np.uint8
    rank = np.argsort(np.argsort(times))
    for c in range(3):
        nz = s[c] > 0
        assert (nz.sum(axis=1) == 2).all()  # one pair per row, every other frame censored
        cols = np.nonzero(nz)[1].reshape(-1, 2)
        assert (np.abs(rank[cols[:, 0]] - rank[cols[:, 1]]) == 1).all()  # neighbours in exposure time
        assert (s[c][nz] < 255).all()
        lo, hi = cols.min(axis=1), cols.max(axis=1)
        # the longer frame of a pair reads the higher code (a brightness transfer is increasing)
        longer = np.where(times[lo] > times[hi], lo, hi)
        shorter = np.where(longer == lo, hi, lo)
        rows = np.arange(s.shape[1])
        assert (s[c][rows, longer] >= s[c][rows, shorter]).all()
    assert s.shape[1] <= 6 * 100


def test_pairs_sampling_refuses_bad_arguments(scene):
    frames = scene["frames"]
    with pytest.raises(ValueError, match="sampling must be"):
        calibrate_debevec(frames, TIMES, sampling="pixels")
    with pytest.raises(ValueError, match="7 frames but 2 offsets"):
        calibrate_debevec(frames, TIMES, sampling="pairs", offsets=[(0, 0), (1, 1)])
    with pytest.raises(ValueError, match="no common region"):
        calibrate_debevec(frames, TIMES, sampling="pairs", offsets=[(0, 0)] * 6 + [(H, 0)])
    with pytest.raises(ValueError, match="clip_radius"):
        calibrate_debevec(frames, TIMES, sampling="pairs", clip_radius=-1)
    with pytest.raises(ValueError, match="cdfs"):
        from calib.sampling import bracket_cdfs

        calibrate_debevec(frames, TIMES, sampling="pairs", cdfs=bracket_cdfs(frames))


def test_narrowing_clip_radius_takes_the_first_radius_not_refused():
    from calib.sampling import CLIP_RADII, narrowing_clip_radius

    tried = []

    def solve(radius):
        tried.append(radius)
        if radius > CLIP_RADII[1]:
            raise ValueError("too few")
        return radius

    assert narrowing_clip_radius(solve) == CLIP_RADII[1] and tried == list(CLIP_RADII[:2])
    tried.clear()

    def refuse(radius):
        tried.append(radius)
        raise ValueError(f"too few at {radius}")

    with pytest.raises(ValueError, match=f"too few at {CLIP_RADII[-1]}$"):
        narrowing_clip_radius(refuse)
    assert tried == list(CLIP_RADII) and CLIP_RADII[0] == 8 and list(CLIP_RADII) == sorted(CLIP_RADII, reverse=True)


def test_robertson_pairs_sampling_on_jpeg_frames(sim_bracket):
    """Robertson on the pair tuples (pixel-share weighted, as its bracket tuples): on the JPEG bracket where
    the whole bracket's tuples leave 0.04–0.05 stops, within 0.02; the PNG frames stay within 0.015."""
    from calib.robertson import calibrate_robertson
    from capture.cameras.sim import inverse_response

    _, br = sim_bracket(curve="srgb", scene="window", seed=5, width=640, height=480)
    truth = np.log2(inverse_response("srgb"))

    def error(frames, **kw):
        curve = calibrate_robertson(frames, br.times_s, **kw)
        assert (np.diff(curve.inverse, axis=1) > 0).all()
        d = (np.log2(curve.inverse) - truth)[:, 10:246]
        return float(np.sqrt(np.mean((d - d.mean(axis=1, keepdims=True)) ** 2)))

    jp = _jpeg_q90(br.pixels)
    bracket, pairs = error(jp), error(jp, sampling="pairs")
    print(f"\n[robertson jpeg q90 srgb window] bracket {bracket:.4f}, pairs {pairs:.4f} stops RMS", end="")
    assert bracket > 0.035 and pairs < 0.02
    assert error(list(br.pixels), sampling="pairs") < 0.015
    with pytest.raises(ValueError, match="sampling must be"):
        calibrate_robertson(jp, br.times_s, sampling="pixels")


def test_prior_leaves_a_power_law_toe_free():
    """Noise-free readings of a gamma-2.4 response, solved under a strong prior (smoothness 64): the rows
    in log code below the middle (``calib.debevec.loglog_stencil``) leave the power law straight, so the
    toe (codes 4..40) comes out within 0.02 stop; the paper's plain second difference there bends it by
    more than ten times as much (checked with the same rows set to (1, -2, 1))."""
    import calib.debevec as debevec

    rng = np.random.default_rng(5)
    log_t = np.log(np.array([1 / 64, 1 / 16, 1 / 4, 1.0, 4.0]))
    e = np.exp(rng.uniform(-9.0, 1.5, 3000))
    x = np.clip(e[:, None] * np.exp(log_t)[None, :], 0.0, 1.0)
    codes = np.round(255.0 * x ** (1 / 2.4)).astype(np.uint8)
    codes = codes[((codes > 0) & (codes < 255)).sum(axis=1) >= 2]
    truth = 2.4 * np.log(np.arange(256) / 255.0 + 1e-12)
    truth -= truth[128]

    def toe_error(g):
        d = (g[4:41] - truth[4:41]) / np.log(2.0)
        return float(np.sqrt(np.mean((d - d.mean()) ** 2)))

    g, _ = solve_debevec_channel(codes, log_t, 64.0, hat_weights(1.0))
    assert toe_error(g) < 0.02
    plain = np.tile(np.array([1.0, -2.0, 1.0]), (254, 1))
    plain[:127] *= debevec.TOE_PRIOR  # the same rows' weights, in z instead of ln z
    orig = debevec.loglog_stencil
    try:
        debevec.loglog_stencil = lambda: plain
        g_plain, _ = solve_debevec_channel(codes, log_t, 64.0, hat_weights(1.0))
    finally:
        debevec.loglog_stencil = orig
    assert toe_error(g_plain) > 10 * toe_error(g)
