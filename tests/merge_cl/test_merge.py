"""merge_cl.merge against the float64 numpy reference, and its clipping rules."""

from __future__ import annotations

import numpy as np
import pytest

from merge_cl.merge import CLIPPED_HIGH, CLIPPED_LOW, merge, merge_debevec
from merge_cl.noise import NoiseModel
from reference_merge import merge_reference

TIMES = [1 / 256, 1 / 64, 1 / 16, 1 / 4, 1.0]


def _curve() -> np.ndarray:
    g = np.tile(np.exp(np.linspace(-7.0, 0.3, 256)), (3, 1))
    g[0] *= 0.9
    g[2] **= 1.05
    return g


def _frames(rng, shape=(67, 91), n=5, dtype=np.uint8):
    top = 256 if dtype == np.uint8 else 65536
    frames = [rng.integers(0, top, (*shape, 3)).astype(dtype) for _ in range(n)]
    for f in frames:  # a region clipped high in every frame, one clipped low
        f[5:15, 5:25] = top - 1
        f[40:50, 60:80] = 0
    return frames


@pytest.mark.parametrize("lanes", [8, pytest.param(16, marks=pytest.mark.slow)])
@pytest.mark.parametrize("guard", [True, False])
@pytest.mark.parametrize("weighting", ["noise", "hat", "hat_dt"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_matches_float64_reference(monkeypatch, weighting, dtype, guard, lanes):
    """The vector kernels at both widths (8 lanes on AVX2, 16 on AVX-512; whichever the device has is
    the default) against the float64 reference: shifts, both clipped ends, the guard, every weighting."""
    import importlib

    monkeypatch.setattr(importlib.import_module("merge_cl.merge"), "MERGE8_LANES", lanes)
    rng = np.random.default_rng(7)
    frames = _frames(rng, dtype=dtype)
    offsets = [(3, -2), (0, 0), (-5, 4), (1, 1), (11, -7)]
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    got = merge_debevec(frames, TIMES, _curve(), offsets, weighting=weighting, noise=noise, guard=guard)
    ref, flags = merge_reference(frames, TIMES, _curve(), offsets, weighting=weighting,
                                 white=got.white, cutoff=got.cutoff, noise=noise, guard=guard)
    rel = np.abs(got.radiance.astype(np.float64) - ref) / ref
    assert rel.max() <= 1e-5
    np.testing.assert_array_equal(got.clipped, flags)


def test_reference_on_sim_bracket_with_fitted_noise(sim_bracket):
    """Realistic codes (clipping, guard active): kernel equals the float64 reference, default weighting."""
    cam, br = sim_bracket(curve="filmic", count=5, ev_step=2.0, scene="window", seed=2, width=160, height=120)
    inv = cam.truth.inverse_response
    got = merge_debevec(br.pixels, br.times_s, inv)
    ref, flags = merge_reference(br.pixels, br.times_s, inv, white=got.white, cutoff=got.cutoff, noise=got.noise)
    assert np.max(np.abs(got.radiance - ref) / ref) <= 1e-5
    np.testing.assert_array_equal(got.clipped, flags)


def test_clipped_everywhere_takes_shortest_or_longest_and_is_flagged():
    """High: the shortest exposure's value, made neutral (largest channel); low: the longest's."""
    rng = np.random.default_rng(1)
    frames = _frames(rng)
    g = _curve()
    r = merge_debevec(frames, TIMES, g)
    high = r.radiance[5:15, 5:25]
    low = r.radiance[40:50, 60:80]
    np.testing.assert_allclose(high, np.full(high.shape, g[:, 255].max() / TIMES[0]), rtol=1e-6)
    np.testing.assert_allclose(low, np.broadcast_to(g[:, 0] / TIMES[-1], low.shape), rtol=1e-6)
    assert np.all(r.clipped[5:15, 5:25] == CLIPPED_HIGH)
    assert np.all(r.clipped[40:50, 60:80] == CLIPPED_LOW)
    assert np.all(np.isfinite(r.radiance)) and np.all(r.radiance > 0)


def test_exact_radiance_for_noise_free_codes():
    """With codes made by the curve itself, every unclipped sample gives the same E: the merge returns it."""
    g = _curve()
    rng = np.random.default_rng(3)
    e = np.exp(rng.uniform(np.log(g[1, 20] / TIMES[0] * 1e-2), np.log(g[1, 230] / TIMES[-1] * 1e2), (40, 50)))
    # inverse of the curve: code whose g is nearest to E·t (codes are exact where g(z) = E·t)
    z = np.searchsorted(g[1], e[..., None] * np.array(TIMES)).clip(0, 255)
    frames = [np.repeat(z[..., k : k + 1], 3, axis=2).astype(np.uint8) for k in range(len(TIMES))]
    e_exact = np.exp(np.log(g[1][z]) - np.log(TIMES))  # per-frame estimates
    r = merge(frames, TIMES, np.tile(g[1], (3, 1)))
    # the merge is a weighted average of the per-frame estimates: within their range
    lo = e_exact.min(axis=2) * (1 - 1e-5)
    hi = e_exact.max(axis=2) * (1 + 1e-5)
    assert np.all((r[..., 1] >= lo) & (r[..., 1] <= hi))


def test_offsets_shift_the_sampling():
    """A frame shifted by (dx, dy) and merged with that offset equals the unshifted merge."""
    rng = np.random.default_rng(5)
    base = _frames(rng, shape=(60, 80), n=3)
    t = TIMES[:3]
    dx, dy = 4, -3
    shifted = [np.roll(np.roll(f, -dy, axis=0), -dx, axis=1) for f in base]
    nm = NoiseModel.from_electrons(8000.0, 3.0)  # given: a fit would see the rolled-in borders
    a = merge_debevec(base, t, _curve(), noise=nm).radiance
    b = merge_debevec(shifted, t, _curve(), offsets=[(dx, dy)] * 3, noise=nm).radiance
    np.testing.assert_allclose(b[10:50, 10:70], a[10:50, 10:70], rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"times_s": [1, 2]}, "exposure times"),
        ({"times_s": [1, 0, 2, 3, 4]}, "positive"),
        ({"inverse_response": np.ones((256, 3))}, "3×256"),
        ({"inverse_response": np.zeros((3, 256))}, "positive"),
        ({"offsets": [(0, 0)]}, "offsets"),
        ({"weighting": "gauss"}, "weighting"),
    ],
)
def test_bad_arguments_are_clear(kwargs, message):
    rng = np.random.default_rng(0)
    args = {"frames": _frames(rng, n=5), "times_s": TIMES, "inverse_response": _curve()}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        merge_debevec(**args)


