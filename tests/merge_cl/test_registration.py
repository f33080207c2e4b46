"""Refinement of MTB offsets into sub-pixel / rotation warps (merge_cl.registration) on known warps."""

from __future__ import annotations

import numpy as np
import pytest
import cv2

from capture.pipeline import align_frames
from capture.cameras.sim import inverse_response
from merge_cl.merge import merge_debevec
from merge_cl.registration import refine_registration, warp_frames
from metrics import log2_errors_after_scale, rms

SIZE = {"width": 480, "height": 360}


def _euclidean(theta_deg: float, tx: float, ty: float, w: int, h: int) -> np.ndarray:
    """3×3 rotation about the image centre plus a translation (maps reference → warped frame pixels)."""
    m = np.eye(3)
    m[:2] = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), theta_deg, 1.0)
    m[0, 2] += tx
    m[1, 2] += ty
    return m


def _warped_bracket(sim_bracket, scene="window"):
    """A tripod bracket whose non-reference frames are rotated and shifted by known sub-pixel amounts."""
    cam, br = sim_bracket(scene=scene, curve="filmic", count=5, **SIZE)
    ref = int(np.argsort(br.times_s)[2])
    h, w = br.pixels[0].shape[:2]
    rng = np.random.default_rng(7)
    truths, frames = [], []
    for k, f in enumerate(br.pixels):
        if k == ref:
            truths.append(np.eye(3))
            frames.append(f)
            continue
        m = _euclidean(rng.uniform(-0.6, 0.6), rng.uniform(-3.5, 3.5), rng.uniform(-3.5, 3.5), w, h)
        truths.append(m)
        frames.append(cv2.warpAffine(f, m[:2], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
    return cam, br, ref, frames, truths


def _corner_error(a: np.ndarray, b: np.ndarray, w: int, h: int) -> float:
    pts = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    pa, pb = a @ pts, b @ pts
    return float(np.max(np.hypot(*(pa[:2] / pa[2] - pb[:2] / pb[2]))))


# homography (8 parameters) on the textured scene: on the window scene its corners are 1.4 px off
@pytest.mark.parametrize("model, scene", [("euclidean", "window"), ("euclidean", "checker"), ("homography", "checker")])
def test_recovers_known_rotation_and_subpixel_shift(sim_bracket, model, scene):
    cam, br, ref, frames, truths = _warped_bracket(sim_bracket, scene)
    h, w = frames[0].shape[:2]
    _, offsets, ref_found = align_frames(frames, br.times_s, reference=ref)
    reg = refine_registration(frames, br.times_s, cam.truth.inverse_response, offsets, ref, model)
    assert all(reg.refined)
    errors = [_corner_error(m, t, w, h) for m, t in zip(reg.warps, truths)]
    # the MTB offsets alone are off by up to several pixels at the corners (the rotation)
    mtb = [_corner_error(np.array([[1, 0, -dx], [0, 1, -dy], [0, 0, 1]], float), t, w, h)
           for (dx, dy), t in zip(offsets, truths)]
    print(f"[registration {model} {scene}] corner error px: refined {max(errors):.3f}, MTB only {max(mtb):.2f}")
    # measured: euclidean 0.18 (window) / 0.07 (checker) px; homography 0.42 px (8 free parameters for
    # a warp that has 3: its corners, the least constrained points, wander most)
    assert max(errors) < (0.25 if model == "euclidean" else 0.5) and max(mtb) > 1.5


def test_refined_merge_is_closer_to_the_truth(sim_bracket):
    cam, br, ref, frames, _ = _warped_bracket(sim_bracket)
    inv = cam.truth.inverse_response
    _, offsets, _ = align_frames(frames, br.times_s, reference=ref)
    reg = refine_registration(frames, br.times_s, inv, offsets, ref, "euclidean")
    refined = merge_debevec(warp_frames(frames, reg), br.times_s, inv).radiance
    mtb_only = merge_debevec(frames, br.times_s, inv, offsets).radiance
    truth = cam.truth.radiance(br.frames[ref])
    b = 16  # away from the borders the warps leave uncovered
    core = (slice(b, -b), slice(b, -b))
    x = truth[core] * br.times_s[ref]
    seen = np.repeat(((x > 1e-3) & (x < 0.8)).all(axis=2)[..., None], 3, axis=2)
    e_ref = rms(log2_errors_after_scale(refined[core], truth[core], seen))
    e_mtb = rms(log2_errors_after_scale(mtb_only[core], truth[core], seen))
    print(f"[registration] radiance error refined {e_ref:.4f}, MTB only {e_mtb:.4f} stops RMS")
    assert e_ref < 0.6 * e_mtb


def test_unusable_frame_keeps_its_integer_offset(sim_bracket):
    cam, br = sim_bracket(curve="filmic", count=3, **SIZE)
    frames = list(br.pixels)
    frames[0] = np.full_like(frames[0], 255)  # clipped everywhere: nothing to fit
    reg = refine_registration(frames, br.times_s, cam.truth.inverse_response, [(3, -2), (0, 0), (0, 0)], 1)
    assert reg.refined == (False, True, True) and np.isnan(reg.correlation[0])
    np.testing.assert_array_equal(reg.warps[0], [[1, 0, -3], [0, 1, 2], [0, 0, 1]])


def test_warp_frames_leaves_no_interpolated_border_or_clipping():
    f = np.full((40, 50, 3), 100, np.uint8)
    f[10:20, 10:20, 1] = 255  # a clipped green block
    frames = [f, f.copy()]
    from merge_cl.registration import Registration

    half = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    out = warp_frames(frames, Registration("translation", 0, (np.eye(3), half), (1.0, 0.9), (True, True)))
    assert out[0] is frames[0]
    g = out[1]
    assert (g[:, -1] == 0).all() and (g[:, :-1] > 0).all()  # the column that reached outside: code 0
    assert (g[10:20, 9:20, 1] == 255).all() and (g[10:20, 9:20, 0] == 100).all()  # only the clipped channel
    assert (g[25:, :-1] == 100).all()


def test_bad_input():
    f = [np.zeros((20, 20, 3), np.uint8)] * 2
    g = np.tile(np.linspace(0.01, 2, 256), (3, 1))
    with pytest.raises(ValueError, match="model"):
        refine_registration(f, [1, 2], g, None, 0, "rigid")
    with pytest.raises(ValueError, match="reference"):
        refine_registration(f, [1, 2], g, None, 2)
    with pytest.raises(ValueError, match="8-bit"):
        refine_registration([np.zeros((20, 20, 3), np.uint16)] * 2, [1, 2], g, None, 0)


def test_cli_registration_errors(tmp_path, capsys):
    from capture.cli import main

    f = np.zeros((24, 32, 3), np.uint8)
    f[:, 16:] = 200
    paths = []
    for k, img in enumerate((f, f // 2)):
        p = tmp_path / f"f{k}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    base = ["merge", *paths, "--times", "1/30", "1/60", "-o", str(tmp_path / "o.exr")]
    assert main([*base, "--registration", "euclidean", "--no-align"]) == 2
    assert "--registration euclidean refines the alignment: drop --no-align" in capsys.readouterr().err
    p16 = []
    for k, img in enumerate((f, f // 2)):
        p = tmp_path / f"g{k}.png"
        cv2.imwrite(str(p), img.astype(np.uint16) * 257)
        p16.append(str(p))
    # linear frames keep their integer MTB offsets, with a warning: the daemon's behaviour too (docs/design.md)
    assert main(["merge", *p16, "--times", "1/30", "1/60", "-o", str(tmp_path / "o.exr"),
                 "--registration", "euclidean"]) == 0
    assert "warning: registration 'euclidean' needs 8-bit frames" in capsys.readouterr().out
    from capture.radiance_io import read_radiance

    assert "registration" not in read_radiance(tmp_path / "o.exr")[1]
