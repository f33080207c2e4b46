"""The merge at the edges of what was measured: a warped frame's uncovered border, and codes outside the
curve's measured range (merge_cl.coverage), against the float64 reference (tests/reference_merge.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from merge_cl.merge import CLIPPED_HIGH, CLIPPED_LOW, merge_debevec
from merge_cl.noise import NoiseModel
from merge_cl.registration import Registration, warp_coverage, warp_frames
from reference_merge import merge_reference

SIZE = {"width": 160, "height": 120}


def _rotated_bracket(sim_bracket):
    """A tripod bracket whose non-reference frames are rotated by up to 2.5° and shifted by up to 9 px:
    wide uncovered wedges along every border, in the frames that clip the window (the long ones) too."""
    cam, br = sim_bracket(scene="window", curve="filmic", count=5, seed=3, **SIZE)
    ref = int(np.argsort(br.times_s)[2])
    h, w = br.pixels[0].shape[:2]
    params = [(2.5, 9.0, -6.0), (-1.5, -4.0, 7.5), (1.0, 6.5, 8.0), (-2.0, -9.0, -5.0)]
    warps = []
    for k in range(len(br.pixels)):
        m = np.eye(3)
        if k != ref:
            theta, tx, ty = params.pop()
            m[:2] = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), theta, 1.0)
            m[0, 2] += tx
            m[1, 2] += ty
        warps.append(m)
    reg = Registration("euclidean", ref, tuple(warps), (1.0,) * 5, (True,) * 5)
    frames = warp_frames(list(br.pixels), reg)
    return cam, br, frames, warp_coverage((h, w), reg)


@pytest.mark.parametrize("weighting", ["noise", "hat_dt"])
def test_uncovered_samples_get_no_weight_against_reference(sim_bracket, weighting):
    """Kernel + coverage = the float64 reference that drops uncovered samples and takes the clipped-pixel
    rule from the covering frames only; bit-identical flags."""
    cam, br, frames, cov = _rotated_bracket(sim_bracket)
    inv = cam.truth.inverse_response
    assert min(int((~c).sum()) for c in cov if not c.all()) > 500  # the wedges are there
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    got = merge_debevec(frames, br.times_s, inv, weighting=weighting, noise=noise, coverage=cov)
    ref, flags = merge_reference(frames, br.times_s, inv, weighting=weighting, white=got.white,
                                 cutoff=got.cutoff, noise=noise, coverage=cov)
    assert np.max(np.abs(got.radiance.astype(np.float64) - ref) / ref) <= 1e-5
    np.testing.assert_array_equal(got.clipped, flags)
    # the clipped-pixel rule matters along the borders here: some flagged pixels lack a frame
    assert np.count_nonzero(flags & ~np.logical_and.reduce(cov)) > 0


def test_no_pixel_takes_an_uncovering_frames_value(sim_bracket):
    """Whatever codes a frame holds outside its covered area (here random ones), the merge is the same:
    no pixel takes, or is voted on by, a frame that does not cover it."""
    cam, br, frames, cov = _rotated_bracket(sim_bracket)
    inv = cam.truth.inverse_response
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    clean = merge_debevec(frames, br.times_s, inv, noise=noise, coverage=cov)
    rng = np.random.default_rng(5)
    junk = []
    for f, c in zip(frames, cov):
        g = f.copy()
        g[~c] = rng.integers(0, 256, size=(int((~c).sum()), 3), dtype=np.uint8)
        junk.append(g)
    noisy = merge_debevec(junk, br.times_s, inv, noise=noise, coverage=cov)
    np.testing.assert_array_equal(noisy.radiance, clean.radiance)
    np.testing.assert_array_equal(noisy.clipped, clean.clipped)
    # without the coverage the same junk is merged in: the masks are what keeps it out
    leaked = merge_debevec(junk, br.times_s, inv, noise=noise)
    assert np.count_nonzero(np.any(leaked.radiance != clean.radiance, axis=2)) > 1000


def test_border_of_clipped_reference_takes_the_covering_short_frame():
    """The euclidean preview's dark top rows: the reference clipped high, the short frame shifted away
    from the top rows. Each channel there must be the reference's shortest covering frame's (itself,
    clipped high), made neutral and flagged high -- not the uncovered frames' code 0 (black)."""
    h, w = 12, 16
    g = np.tile(np.exp(np.linspace(-6.0, 1.0, 256)), (3, 1))
    short = np.full((h, w, 3), 120, np.uint8)
    ref = np.full((h, w, 3), 255, np.uint8)
    long_ = np.full((h, w, 3), 255, np.uint8)
    cov_short = np.ones((h, w), bool)
    cov_short[:4] = False  # the top rows: the short frame does not reach them
    frames = [short.copy(), ref, long_]
    frames[0][:4] = 0
    cov = [cov_short, np.ones((h, w), bool), cov_short.copy()]
    times = [1 / 320, 1 / 80, 1 / 20]
    r = merge_debevec(frames, times, g, weighting="hat_dt", coverage=cov)
    top = r.radiance[:4]
    np.testing.assert_allclose(top, g[0, 255] / (1 / 80), rtol=1e-5)  # the reference's clipped value
    assert (r.clipped[:4] == CLIPPED_HIGH).all() and (r.clipped[4:] == 0).all()
    np.testing.assert_allclose(r.radiance[4:], g[0, 120] / (1 / 320), rtol=1e-5)


