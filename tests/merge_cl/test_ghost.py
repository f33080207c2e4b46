"""Ghost removal against the simulated camera's moving disc (``mover=1``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from merge_cl.merge import merge_debevec
from metrics import log2_errors_after_scale, rms, seen_mask

OPTS = {"curve": "filmic", "count": 7, "ev_step": 2.0, "scene": "window", "seed": 3}


@pytest.fixture(scope="module")
def moving(sim_bracket):
    cam, br = sim_bracket(mover=True, **OPTS)
    inv = cam.truth.inverse_response
    path = np.zeros(br.pixels[0].shape[:2], bool)
    for f in br.frames:
        path |= cam.truth.mover_mask(f)
    plain = merge_debevec(br.pixels, br.times_s, inv)
    clean = merge_debevec(br.pixels, br.times_s, inv, deghost=True)
    return cam, br, inv, path, plain, clean


def _closest_single_frame(rad, frames, times, inv, cutoff):
    """Per pixel: min over frames (usable there) of the max-channel |log2(rad / E_k)|."""
    best = np.full(rad.shape[:2], np.inf)
    for k, z in enumerate(frames):
        e = np.stack([inv[c][z[..., c]] for c in range(3)], -1) / times[k]
        ok = np.all((z > 0) & (z < cutoff[None, None, :]), axis=2)
        d = np.abs(np.log2(rad / e)).max(axis=2)
        best = np.where(ok, np.minimum(best, d), best)
    return best


def test_inside_the_path_the_output_is_one_frames_radiance(moving):
    cam, br, inv, path, plain, clean = moving
    assert clean.ghost is not None and plain.ghost is None
    assert np.count_nonzero(clean.ghost & path) >= 0.75 * np.count_nonzero(path)
    d_clean = _closest_single_frame(clean.radiance, br.pixels, br.times_s, inv, clean.cutoff)
    d_plain = _closest_single_frame(plain.radiance, br.pixels, br.times_s, inv, plain.cutoff)
    inside = path & clean.ghost
    assert np.mean(d_clean[inside] < 0.01) >= 0.9
    assert np.mean(d_clean[path] < 0.05) >= 0.9
    assert np.mean(d_plain[path] < 0.05) < 0.7  # the plain merge mixes the disc with the background


def test_outside_the_path_the_truth_is_matched_as_before(moving, sim_bracket):
    cam, br, inv, path, plain, clean = moving
    cam_s, br_s = sim_bracket(mover=False, **OPTS)
    truth = cam_s.truth.radiance(br_s.frames[0])  # same scene without the disc
    far = cv2.dilate(path.astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool)
    m = seen_mask(truth, br.times_s, inv) & ~far[..., None]
    static = merge_debevec(br_s.pixels, br_s.times_s, inv).radiance
    e_static = rms(log2_errors_after_scale(static, truth, m))
    e_clean = rms(log2_errors_after_scale(clean.radiance, truth, m))
    assert e_clean <= 1.02 * e_static
    assert e_clean <= 0.03


def test_static_bracket_has_almost_no_ghosts(sim_bracket):
    cam, br = sim_bracket(mover=False, **OPTS)
    r = merge_debevec(br.pixels, br.times_s, cam.truth.inverse_response, deghost=True)
    assert np.count_nonzero(r.ghost) <= 0.005 * r.ghost.size


def test_ghost_statistic_is_about_one_on_static_pixels(sim_bracket):
    """The χ² uses the noise model: on a static scene its median is of order 1 (not 0, not 100)."""
    from merge_cl.ghost import ghost_statistic

    cam, br = sim_bracket(mover=False, **OPTS)
    r = merge_debevec(br.pixels, br.times_s, cam.truth.inverse_response)
    stat = ghost_statistic(br.pixels, br.times_s, cam.truth.inverse_response, np.zeros((7, 2), np.int64),
                           r.white, r.cutoff, [r.noise] * 7, floor=0.0)
    med = float(np.median(stat[stat > 0]))
    assert 0.3 < med < 3.0, med


def test_cli_deghost_writes_the_ghost_count(moving, tmp_path, capsys):
    from capture.cli import main
    from capture.radiance_io import read_radiance

    cam, br, inv, path, plain, clean = moving
    paths = []
    for i, f in enumerate(br.frames):
        p = tmp_path / f"f{i}.png"
        assert cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    out = tmp_path / "m.exr"
    times = [repr(float(t)) for t in br.times_s]
    assert main(["merge", *paths, "--times", *times, "--no-align", "--deghost", "-o", str(out)]) == 0
    _, meta = read_radiance(out)
    assert int(meta["ghost_pixels"]) >= 0.5 * np.count_nonzero(path)
    assert "ghost removal" in capsys.readouterr().out


def _beyond_the_model(frames, inv, sigma, seed):
    """Each reading's exposure times exp(N(0, sigma)), back through the true curve: the excess
    disagreement of real frames (JPEG artefacts, film grain, a curve a few per cent off) that no
    fitted sensor model carries. Clipped codes stay clipped."""
    rng = np.random.default_rng(seed)
    out = []
    for f in frames:
        g = np.stack([inv[c][f[..., c]] for c in range(3)], -1) * np.exp(rng.normal(0.0, sigma, f.shape))
        z = np.stack([np.searchsorted(inv[c], g[..., c]) for c in range(3)], -1).clip(0, 255)
        out.append(np.where((f == 0) | (f == 255), f, z).astype(np.uint8))
    return out


def test_static_frames_that_disagree_beyond_the_noise_model_are_not_ghosts(sim_bracket):
    """On ../shared/data the static pixels' statistic has a median of 6–15, not ~1, and 13–54 % of the
    pixels were filled from single frames. Here the same state on the simulated camera: the threshold
    follows the data's own scale, and the mask stays (nearly) empty."""
    from merge_cl.ghost import ghost_statistic, variance_scale

    cam, br = sim_bracket(mover=False, **OPTS)
    inv = cam.truth.inverse_response
    model = merge_debevec(br.pixels, br.times_s, inv).noise  # fitted to the clean frames
    frames = _beyond_the_model(br.pixels, inv, 0.2, seed=1)
    r = merge_debevec(frames, br.times_s, inv, noise=model, deghost=True)
    stat = ghost_statistic(frames, br.times_s, inv, np.zeros((7, 2), np.int64), r.white, r.cutoff, [model] * 7)
    assert np.mean(stat > 16.0) > 0.5  # precondition: unscaled, most pixels pass the threshold (59 % were filled)
    assert variance_scale(stat) > 8.0
    assert np.count_nonzero(r.ghost) <= 0.005 * r.ghost.size


