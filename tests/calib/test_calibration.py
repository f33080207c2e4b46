"""Solvers of issue 3 on the simulated camera's ground truth, on real brackets, and against OpenCV."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.consistency import bracket_consistency
from calib.debevec import calibrate_debevec
from calib.mitsunaga_nayar import calibrate_mitsunaga_nayar
from calib.robertson import calibrate_robertson
from capture.cameras.sim import inverse_response
from merge_cl.merge import merge_debevec
from metrics import log2_errors_after_scale, rms, seen_mask

CURVES = ["linear", "gamma", "srgb", "filmic", "perchannel"]
SOLVERS = {"debevec": calibrate_debevec, "robertson": calibrate_robertson}
DATA = Path(os.environ.get("HDRCAP_TEST_DATA", Path(__file__).resolve().parents[2] / ".." / "shared" / "data"))


def curve_error(inv: np.ndarray, curve_name: str) -> float:
    """RMS stops over codes 10..245 after one scale per channel."""
    d = np.log2(inv[:, 10:246]) - np.log2(inverse_response(curve_name)[:, 10:246])
    d -= d.mean(axis=1, keepdims=True)
    return float(np.sqrt(np.mean(d**2)))


def opencv_inverse(frames, times, kind: str) -> np.ndarray:
    cal = cv2.createCalibrateDebevec() if kind == "debevec" else cv2.createCalibrateRobertson()
    crv = cal.process([np.ascontiguousarray(f[..., ::-1]) for f in frames], np.asarray(times, np.float32))
    inv = crv[:, 0, ::-1].T.astype(np.float64)
    for c in range(3):  # OpenCV's Robertson leaves NaN at codes no pixel hit (memorial): interpolate them
        ok = np.isfinite(inv[c]) & (inv[c] > 0)
        inv[c] = np.interp(np.arange(256), np.flatnonzero(ok), inv[c][ok])
    return inv / inv[:, 128:129]


@pytest.mark.parametrize("shake", [4])  # shake 0 is the easier case of the same histogram sampling
@pytest.mark.parametrize("curve_name", CURVES)
@pytest.mark.parametrize("solver", list(SOLVERS))
def test_recovers_true_curve(sim_bracket, solver, curve_name, shake):
    _, br = sim_bracket(curve=curve_name, shake=shake)
    curve = SOLVERS[solver](br.pixels, br.times_s)
    assert curve_error(curve.inverse, curve_name) <= 0.03
    assert (np.diff(curve.inverse, axis=1) > 0).all()
    assert curve.inverse.shape == (3, 256) and curve.unconstrained[:, [0, 255]].all()
    assert np.isfinite(curve.residual) and curve.summary["n_frames"] == 7


def test_robertson_reports_iterations_and_cap(sim_bracket):
    _, br = sim_bracket(curve="gamma", shake=4)
    c = calibrate_robertson(br.pixels, br.times_s, max_iter=2)
    assert c.params["iterations"] == [2, 2, 2] and c.params["converged"] == [False] * 3
    # The default threshold is reached well before the cap, and the curve is then the accurate one.
    d = calibrate_robertson(br.pixels, br.times_s)
    assert all(d.params["converged"]) and max(d.params["iterations"]) < d.params["max_iter"]
    assert curve_error(d.inverse, "gamma") <= 0.03
    # A stricter threshold takes more rounds (it is a real criterion, not a fixed count).
    strict = calibrate_robertson(br.pixels, br.times_s, tol=1e-5, max_iter=30)
    assert min(strict.params["iterations"]) > max(d.params["iterations"])
    with pytest.raises(ValueError, match="init"):
        calibrate_robertson(br.pixels, br.times_s, init="zero")


@pytest.mark.slow
@pytest.mark.parametrize("curve_name", CURVES)
def test_mitsunaga_nayar_ratios_and_merge(sim_bracket, curve_name):
    cam, br = sim_bracket(curve=curve_name, count=5)
    nominal = np.array([f.meta.nominal_exposure_s for f in br.frames])
    true_ratio = br.times_s[1:] / br.times_s[:-1]
    assert np.abs(nominal[1:] / nominal[:-1] / true_ratio - 1).max() > 0.04  # the nominal times really are off
    c = calibrate_mitsunaga_nayar(br.pixels, nominal)
    est = np.array(c.summary["ratios_estimated"])
    assert np.abs(est / true_ratio - 1).max() < 0.01, est / true_ratio
    assert 1 <= c.params["order"] <= 10
    con = ~c.unconstrained
    for ch in range(3):
        assert (np.diff(c.inverse[ch][con[ch]]) > 0).all()
    rad = merge_debevec(br.pixels, np.array(c.summary["times_s_estimated"]), c.inverse).radiance
    truth = cam.truth.radiance(br.frames[0])
    err = rms(log2_errors_after_scale(rad, truth, seen_mask(truth, br.times_s, inverse_response(curve_name))))
    print(f"[mitsunaga-nayar] {curve_name}: order {c.params['order']}, merged radiance {err:.4f} stops RMS")
    assert err <= 0.06


def test_jpeg_frames(sim_bracket):
    _, br = sim_bracket(curve="srgb", shake=4)
    jpg = []
    for p in br.pixels:
        ok, buf = cv2.imencode(".jpg", p[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        jpg.append(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy())
    assert curve_error(calibrate_debevec(jpg, br.times_s).inverse, "srgb") <= 0.15  # 4:2:0 chroma, quality 90
    # Robertson censors the near-clipped codes (JPEG ringing next to clipped areas); without that it
    # followed them to 0.40 stops off.  Green (mostly luma) is as good as on PNG frames.
    rob = calibrate_robertson(jpg, br.times_s).inverse
    assert curve_error(rob, "srgb") <= 0.08
    assert curve_error(rob[1:2], "srgb") <= 0.03


def test_consistency_detects_a_wrong_curve(sim_bracket):
    cam, br = sim_bracket(curve="filmic")
    good = bracket_consistency(br.pixels, br.times_s, cam.truth.inverse_response)
    wrong = bracket_consistency(br.pixels, br.times_s, inverse_response("gamma"))
    assert good.n_samples > 10000 and len(good.pairs) == 6
    assert good.rms_stops < 0.1 and wrong.rms_stops > 2 * good.rms_stops  # noise alone: 0.06
    # the systematic part: noise averages out of it (0.006 with the true curve), a wrong curve does not
    assert good.systematic_stops < 0.02 and good.rms_stops > 5 * good.systematic_stops
    assert wrong.systematic_stops > 0.5
    assert good.lo == (18, 18, 18)  # the filmic curve reaches 2 % of its code-245 exposure at code 18
    # Wrong times show up as the pair's mean offset.
    t = br.times_s.copy()
    t[3] *= 1.5
    bad_t = bracket_consistency(br.pixels, t, cam.truth.inverse_response)
    assert max(abs(p.mean_stops) for p in bad_t.pairs) > 0.5
    assert bad_t.systematic_stops > 0.15  # 0.20: two of the six pairs off by 0.58 stop


def test_consistency_uses_offsets(sim_bracket):
    from merge_cl.align import align_mtb

    cam, br = sim_bracket(curve="filmic", shake=6)
    offs = align_mtb(br.pixels, times=br.times_s).offsets
    aligned = bracket_consistency(br.pixels, br.times_s, cam.truth.inverse_response, offs)
    raw = bracket_consistency(br.pixels, br.times_s, cam.truth.inverse_response)
    assert aligned.rms_stops < 0.5 * raw.rms_stops


def test_bad_input_messages():
    f = [np.zeros((8, 8, 3), np.uint8)] * 2
    with pytest.raises(ValueError, match="2 frames but 3 exposure times"):
        calibrate_robertson(f, [1, 2, 3])
    with pytest.raises(ValueError, match="exposure times must be distinct"):
        calibrate_mitsunaga_nayar(f, [1, 1])
    with pytest.raises(ValueError, match="max_order"):
        calibrate_mitsunaga_nayar(f, [1, 2], max_order=11)
    with pytest.raises(ValueError, match="offsets"):
        bracket_consistency(f, [1, 2], np.tile(np.linspace(0.1, 2, 256), (3, 1)), [(0, 0)])


def _load(name: str):
    listing = DATA / name / "exposure_times.csv"
    if not listing.is_file():
        pytest.skip(f"real data '{name}' not found under {DATA} (set HDRCAP_TEST_DATA)")
    from capture.frames import read_frame

    rows = list(csv.DictReader(listing.open()))
    return [read_frame(DATA / name / r["filename"]).pixels for r in rows], np.array(
        [float(r["exposure_time_s"]) for r in rows])


def _split(px, times, inv, mask, lo=10, hi=245):
    """Split-halves protocol: odd / even frames merged with one curve, compared where both halves measured.

    A pixel-channel counts when each half has a frame with its code in ``lo..hi`` (not clipped or
    near-clipped in every frame of that half) and ``mask`` keeps it (memorial: not a blue registration
    marker).  Returns (RMS stops, systematic part): the systematic part is the RMS over 20 radiance
    quantile bins of the bin's mean log ratio, what a curve error produces (noise and sub-pixel
    registration average out in a bin).
    """
    o, e = list(range(0, len(px), 2)), list(range(1, len(px), 2))
    a = merge_debevec([px[i] for i in o], times[o], inv).radiance
    b = merge_debevec([px[i] for i in e], times[e], inv).radiance
    m = np.repeat(mask[..., None], 3, axis=2)
    for half in (o, e):
        m &= np.any([(px[i] >= lo) & (px[i] <= hi) for i in half], axis=0)
    d = np.log2(a[m] / b[m])
    level = np.log2(a[m] * b[m])
    bins = np.digitize(level, np.quantile(level, np.linspace(0, 1, 21)[1:-1]))
    sys_part = np.sqrt(np.mean([d[bins == k].mean() ** 2 for k in range(20)]))
    return float(np.sqrt(np.mean(d**2))), float(sys_part)


@pytest.mark.real_data
@pytest.mark.parametrize("solver", ["debevec", "robertson"])
def test_real_split_halves(solver):
    px, times = _load("memorial")
    marker = np.zeros(px[0].shape[:2], bool)
    for p in px:
        marker |= np.all(p == (0, 0, 255), axis=2)
    fn = {"debevec": calibrate_debevec, "robertson": calibrate_robertson}[solver]
    ours, ours_sys = _split(px, times, fn(px, times, mask=~marker).inverse, ~marker)
    cv, cv_sys = _split(px, times, np.maximum.accumulate(opencv_inverse(px, times, solver), axis=1), ~marker)
    # What stays is zero-mean per radiance level (film grain, registration), not the curve: the systematic
    # part is the curve's test. bench/split_halves.py prints the figures.
    assert ours <= 1.02 * cv
    assert ours_sys <= 0.05


@pytest.mark.parametrize("max_pixels", [1 << 20, 5000])
def test_consistency_equals_a_pixel_by_pixel_sum(max_pixels):
    """The joint-histogram sums give the figures a pixel-by-pixel pass over the same grid gives: per
    pair RMS and mean, sample counts, with offsets, on every pixel (stride 1) and on a stride grid."""
    rng = np.random.default_rng(3)
    h, w = 71, 97
    frames = [rng.integers(0, 256, (h, w, 3)).astype(np.uint8) for _ in range(4)]
    times = np.array([1 / 30, 1 / 120, 1 / 60, 1 / 240])
    inv = np.sort(rng.uniform(0.01, 3.0, (3, 256)), axis=1)
    offs = [(2, -1), (0, 0), (-3, 4), (1, 2)]
    got = bracket_consistency(frames, times, inv, offs, max_pixels=max_pixels)
    stride = max(1, int(np.ceil(np.sqrt(h * w / max_pixels))))
    order = np.argsort(times)
    want_sq, want_n = 0.0, 0
    bands: dict[tuple[int, int, int], list[float]] = {}
    assert got.lo == (10, 10, 10)  # this curve reaches 2 % of its code-245 exposure below code 10
    for pi, ((a, b), p) in enumerate(zip(zip(order[:-1], order[1:]), got.pairs)):
        (dxa, dya), (dxb, dyb) = offs[a], offs[b]
        x0, x1 = max(0, dxa, dxb), min(w, w + dxa, w + dxb)
        y0, y1 = max(0, dya, dyb), min(h, h + dya, h + dyb)
        za = frames[a][y0 - dya:y1 - dya, x0 - dxa:x1 - dxa]
        zb = frames[b][y0 - dyb:y1 - dyb, x0 - dxb:x1 - dxb]
        nh, nw = za.shape[0] // stride * stride, za.shape[1] // stride * stride
        if stride > 1:
            za, zb = za[:nh:stride, :nw:stride], zb[:nh:stride, :nw:stride]
        d = []
        for c in range(3):
            ca, cb = za[..., c].ravel(), zb[..., c].ravel()
            ok = (ca >= 10) & (ca <= 245) & (cb >= 10) & (cb <= 245)
            ea, eb = np.log2(inv[c, ca[ok]] / times[a]), np.log2(inv[c, cb[ok]] / times[b])
            d.append(ea - eb)
            for key, v in zip(np.floor((ea + eb) / 2 / 0.5).astype(int), ea - eb):
                bands.setdefault((pi, c, int(key)), []).append(float(v))
        d = np.concatenate(d)
        assert (p.frame_a, p.frame_b, p.n_samples) == (a, b, d.size)
        assert p.rms_stops == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-10)
        assert p.mean_stops == pytest.approx(d.mean(), rel=1e-9, abs=1e-12)
        want_sq += float(np.sum(d**2))
        want_n += d.size
    assert got.n_samples == want_n and got.rms_stops == pytest.approx(np.sqrt(want_sq / want_n), rel=1e-10)
    # the systematic figure: per pair, channel and half-stop band of the mean level, n * mean^2, summed
    want_sys = np.sqrt(sum(len(v) * np.mean(v) ** 2 for v in bands.values()) / want_n)
    assert got.systematic_stops == pytest.approx(want_sys, rel=1e-9)
    assert (stride > 1) == (max_pixels == 5000)


# -- refusals: a bracket without overlap between its frames carries no response information -------------


def _no_overlap_frames(blue_only: bool = False) -> tuple[list[np.ndarray], np.ndarray]:
    """Two frames of a 6-decade ramp, 9.2 stops apart, linear 8-bit: no pixel is unclipped in both.

    With ``blue_only``, red and green follow a steep power curve (x^(1/4)) whose 8-bit range is wide
    enough for the frames to overlap, so only the blue channel lacks overlap.
    """
    e = np.logspace(-3, 3, 128 * 128).reshape(128, 128)
    times = np.array([1e-3, 0.6])
    frames = []
    for t in times:
        x = np.clip(e * t, 0.0, 1.0)
        rg = x ** 0.25 if blue_only else x
        frames.append(np.stack([np.round(255 * rg), np.round(255 * rg), np.round(255 * x)], -1).astype(np.uint8))
    lin = [f[..., 2] for f in frames]
    assert not (((lin[0] > 0) & (lin[0] < 255)) & ((lin[1] > 0) & (lin[1] < 255))).any()  # the premise
    return frames, times


@pytest.mark.parametrize("solver", ["debevec", "robertson", "robertson-linear"])
def test_bracket_without_overlap_is_refused_not_flat(solver):
    """Before: both solvers returned a flat curve (residual ~0): nothing ties one frame's codes to
    another's, so the fit was the smoothness prior alone.  Now refused, naming the channel."""
    frames, times = _no_overlap_frames()
    fn = {"debevec": calibrate_debevec, "robertson": calibrate_robertson,
          "robertson-linear": lambda f, t: calibrate_robertson(f, t, init="linear")}[solver]
    with pytest.raises(ValueError, match=r"channel 0 \(red\): no scene point is unclipped in two frames"):
        fn(frames, times)


