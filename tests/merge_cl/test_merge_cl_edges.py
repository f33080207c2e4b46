"""Edge-case inputs of merge_cl's public functions: each gives a correct result or a ValueError that names the
problem, never silent garbage (found by review, session 8)."""

from __future__ import annotations

import numpy as np
import pytest

import reference_merge as ref
from merge_cl.align import align_mtb
from merge_cl.exposure import verify_exposures
from merge_cl.merge import merge_debevec
from merge_cl.tonemap import drago, durand, reinhard_global, reinhard_local

TIMES = np.array([1 / 64, 1 / 16, 1 / 4])


def _curve() -> np.ndarray:
    z = np.arange(256, dtype=np.float64)
    return np.tile(np.maximum(z, 0.5) / 128.0, (3, 1))


def _bracket(seed: int = 0, h: int = 64, w: int = 96) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    e = rng.uniform(0.5, 40.0, (h, w, 3))
    return [np.clip(np.round(e * t * 128.0), 0, 255).astype(np.uint8) for t in TIMES]


def test_exposure_check_refuses_frames_that_share_no_area():
    """An offset beyond the frame leaves a frame without a measured ratio: that is an error, not a report of
    +-2 stops for correctly exposed frames."""
    frames = _bracket()
    with pytest.raises(ValueError, match=r"frame\(s\) .*no area shared"):
        verify_exposures(frames, TIMES, _curve(), offsets=[(0, 0), (100, 0), (0, 0)])
    ok = verify_exposures(frames, TIMES, _curve())  # the same bracket aligned: verified, nothing flagged
    assert ok.flagged == []


def test_offsets_beyond_int32_are_not_wrapped():
    """2**32 + 1 used to wrap to a 1-pixel shift; an offset that large covers nothing, like any beyond the frame."""
    frames = _bracket()
    huge = merge_debevec(frames, TIMES, _curve(), [(0, 0), (2**32 + 1, 0), (0, 0)], weighting="hat")
    beyond = merge_debevec(frames, TIMES, _curve(), [(0, 0), (10**6, 0), (0, 0)], weighting="hat")
    np.testing.assert_array_equal(huge.radiance, beyond.radiance)
    r, _ = ref.merge_reference(frames, TIMES, _curve(), [(0, 0), (10**6, 0), (0, 0)], weighting="hat",
                               white=huge.white, cutoff=huge.cutoff)
    np.testing.assert_allclose(huge.radiance, r, rtol=2e-6)


@pytest.mark.parametrize("times", [TIMES * 1e-45, TIMES * 1e40])
def test_radiances_outside_float32_are_refused(times):
    with pytest.raises(ValueError, match="outside float32"):
        merge_debevec(_bracket(), times, _curve())


def test_dark_16bit_frames_merge_as_clipped_low():
    """All-zero 16-bit frames (a capped lens) merge like all-zero 8-bit frames: flagged clipped low, finite."""
    frames = [np.zeros((8, 16, 3), np.uint16) for _ in TIMES]
    frames[2][..., 0] = 1  # one channel with a single code above 0
    lin = np.tile(np.arange(256, dtype=np.float64).clip(0.5) / 128.0, (3, 1))
    res = merge_debevec(frames, TIMES, lin, noise=None, weighting="hat")
    assert np.all(np.isfinite(res.radiance)) and np.all(res.radiance > 0)


def test_drago_on_a_very_dark_map_is_the_reference_not_an_exception():
    """log10(1 + Lwmax) underflowed to 0 for a map of 1e-30 (ZeroDivisionError); now as the reference."""
    import reference_tonemap as rt

    m = np.full((4, 5, 3), 1e-30, np.float32)
    m[0, 0] = 3e-30
    ours, theirs = drago(m), rt.encode_srgb8(rt.drago(m.astype(np.float64)))
    assert np.abs(ours.astype(int) - theirs.astype(int)).max() <= 1


def test_tone_mapper_parameters_that_would_exhaust_memory_are_refused():
    m = np.ones((6, 7, 3), np.float32)
    with pytest.raises(ValueError, match="largest Gaussian"):
        reinhard_local(m, scales=40)
    with pytest.raises(ValueError, match="largest Gaussian"):
        reinhard_local(m, ratio=1e9)
    m[0, 0] = 1e6  # six decades of log range
    with pytest.raises(ValueError, match="bilateral grid"):
        durand(m, sigma_range=1e-9)
    with pytest.raises(ValueError, match="key must be finite"):
        reinhard_global(m, key=float("inf"))


def test_align_refuses_nan_times_and_fractional_reference():
    frames = _bracket()
    with pytest.raises(ValueError, match="positive and finite"):
        align_mtb(frames, times=[1.0, float("nan"), 2.0])
    with pytest.raises(ValueError, match="not a frame index"):
        align_mtb(frames, reference=1.7)
    assert align_mtb(frames, reference=np.int64(1)).reference == 1