def test_pixel_no_frame_covers_is_flagged():
    h, w = 6, 8
    g = np.tile(np.exp(np.linspace(-6.0, 1.0, 256)), (3, 1))
    frames = [np.full((h, w, 3), 90, np.uint8), np.full((h, w, 3), 160, np.uint8)]
    cov = [np.ones((h, w), bool), np.ones((h, w), bool)]
    for c in cov:
        c[2, 3] = False
    r = merge_debevec(frames, [1 / 100, 1 / 25], g, weighting="hat", coverage=cov)
    assert r.clipped[2, 3] == CLIPPED_LOW and np.count_nonzero(r.clipped) == 1
    assert np.all(np.isfinite(r.radiance)) and np.all(r.radiance > 0)


def test_coverage_bad_input():
    f = np.zeros((4, 5, 3), np.uint8)
    g = np.tile(np.linspace(0.01, 2.0, 256), (3, 1))
    with pytest.raises(ValueError, match="2 frames but 1 coverage masks"):
        merge_debevec([f, f], [1, 2], g, coverage=[np.ones((4, 5), bool)])
    with pytest.raises(ValueError, match=r"frame 1: coverage mask is \(5, 4\)"):
        merge_debevec([f, f], [1, 2], g, coverage=[np.ones((4, 5), bool), np.ones((5, 4), bool)])
    with pytest.raises(ValueError, match="measured code range must satisfy"):
        merge_debevec([f, f], [1, 2], g, measured=[[10, 5], [0, 255], [0, 255]])


@pytest.mark.parametrize("weighting", ["noise", "hat"])
def test_codes_outside_the_measured_range_count_as_clipped(sim_bracket, weighting):
    """Codes below the measured range get no weight, codes above it are cut off (and guard, as clipped
    codes do): the kernel equals the reference given that floor and cut-off, and pixels measured by no
    frame are flagged."""
    cam, br = sim_bracket(scene="window", curve="filmic", count=5, seed=4, **SIZE)
    inv = cam.truth.inverse_response
    noise = NoiseModel.from_electrons(5000.0, 4.0)
    measured = np.array([[40, 200], [30, 230], [50, 210]])
    full = merge_debevec(br.pixels, br.times_s, inv, weighting=weighting, noise=noise)
    got = merge_debevec(br.pixels, br.times_s, inv, weighting=weighting, noise=noise, measured=measured)
    assert np.all(got.cutoff <= measured[:, 1] + 1) and np.any(got.cutoff < full.cutoff)
    ref, flags = merge_reference(br.pixels, br.times_s, inv, weighting=weighting, white=got.white,
                                 cutoff=got.cutoff, noise=noise, floor=measured[:, 0])
    assert np.max(np.abs(got.radiance.astype(np.float64) - ref) / ref) <= 1e-5
    np.testing.assert_array_equal(got.clipped, flags)
    assert np.count_nonzero(got.clipped) > np.count_nonzero(full.clipped)
    # every pixel whose codes all lie outside the range in some channel is flagged
    z = np.stack(br.pixels)
    outside = np.all((z < measured[:, 0]) | (z > measured[:, 1]), axis=0).any(axis=2)
    assert outside.any() and np.all(got.clipped[outside] != 0)