def test_only_the_channel_without_overlap_is_named():
    frames, times = _no_overlap_frames(blue_only=True)
    with pytest.raises(ValueError, match=r"channel 2 \(blue\): no scene point is unclipped in two frames"):
        calibrate_debevec(frames, times)
    with pytest.raises(ValueError, match=r"channel 2 \(blue\): no scene point is unclipped in two frames .*1\.\.254"):
        calibrate_robertson(frames, times, init="linear", lo=1, hi=254)
    # Mitsunaga-Nayar gave numpy's bare "need at least one array to concatenate".
    with pytest.raises(ValueError, match=r"channel 2 \(blue\): no scene point has codes in 5\.\.250 in two"):
        calibrate_mitsunaga_nayar(frames, times)
    for f in frames:
        f[..., 2] = 255  # blue clipped everywhere: no tuple at all
    with pytest.raises(ValueError, match=r"channel 2 \(blue\): no scene point has codes in 5\.\.250 in two"):
        calibrate_mitsunaga_nayar(frames, times)


@pytest.mark.parametrize(("step", "match"), [(10.0, "no scene point is unclipped in two frames"),
                                             (8.0, r"under-determined .*unclipped in two frames .*< 255")])
def test_simulated_bracket_too_wide_is_refused(sim_bracket, step, match):
    """The simulated linear camera, 2 frames 10 stops apart (no overlap: a flat curve before) or 8 stops
    apart (125 overlapping samples: a curve 0.74 stops RMS off the truth before)."""
    _, br = sim_bracket(center_s=1 / 250, ev_step=step, count=2, curve="linear", width=320, height=240)
    with pytest.raises(ValueError, match=r"channel \d \(\w+\): " + match):
        calibrate_debevec(br.pixels, br.times_s)
    with pytest.raises(ValueError, match=r"channel \d \(\w+\): .*unclipped in two frames"):
        calibrate_robertson(br.pixels, br.times_s)  # its censoring 3..238 leaves no overlap even at 8 stops