def test_mismatched_frames_rejected():
    rng = np.random.default_rng(0)
    frames = _frames(rng, n=2)
    frames[1] = frames[1][:-1]
    with pytest.raises(ValueError, match="frame 1"):
        merge_debevec(frames, TIMES[:2], _curve())


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("weighting", ["noise", "hat"])
@pytest.mark.parametrize("n", [2, pytest.param(9, marks=pytest.mark.slow)])
def test_fast_path_any_frame_order_and_count(weighting, n, dtype):
    """The vector kernels (merge8, merge16) take the frames sorted by time: unsorted input, tied
    longest times and other frame counts (one build per count) still match the float64 reference."""
    rng = np.random.default_rng(11 + n)
    frames = _frames(rng, shape=(41, 77), n=n, dtype=dtype)
    times = list(np.geomspace(1 / 512, 1.0, n)[rng.permutation(n)])
    times[int(np.argmin(times))] = max(times)  # argmax is now not the last frame in stable time order
    offsets = [tuple(int(v) for v in rng.integers(-6, 7, 2)) for _ in range(n)]
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    got = merge_debevec(frames, times, _curve(), offsets, weighting=weighting, noise=noise)
    ref, flags = merge_reference(frames, times, _curve(), offsets, weighting=weighting,
                                 white=got.white, cutoff=got.cutoff, noise=noise)
    assert np.max(np.abs(got.radiance.astype(np.float64) - ref) / ref) <= 1e-5
    np.testing.assert_array_equal(got.clipped, flags)


def test_read_only_frames_and_reused_output():
    """Read-only frames (cannot back a zero-copy buffer) give the same map; ``out=`` is filled in place."""
    rng = np.random.default_rng(4)
    frames = _frames(rng)
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    a = merge_debevec(frames, TIMES, _curve(), noise=noise).radiance
    ro = [f.copy() for f in frames]
    for f in ro:
        f.flags.writeable = False
    out = np.full(frames[0].shape, -1.0, np.float32)
    b = merge_debevec(ro, TIMES, _curve(), noise=noise, out=out)
    assert b.radiance is out
    np.testing.assert_array_equal(out, a)
    with pytest.raises(ValueError, match="out must be"):
        merge_debevec(frames, TIMES, _curve(), noise=noise, out=np.empty((3, 3, 3), np.float32))


