"""Noise-optimal merge weights against the simulated sensor's noise bound; white levels; neutral highlights."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.pipeline import linear_inverse_response
from merge_cl.merge import CLIPPED_HIGH, merge_debevec
from merge_cl.noise import MAX_NOISE_MISFIT, NoiseModel, detect_white_levels, fit_noise, subsample, white_cutoff
from metrics import log2_errors_after_scale, rms, seen_mask
from noise_bound import bound_rms_stops

SIZE = {"width": 240, "height": 180}


def _errors(cam, br, inv, mask, **kw):
    truth = cam.truth.radiance(br.frames[0])
    out = {}
    for w in ("hat", "hat_dt", "noise"):
        rad = merge_debevec(br.pixels, br.times_s, inv, weighting=w, **kw).radiance
        out[w] = rms(log2_errors_after_scale(rad, truth, mask))
    return out


def test_noise_optimal_8bit_within_15_percent_of_bound_and_beats_hat_dt(sim_bracket):
    cam, br = sim_bracket(curve="filmic", count=7, ev_step=2.0, scene="window", seed=5, **SIZE)
    inv = cam.truth.inverse_response
    truth = cam.truth.radiance(br.frames[0])
    m = seen_mask(truth, br.times_s, inv)
    err = _errors(cam, br, inv, m)
    bound = bound_rms_stops(truth, m, br.times_s, cam.sensor, inv)
    assert err["noise"] <= 1.15 * bound, (err, bound)
    assert err["noise"] < err["hat_dt"] < err["hat"]


def _raw_seen(truth, times, bits):
    seen = np.zeros(truth.shape, bool)
    for t in times:
        x = truth * t
        seen |= (x * (2**bits - 1) >= 20) & (x < 0.98)
    return seen


@pytest.mark.slow
def test_noise_optimal_raw12_within_15_percent_of_bound(sim_bracket):
    cam, br = sim_bracket(curve="linear", count=7, ev_step=2.0, scene="window", seed=5, raw_bits=12, **SIZE)
    truth = cam.truth.radiance(br.frames[0])
    m = _raw_seen(truth, br.times_s, 12)
    err = _errors(cam, br, linear_inverse_response(), m)
    bound = bound_rms_stops(truth, m, br.times_s, cam.sensor, None, raw_bits=12)
    assert err["noise"] <= 1.15 * bound, (err, bound)
    assert err["noise"] < err["hat_dt"]


@pytest.mark.parametrize("full_well", [20000.0, 4000.0])
def test_estimated_shot_noise_matches_the_sensor(sim_bracket, full_well):
    """Raw frames: the fitted gain is 1/electrons-at-clipping within 15 %."""
    cam, br = sim_bracket(curve="linear", count=5, ev_step=1.0, scene="checker", seed=1, raw_bits=14,
                          full_well=full_well, **SIZE)
    white = detect_white_levels(br.pixels)
    assert white.tolist() == [16383] * 3
    inv = linear_inverse_response()
    nm = fit_noise(br.pixels, br.times_s, inv, white, white_cutoff(white, NoiseModel(1e-4, 0.0))).model
    assert nm.gain == pytest.approx(1.0 / cam.sensor.clip_electrons, rel=0.15)


def test_white_level_detected_per_channel():
    rng = np.random.default_rng(0)
    f = rng.integers(0, 3000, (50, 60, 3)).astype(np.uint16)
    f[:10, :, 0] = 3890  # red clips early (a raw white level below full scale)
    f[:10, :, 1] = 4095
    assert detect_white_levels([f]).tolist() == [3890, 4095, 4095]  # blue: nothing clipped -> 2^12 - 1
    g = rng.integers(0, 200, (50, 60, 3)).astype(np.uint8)
    g[:5, :, 2] = 250
    assert detect_white_levels([g]).tolist() == [255, 255, 250]


@pytest.mark.slow
def test_12bit_raw_clipping_is_cut_off_not_averaged(sim_bracket):
    """4095 in a 12-bit raw frame is clipping: the merge does not average it in (white level, not 65535)."""
    cam, br = sim_bracket(curve="linear", count=5, ev_step=2.0, scene="window", seed=3, raw_bits=12, **SIZE)
    r = merge_debevec(br.pixels, br.times_s, linear_inverse_response())
    assert r.white.tolist() == [4095] * 3 and np.all(r.cutoff < 4095)
    truth = cam.truth.radiance(br.frames[0])
    longest = br.pixels[-1]
    sat = np.all(longest == 4095, axis=2) & ~np.all(br.pixels[0] == 4095, axis=2)  # clipped in the long frame only
    ratio = r.radiance[sat] / truth[sat]
    scale = np.median(r.radiance / truth)
    assert np.abs(np.log2(np.median(ratio) / scale)) < 0.02


def test_highlight_clipped_everywhere_is_neutral_with_recovered_curve(sim_bracket):
    """The checker's light source is white: clipped in every frame, it must come out neutral (R = G = B)."""
    from calib.debevec import calibrate_debevec

    cam, br = sim_bracket(curve="perchannel", count=5, ev_step=2.0, scene="checker", seed=2, **SIZE)
    inv = calibrate_debevec(br.pixels, br.times_s).inverse
    assert np.ptp(inv[:, 255]) > 0.01 * inv[:, 255].mean()  # the channels' curves do end differently
    src = cam.truth.source_mask(br.frames[0])
    r = merge_debevec(br.pixels, br.times_s, inv)
    assert src.sum() > 100
    assert np.all(r.clipped[src] == CLIPPED_HIGH)
    rad = r.radiance[src]
    np.testing.assert_array_equal(rad[:, 0], rad[:, 1])
    np.testing.assert_array_equal(rad[:, 1], rad[:, 2])