def test_codes_seen_only_without_overlap_are_unconstrained(sim_bracket):
    """A code counts as constrained only where it occurs in a row unclipped in two frames (and inside the
    measured range: a code whose ``ln g`` steps by more than a stop from its neighbour's measures no exposure,
    :func:`calib.curve.measured_codes`)."""
    from calib.debevec import overlap_rows
    from calib.sampling import sample_grossberg

    _, br = sim_bracket(curve="filmic", shake=4)
    curve = calibrate_debevec(br.pixels, br.times_s)
    s = sample_grossberg(br.pixels, 512)
    unc = np.ones(256, bool)
    unc[[0, 255]] = False
    for c in range(3):
        rows = overlap_rows(s[c], unc, f"channel {c}", "1..254")
        seen = np.zeros(256, bool)
        seen[s[c][rows].ravel()] = True
        seen[[0, 255]] = False
        lo, hi = curve.measured[c]
        seen[:lo] = seen[hi + 1 :] = False
        np.testing.assert_array_equal(~curve.unconstrained[c], seen)
        assert lo <= 3 and hi >= 250  # the range cut only the extreme codes


@pytest.mark.parametrize("bad", [0, -5, 2.5, True])
def test_consistency_max_pixels_must_be_a_positive_integer(bad):
    f = [np.full((8, 8, 3), 100, np.uint8), np.full((8, 8, 3), 150, np.uint8)]
    with pytest.raises(ValueError, match="max_pixels must be an integer >= 1"):
        bracket_consistency(f, [1, 2], np.tile(np.linspace(0.1, 2, 256), (3, 1)), max_pixels=bad)