@pytest.mark.parametrize("lanes", [8, pytest.param(16, marks=pytest.mark.slow)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("width", [5, 16, 33])
def test_fast_path_row_tails_and_narrow_frames(monkeypatch, width, dtype, lanes):
    """``merge8`` / ``merge16`` merge 8 or 16 pixels per work-item (by the device's vector width; both
    built here): frames narrower than one vector, an exact multiple and a partial last vector (lanes
    past the row computed but not stored), with shifts that put lanes outside the frame, all match the
    float64 reference; nothing is written past the row."""
    import importlib

    monkeypatch.setattr(importlib.import_module("merge_cl.merge"), "MERGE8_LANES", lanes)
    rng = np.random.default_rng(20 + width)
    frames = _frames(rng, shape=(23, width), n=3, dtype=dtype)
    offsets = [(2, 1), (0, 0), (-3, -2)]
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    h = frames[0].shape[0]
    backing = np.full(h * width * 3 + 64, -7.0, np.float32)  # sentinel after the map
    out = backing[: h * width * 3].reshape(h, width, 3)
    got = merge_debevec(frames, TIMES[:3], _curve(), offsets, noise=noise, out=out)
    ref, flags = merge_reference(frames, TIMES[:3], _curve(), offsets,
                                 white=got.white, cutoff=got.cutoff, noise=noise)
    assert np.max(np.abs(got.radiance.astype(np.float64) - ref) / ref) <= 1e-5
    np.testing.assert_array_equal(got.clipped, flags)
    assert np.all(backing[h * width * 3 :] == -7.0)


@pytest.mark.parametrize("lanes", [8, pytest.param(16, marks=pytest.mark.slow)])
@pytest.mark.parametrize("weighting", ["noise", "hat_dt"])
def test_merge16_equals_the_scalar_16bit_kernel(monkeypatch, weighting, lanes):
    """merge16 (the 16-bit vector path, 8 and 16 lanes) gives the scalar merge_debevec kernel's map and
    flags: shifts, clipping high and low, the guard, 12-bit data in 16-bit words."""
    import importlib

    mod = importlib.import_module("merge_cl.merge")
    monkeypatch.setattr(mod, "MERGE8_LANES", lanes)
    rng = np.random.default_rng(31)
    frames = [(f >> 4) for f in _frames(rng, shape=(57, 83), dtype=np.uint16)]  # 12-bit values
    offsets = [(3, -2), (0, 0), (-5, 4), (1, 1), (11, -7)]
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    fast = merge_debevec(frames, TIMES, _curve(), offsets, weighting=weighting, noise=noise)
    monkeypatch.setattr(mod, "_MERGE16", False)
    slow = merge_debevec(frames, TIMES, _curve(), offsets, weighting=weighting, noise=noise)
    assert np.max(np.abs(fast.radiance / slow.radiance - 1.0)) <= 1e-6
    np.testing.assert_array_equal(fast.clipped, slow.clipped)
    assert (fast.clipped != 0).any() and (fast.clipped == 0).any()


@pytest.mark.parametrize("shape", [(1, 1), (7, 5), (600, 1100)])
def test_radiance_stats_are_rec709_luminance(shape):
    """min / max / percentiles of Y = 0.2126 R + 0.7152 G + 0.0722 B against float64 numpy: a swapped
    channel or weight, or extremes taken from a subsample, would be far off."""
    from merge_cl.merge import radiance_stats

    rng = np.random.default_rng(5)
    rad = rng.lognormal(0.0, 3.0, (*shape, 3)).astype(np.float32) * np.float32([1.0, 0.01, 100.0])
    rad[shape[0] // 2, min(shape[1] - 1, shape[1] // 3 | 1), 1] = 1e6  # one bright green pixel, an odd column
    y = rad.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    got = radiance_stats(rad)
    assert got["min"] == pytest.approx(y.min(), rel=1e-6)
    assert got["max"] == pytest.approx(y.max(), rel=1e-6)
    sub = y[:: max(1, shape[0] // 512), :: max(1, shape[1] // 512)]
    for key, q in (("p01", 1), ("p50", 50), ("p99", 99)):
        assert got[key] == pytest.approx(np.percentile(sub, q), rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("weighting", ["noise", "hat_dt"])
def test_merge16_linear_sensor_closed_form(monkeypatch, weighting):
    """A linear curve (a RAW camera's: g(z) proportional to z from code 1 up) takes merge16's
    closed-form interpolation (LINEAR16, no table): the same map as the scalar kernel's table
    interpolation and the float64 reference, including values below 257 (between nodes 0 and 1)."""
    import importlib

    from capture.pipeline import linear_inverse_response

    mod = importlib.import_module("merge_cl.merge")
    inv = linear_inverse_response() * np.array([[1.0], [0.8], [1.3]])  # a white balance per channel
    assert mod.is_linear_curve(inv) and not mod.is_linear_curve(_curve())
    rng = np.random.default_rng(41)
    frames = [(f >> 2) for f in _frames(rng, shape=(53, 87), dtype=np.uint16)]  # 14-bit values
    frames[0][20:30, 30:60] = rng.integers(0, 257, (10, 30, 3))  # dark: below the first node
    offsets = [(3, -2), (0, 0), (-5, 4), (1, 1), (11, -7)]
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    fast = merge_debevec(frames, TIMES, inv, offsets, weighting=weighting, noise=noise)
    ref, flags = merge_reference(frames, TIMES, inv, offsets, weighting=weighting,
                                 white=fast.white, cutoff=fast.cutoff, noise=noise)
    assert np.max(np.abs(fast.radiance.astype(np.float64) - ref) / ref) <= 1e-5
    np.testing.assert_array_equal(fast.clipped, flags)
    monkeypatch.setattr(mod, "_MERGE16", False)
    slow = merge_debevec(frames, TIMES, inv, offsets, weighting=weighting, noise=noise)
    # the closed form rounds differently from the table's interpolation: a few float32 ulps
    assert np.max(np.abs(fast.radiance / slow.radiance - 1.0)) <= 4e-6
    np.testing.assert_array_equal(fast.clipped, slow.clipped)