def test_the_mover_is_still_found_in_frames_that_disagree_beyond_the_model(moving):
    cam, br, inv, path, plain, clean = moving
    frames = _beyond_the_model(br.pixels, inv, 0.1, seed=2)
    r = merge_debevec(frames, br.times_s, inv, noise=clean.noise, deghost=True)
    assert np.count_nonzero(r.ghost & path) >= 0.6 * np.count_nonzero(path)  # 0.81 without the extra noise
    assert np.count_nonzero(r.ghost & ~path) <= 0.01 * r.ghost.size


def test_variance_scale_is_one_when_the_model_holds_and_ignores_pixels_without_a_statistic():
    from merge_cl.ghost import STATIC_QUARTILE, variance_scale

    rng = np.random.default_rng(0)
    stat = (rng.chisquare(4, (200, 300)) / 4).astype(np.float32)  # a reduced chi-square, quartile ~0.48
    assert variance_scale(stat) == 1.0
    stat[:, :200] = -1.0  # two thirds of the pixels without two usable frames
    assert variance_scale(stat) == 1.0
    assert variance_scale(np.full((4, 4), -1.0, np.float32)) == 1.0
    scaled = np.where(stat >= 0, stat * 20.0, -1.0)
    want = 20.0 * np.quantile(stat[stat >= 0], 0.25) / STATIC_QUARTILE
    assert variance_scale(scaled) == pytest.approx(want, rel=1e-5)
    scaled[:120, 200:] = 1e4  # a moving object on 60 % of the pixels that have a statistic
    assert variance_scale(scaled) < 2.5 * want  # the 62nd percentile of the static ones, not the object


def test_a_mover_over_most_of_the_frame_is_still_found(sim_bracket):
    """An object close to the camera covering 60 % of the frame in one exposure (a person walking past):
    with the median as the scale it set the threshold above itself (2 % of it found)."""
    cam, br = sim_bracket(mover=False, **OPTS)
    inv = cam.truth.inverse_response
    frames = [np.array(p) for p in br.pixels]
    h, w = frames[0].shape[:2]
    frames[3][:, : int(0.6 * w)] = 128
    r = merge_debevec(frames, br.times_s, inv, deghost=True)
    obj = np.zeros((h, w), bool)
    obj[:, : int(0.6 * w)] = True
    assert np.count_nonzero(r.ghost & obj) >= 0.9 * obj.sum()
    assert np.count_nonzero(r.ghost & ~obj) <= 0.02 * r.ghost.size


def test_a_noise_free_bracket_keeps_its_exact_agreement_as_a_statistic():
    """Rendered frames agree exactly on static pixels (statistic 0): that is a statistic, not a missing one,
    so an object on a quarter of the frame is found (the scale came from the object alone: 0 % found)."""
    rng = np.random.default_rng(0)
    times = np.array([1, 2, 4, 8]) / 64.0
    base = rng.integers(2, 30, (120, 160, 3))
    frames = [np.clip(base * 2**k, 0, 255).astype(np.uint8) for k in range(4)]
    frames[2][:, :40] = 200
    inv = np.tile(np.maximum(np.arange(256.0), 0.5) / 128.0, (3, 1))
    r = merge_debevec(frames, times, inv, deghost=True)
    assert r.ghost[:, :40].mean() >= 0.9 and r.ghost[:, 48:].mean() <= 0.01