def test_consistency_default_lo_not_below_hi_is_a_clear_error():
    f = [np.full((8, 8, 3), 3, np.uint8), np.full((8, 8, 3), 4, np.uint8)]
    with pytest.raises(ValueError, match="need 0 < lo < hi < 255: the default lo"):
        bracket_consistency(f, [1, 2], np.tile(np.linspace(0.1, 2, 256), (3, 1)), hi=5)


def test_robertson_spans_a_gap_at_the_normalising_code():
    """Scene points whose codes never reach 120..136 (a bracket of flat blocks): with smoothness the curve
    spans the gap, so it is still normalised at code 128 and follows the truth elsewhere; without smoothness
    nothing defines code 128 and the fit says so."""
    from calib.curve import NORM_CODE
    from calib.robertson import robertson_weights, solve_robertson_channel

    rng = np.random.default_rng(4)
    truth = (np.arange(256) / 255.0) ** 2.2
    times = np.array([1.0, 2.0, 4.0])
    e = rng.uniform(0.002, 1.0, 4000)
    codes = np.clip(np.round(255.0 * np.minimum(e[:, None] * times[None, :] / 4.0, 1.0) ** (1 / 2.2)), 0, 255)
    keep = ~((codes >= 120) & (codes <= 136)).any(axis=1)
    codes = codes[keep].astype(np.uint8)
    assert not (codes == NORM_CODE).any()
    inv, constrained, _, _ = solve_robertson_channel(codes, np.ones(len(codes)), times, robertson_weights(),
                                                     smoothness=1.0)
    assert inv[NORM_CODE] == pytest.approx(1.0) and not constrained[NORM_CODE]
    d = np.log2(inv[constrained & (np.arange(256) >= 20)]) - np.log2(truth[constrained & (np.arange(256) >= 20)])
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.05  # 0.030 with the gap's points kept
    with pytest.raises(ValueError, match=f"code {NORM_CODE} never occurs"):
        solve_robertson_channel(codes, np.ones(len(codes)), times, robertson_weights(), smoothness=0.0)
