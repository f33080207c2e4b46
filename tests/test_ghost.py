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