def test_guard_keeps_bright_neutral_patches_neutral(sim_bracket):
    """Neutral (white) checker patches near clipping: chroma stays within 1 % with the guard."""
    cam, br = sim_bracket(curve="srgb", count=5, ev_step=2.0, scene="checker", seed=2, **SIZE)
    inv = cam.truth.inverse_response
    truth = cam.truth.radiance(br.frames[0])
    neutral = (np.ptp(truth, axis=2) < 1e-6 * truth.max(axis=2)) & ~cam.truth.source_mask(br.frames[0])
    bright = neutral & (truth[..., 1] * br.times_s[0] > 0.05)  # bright enough to clip in the longer frames
    assert bright.sum() > 500
    rad = merge_debevec(br.pixels, br.times_s, inv).radiance[bright]
    chroma = np.log2(rad[:, [0, 2]] / rad[:, [1]])
    assert np.abs(np.median(chroma, axis=0)).max() < 0.01
    assert np.percentile(np.abs(chroma), 99) < 0.15



@pytest.mark.parametrize("curve", ["filmic", "srgb"])
def test_guard_drops_jpeg_readings_next_to_clipped_highlights(sim_bracket, curve):
    """JPEG ringing around clipped patches leaves a frame's readings there below its cut-off but wrong;
    the guard drops them because the darker frame predicts clipping. Against the ground truth the
    guarded merge must be several times better than the unguarded one — and a guard that believed the
    prediction only where the frame's own reading lies within 0.1 stop of its cut-off (tried in session
    8: it looked better on a real JPEG bracket's split halves) fails this: 0.159 vs 0.077 stops (filmic)."""
    from capture.cameras.sim import inverse_response

    cam, br = sim_bracket(curve=curve, count=7, scene="checker", seed=2, width=480, height=360)
    jp = _jpeg(br.pixels)
    inv = cam.truth.inverse_response
    truth = cam.truth.radiance(br.frames[0])
    m = seen_mask(truth, br.times_s, inverse_response(curve))
    e = {g: rms(log2_errors_after_scale(merge_debevec(jp, br.times_s, inv, weighting="hat_dt", guard=g).radiance,
                                        truth, m)) for g in (True, False)}
    print(f"[jpeg q90 {curve} checker] guard {e[True]:.4f}, no guard {e[False]:.4f} stops RMS")
    assert e[True] < 0.085 and e[False] > 3.0 * e[True]

def test_noise_model_validation():
    with pytest.raises(ValueError, match="gain"):
        NoiseModel(gain=-1.0, read=0.0)
    nm = NoiseModel.from_electrons(20000, 3)
    assert nm.gain == pytest.approx(5e-5) and nm.read == pytest.approx(1.5e-4)
    assert nm.as_dict() == {"gain": nm.gain, "read": nm.read}


def _white_by_counting(frames, min_share=1e-3):
    """The white-level rule of ``detect_white_levels`` written out with plain counts (8-bit)."""
    step = max(1, int(np.sqrt(frames[0].shape[0] * frames[0].shape[1] / 250_000)))
    views = [f[::step, ::step] for f in frames]
    out = []
    for c in range(3):
        vmax = max(int(v[..., c].max()) for v in views)
        pile = 0.0
        for v in views:
            ch = v[..., c]
            at = np.count_nonzero(ch == vmax)
            below = np.count_nonzero((ch >= vmax - 8) & (ch < vmax)) / 8.0
            if at >= 4.0 * below:
                pile = max(pile, at / ch.size)
        out.append(vmax if pile >= min_share and vmax > 0 else 255)
    return out


def test_subsample_equals_the_strided_slice():
    """The resize-based subsample is exactly ``f[::step, ::step]``: sizes that are and are not
    multiples of the step, smaller than it, one channel or three, 8- and 16-bit."""
    rng = np.random.default_rng(9)
    for trial in range(60):
        h, w = (int(v) for v in rng.integers(1, 900, 2))
        step = int(rng.integers(1, 14))
        shape = (h, w) if trial % 5 == 0 else (h, w, 3)
        dtype = np.uint16 if trial % 4 == 0 else np.uint8
        f = rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)
        got = subsample(f, step)
        assert got.flags.c_contiguous, trial
        np.testing.assert_array_equal(got, f[::step, ::step], err_msg=f"trial {trial}: {shape} step {step}")


def test_white_level_8bit_histograms_match_counting():
    rng = np.random.default_rng(5)
    for trial in range(12):
        h, w = rng.integers(20, 1200, 2)
        frames = []
        for _ in range(int(rng.integers(1, 4))):
            f = rng.integers(0, int(rng.integers(1, 256)), (h, w, 3)).astype(np.uint8)
            if rng.random() < 0.6:  # a clipped block in some channel, at some level
                c, lvl = int(rng.integers(0, 3)), int(rng.integers(3, 256))
                f[: h // int(rng.integers(2, 50)), :, c] = lvl
            frames.append(f)
        assert detect_white_levels(frames).tolist() == _white_by_counting(frames), trial


@pytest.mark.parametrize("opts", [{"curve": "filmic"}, {"curve": "srgb", "full_well": 1000.0},
                                  {"curve": "filmic", "mover": True}, {"curve": "gamma", "raw_bits": 12}])
def test_noise_fit_describes_the_simulated_sensor(sim_bracket, opts):
    cam, br = sim_bracket(count=5, **SIZE, **opts)
    inv = linear_inverse_response() if opts.get("raw_bits") else cam.truth.inverse_response
    res = merge_debevec(br.pixels, br.times_s, inv)
    # measured over 94 simulated brackets without a moving object: 0.06-0.21 (threshold ln 1.3 = 0.26)
    assert res.weighting == "noise" and res.noise_misfit < MAX_NOISE_MISFIT, res.noise_misfit


def test_three_frames_with_a_large_mover_fall_back_to_hat_dt(sim_bracket):
    """Two frame pairs cannot separate a large moving object's variance from the noise (the fit misses by
    ~×25): the merge takes hat × Δt rather than weights from that model. Outside the object this costs
    ~2 % RMS against weights from the true model (measured 0.0845 vs 0.0828 stops)."""
    cam, br = sim_bracket(count=3, curve="filmic", mover=True, **SIZE)
    res = merge_debevec(br.pixels, br.times_s, cam.truth.inverse_response)
    assert res.weighting == "hat_dt" and res.noise_misfit > 2.0


def _jpeg(frames, quality=90):
    return [cv2.imdecode(cv2.imencode(".jpg", p[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])[1], 1)[..., ::-1].copy()
            for p in frames]


@pytest.mark.parametrize("curve", ["filmic", "srgb"])
def test_jpeg_brackets_fall_back_to_hat_dt_and_that_is_more_accurate(sim_bracket, curve):
    """JPEG compression adds noise the sensor model does not have: the fitted model misfits, the merge
    takes hat × Δt (exactly an explicit hat_dt merge), and against the ground truth that is the better map."""
    from capture.cameras.sim import inverse_response

    cam, br = sim_bracket(curve=curve, count=7, **SIZE)
    jp = _jpeg(br.pixels)
    inv = cam.truth.inverse_response
    res = merge_debevec(jp, br.times_s, inv)
    assert res.weighting == "hat_dt" and res.noise_misfit > MAX_NOISE_MISFIT
    np.testing.assert_array_equal(res.radiance, merge_debevec(jp, br.times_s, inv, weighting="hat_dt").radiance)
    forced = merge_debevec(jp, br.times_s, inv, noise=res.noise)  # the fitted model's weights anyway
    assert forced.weighting == "noise"
    truth = cam.truth.radiance(br.frames[0])
    m = seen_mask(truth, br.times_s, inverse_response(curve))
    e_fallback = rms(log2_errors_after_scale(res.radiance, truth, m))
    e_forced = rms(log2_errors_after_scale(forced.radiance, truth, m))
    print(f"[jpeg q90 {curve}] hat×Δt fallback {e_fallback:.4f}, fitted-model weights {e_forced:.4f} stops RMS")
    assert e_fallback < 0.07 and e_forced > 1.5 * e_fallback


def test_level_stats_from_the_joint_histogram_equal_the_per_sample_ones():
    """fit_noise's 8-bit statistics come from the (za, zb) code-pair histogram: bin counts, the
    medians' MADs as per sample (np.median's value, odd and even counts; equal to the last bits, which
    numpy's SIMD paths differ in from one CPU to another: an AVX2 host gave 1 ulp), means to rounding."""
    from merge_cl.noise import _level_stats, _level_stats_8bit, quantisation_variance, signal_of_codes

    rng = np.random.default_rng(4)
    g = np.tile(np.linspace(0.002, 1.0, 256) ** 2.2, (3, 1))
    q = quantisation_variance(g, np.array([255, 255, 255]))[0]
    s = signal_of_codes(np.arange(256, dtype=np.uint8), g[0], 255)
    edges = np.geomspace(1e-3, 1.0, 25)
    bin_of_code = np.digitize(s, edges)
    for trial in range(20):
        n = int(rng.integers(50, 40_000))
        za = rng.integers(1, 200, n).astype(np.uint8)
        zb = np.clip(za.astype(int) * 2 + rng.integers(-6, 7, n), 1, 250).astype(np.uint8)
        r = 2.0 + 0.1 * trial
        sa, sb = s[za], s[zb]
        want = _level_stats(sb - r * sa, bin_of_code[zb], sb + r * r * sa, q[zb] + r * r * q[za])
        got = _level_stats_8bit(za, zb, r, s, q, bin_of_code)
        for w_, g_ in zip(want[:2], got[:2]):  # bins, counts: exact
            np.testing.assert_array_equal(g_, w_, err_msg=f"trial {trial}")
        np.testing.assert_allclose(got[2], want[2], rtol=1e-14, atol=0, err_msg=f"trial {trial}")  # MADs
        for w_, g_ in zip(want[3:], got[3:]):
            np.testing.assert_allclose(g_, w_, rtol=1e-12, err_msg=f"trial {trial}")


def test_joint_code_histogram_counts_the_masked_code_pairs():
    """fit_noise's per-channel joint histogram (cv2.calcHist over two frames' samples, codes outside
    1 .. cutoff − 1 dropped) equals np.bincount of the samples the mask keeps, at every channel."""
    from merge_cl.noise import joint_code_histogram

    rng = np.random.default_rng(9)
    for trial in range(6):
        h, w = int(rng.integers(1, 90)), int(rng.integers(1, 90))
        a = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        b = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        a[0, 0] = 0
        b[-1, -1] = 255
        cutoff = int(rng.integers(2, 256))
        for c in range(3):
            za, zb = a[..., c].ravel(), b[..., c].ravel()
            ok = (za > 0) & (zb > 0) & (za < cutoff) & (zb < cutoff)
            want = np.bincount(za[ok].astype(np.intp) * 256 + zb[ok], minlength=65536).reshape(256, 256)
            got = joint_code_histogram(a, b, c, cutoff)
            np.testing.assert_array_equal(got, want, err_msg=f"trial {trial} channel {c}")


def test_nnls_two_matches_scipy_on_free_and_constrained_problems():
    """The two-unknown NNLS is the same optimum as scipy's Lawson-Hanson: where the unconstrained solution
    is non-negative, where one unknown is held at 0, and where both are."""
    from scipy.optimize import nnls

    from merge_cl.noise import nnls_two

    rng = np.random.default_rng(7)
    seen = set()
    for trial in range(400):
        a = rng.random((rng.integers(2, 40), 2)) * rng.choice([1e-3, 1.0, 1e3], 2)
        x_true = rng.normal(size=2) * rng.choice([1e-4, 1.0], 2)
        y = a @ x_true + rng.normal(scale=0.1, size=a.shape[0]) * np.abs(a @ x_true).mean()
        ref, _ = nnls(a, y)
        got = nnls_two(a, y)
        assert np.all(got >= 0)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(ref).max())))
        seen.add(tuple(ref > 0))
    assert seen == {(True, True), (True, False), (False, True), (False, False)}
    with pytest.raises(ValueError, match="N×2"):
        nnls_two(np.ones((3, 3)), np.ones(3))
