import math
import re
from datetime import timezone

import cv2
import numpy as np
import pytest

from capture.bracket import nominal_shutter_speeds, true_time_for_nominal
from capture.camera import Camera, CameraError, CameraIdentity
from capture.cameras import open_camera
from capture.cameras.sim import CURVES, SCENES, SimCamera, inverse_response
from capture.cameras.sim.sensor import SensorModel, noise_rng
from protocols import assert_implements

SMALL = {"width": 160, "height": 120}


# -- identity, metadata, protocol ---------------------------------------------------------

def test_open_camera_sim_identity_and_protocol():
    with open_camera("sim://?scene=sky&seed=3&width=64&height=48") as cam:
        assert_implements(cam, Camera)
        assert cam.identity == CameraIdentity("hdrcap", "SimCam", "SIM-0003")
        assert cam.identity.slug() == "hdrcap_SimCam_SIM-0003"
        assert cam.uri.startswith("sim://")
        assert cam.supported_exposures_s() == nominal_shutter_speeds(1 / 8000, 30)
        assert cam.set_exposure(1 / 64) == 1 / 60
        assert cam.set_exposure(1e-9) == 1 / 8000
        with pytest.raises(CameraError):
            cam.set_exposure(0.0)
    with pytest.raises(CameraError, match="closed"):
        cam.capture()


def test_protocol_check_catches_what_isinstance_lets_through():
    """``isinstance`` against the runtime-checkable ``Camera`` passes a backend whose members only share the
    names; ``assert_implements`` refuses it."""
    class NamesOnly:
        uri = "fake://"
        identity = "make/model/serial"  # not a CameraIdentity

        def supported_exposures_s(self):
            return [1 / 60]

        def set_exposure(self):  # takes no time
            return 1 / 60

        def capture(self):
            return None

        def close(self):
            pass

    assert isinstance(NamesOnly(), Camera)
    with pytest.raises(AssertionError, match="identity"):
        assert_implements(NamesOnly(), Camera)
    NamesOnly.identity = CameraIdentity("m", "m", "s")
    with pytest.raises(AssertionError, match="set_exposure"):
        assert_implements(NamesOnly(), Camera)


def test_frame_metadata_records_nominal_and_true_time():
    cam = SimCamera(**SMALL)
    frames = []
    for t in (1 / 60, 1 / 125, 1 / 80):
        cam.set_exposure(t)
        frames.append(cam.capture())
    for seq, (f, t) in enumerate(zip(frames, (1 / 60, 1 / 125, 1 / 80))):
        m = f.meta
        assert m.sequence == seq
        assert m.nominal_exposure_s == t
        assert m.true_exposure_s == true_time_for_nominal(t) and m.exposure_s == m.true_exposure_s
        assert m.bit_depth == 8 and f.pixels.dtype == np.uint8 and f.pixels.shape == (120, 160, 3)
        assert m.captured_at.tzinfo is not None and m.captured_at.utcoffset() == timezone.utc.utcoffset(None)
        assert m.iso == 100.0 and m.camera == cam.identity
    assert frames[0].meta.true_exposure_s == 1 / 64 and frames[1].meta.true_exposure_s == 1 / 128


def test_raw_mode_pixels_and_metadata():
    cam = SimCamera(raw_bits=12, **SMALL)
    cam.set_exposure(1 / 60)
    f = cam.capture()
    assert f.pixels.dtype == np.uint16 and f.meta.bit_depth == 12
    assert f.pixels.max() <= 4095 and cam.truth.inverse_response is None


def test_slug_is_filesystem_safe():
    slug = CameraIdentity("../evil/x", "a b\\c", "..").slug()
    assert re.fullmatch(r"[A-Za-z0-9._-]+", slug)
    assert ".." not in slug and "/" not in slug and not slug.startswith(".")
    assert "evil" in slug
    empty = CameraIdentity("", "///", "...").slug()
    assert empty and re.fullmatch(r"[A-Za-z0-9._-]+", empty) and ".." not in empty


# -- URI errors ---------------------------------------------------------------------------

@pytest.mark.parametrize("uri,needle", [
    ("gphoto2://usb", "gphoto2"),
    ("", "empty"),
    ("sim://?bogus=1", "bogus"),
    ("sim://?seed=abc", "seed"),
    ("sim://?seed=-1", "seed"),
    ("sim://?curve=sepia", "sepia"),
    ("sim://?raw=10", "raw"),
    ("sim://?width=0", "width"),
    ("sim://?iso=0", "iso"),
    ("sim://?full_well=nan", "full_well"),
    ("sim://?mover=maybe", "mover"),
    ("sim://?seed=1&seed=2", "twice"),
    ("sim://?scene=nowhere", "nowhere"),
    ("sim://?scene=/nonexistent/x.exr", "x.exr"),
    ("sim://?scale=2", "scale"),
    ("sim://?shake=500&width=64&height=48", "shake"),
    ("sim://window?seed=1", "window"),
])
def test_bad_uri_raises_camera_error(uri, needle):
    with pytest.raises(CameraError) as info:
        open_camera(uri)
    msg = str(info.value)
    assert needle in msg and "\n" not in msg
    if uri:
        assert uri in msg


# -- determinism ----------------------------------------------------------------------------

def _shot(seed, seq_count=1, **kw):
    cam = SimCamera(seed=seed, **{**SMALL, **kw})
    cam.set_exposure(1 / 60)
    return [cam.capture().pixels for _ in range(seq_count)]


def test_determinism_per_seed():
    a, b, c = _shot(5, 2), _shot(5, 2), _shot(6, 2)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[0], a[1])  # noise differs per sequence


# -- scenes: contrast, sources, coverage ---------------------------------------------------

@pytest.mark.parametrize("scene", sorted(SCENES))
def test_scene_contrast_and_sources_clip_in_every_frame(scene):
    cam = SimCamera(scene=scene, seed=2, width=320, height=240)
    e = cam.truth.radiance(0)
    src = cam.truth.source_mask(0)
    assert e.shape == (240, 320, 3) and e.dtype == np.float64 and np.all(e > 0)
    assert src.any() and np.all(e[src] >= 1e6)
    rest = e[~src]
    assert rest.max() / rest.min() >= 1e5
    # the default bracket (true times 2^-12 .. 1 s) covers the scene
    assert rest.max() * 2.0**-12 < 1.0 and rest.min() * 1.0 > 0.005
    # texture everywhere: local variation in every radiance decade
    lum = np.log10(e.mean(axis=2))
    grad = np.hypot(*np.gradient(lum))
    for lo in range(-2, 4):
        sel = (lum >= lo) & (lum < lo + 1) & ~src
        if sel.sum() > 50:
            assert np.median(grad[sel]) > 0.005, (scene, lo)
    for t in (1 / 8000, 30):
        cam.set_exposure(t)
        f = cam.capture()
        assert np.all(f.pixels[src] == 255)
    raw = SimCamera(scene=scene, seed=2, raw_bits=14, width=320, height=240)
    raw.set_exposure(1 / 8000)
    assert np.all(raw.capture().pixels[src] == 2**14 - 1)


# -- radiometry -----------------------------------------------------------------------------

def test_raw_radiometry_matches_truth():
    cam = SimCamera(scene="window", seed=1, raw_bits=14, width=320, height=240)
    for t_nom in (1 / 250, 1 / 15):
        cam.set_exposure(t_nom)
        f = cam.capture()
        t = f.meta.true_exposure_s
        xprime = f.pixels.astype(np.float64) / (2**14 - 1)
        e = cam.truth.radiance(f)
        x = e * t
        sel = (x > 0.05) & (x < 0.8)
        assert sel.sum() > 5000
        ratio = (xprime / t)[sel] / e[sel]
        assert ratio.mean() == pytest.approx(1.0, abs=3e-3)
        # shot + read noise: var(X') = X/Q + (σ_r/Q)^2
        q = cam.sensor.clip_electrons
        resid = (xprime - x)[sel] / np.sqrt(x[sel] / q + (3.0 / q) ** 2)
        assert resid.std() == pytest.approx(1.0, abs=0.05)


def test_higher_iso_is_noisier_not_brighter():
    out = {}
    for iso in (100, 400):
        cam = SimCamera(scene="checker", raw_bits=14, iso=iso, **SMALL)
        cam.set_exposure(1 / 60)
        f = cam.capture()
        x = cam.truth.radiance(f) * f.meta.exposure_s
        sel = (x > 0.05) & (x < 0.8)
        xp = f.pixels[sel] / (2**14 - 1)
        out[iso] = (np.mean(xp / x[sel]), np.std(xp / x[sel] - 1))
    assert out[100][0] == pytest.approx(1, abs=5e-3) and out[400][0] == pytest.approx(1, abs=5e-3)
    assert 1.6 < out[400][1] / out[100][1] < 2.4


@pytest.mark.parametrize("curve", sorted(CURVES))
def test_8bit_inverse_response_recovers_radiance(sim_bracket, curve):
    cam, bracket = sim_bracket(scene="window", seed=0, curve=curve)
    g = cam.truth.inverse_response
    assert g.shape == (3, 256)
    errors = []
    for f in bracket.frames:
        z = f.pixels.astype(np.intp)
        est = np.stack([g[c][z[..., c]] for c in range(3)], axis=-1) / f.meta.true_exposure_s
        sel = (z >= 10) & (z <= 245)
        signed = np.log2(est[sel] / cam.truth.radiance(f)[sel])
        # no per-frame bias: using the nominal 1/60 instead of the true 1/64 s would give 0.09 stop
        assert abs(np.median(signed)) < 0.03, f.meta.nominal_exposure_s
        errors.append(np.abs(signed))
    err = np.concatenate(errors)
    assert err.size > 100000
    assert np.median(err) < 0.05


@pytest.mark.parametrize("curve", sorted(CURVES))
def test_response_curves_monotone_and_inverse_consistent(curve):
    rc = CURVES[curve]
    x = np.linspace(0, 1, 20001)[:, None].repeat(3, axis=1)
    y = rc.forward(x)
    np.testing.assert_array_equal(y[0], 0.0)
    np.testing.assert_allclose(y[-1], 1.0, atol=1e-12)
    assert np.all(np.diff(y, axis=0) > 0)
    g = inverse_response(curve)
    assert np.all(np.diff(g, axis=1) > 0) and np.all(g > 0) and np.all(g[:, 255] == 1.0)
    back = rc.forward(g[:, 1:].T.copy())
    np.testing.assert_allclose(back, (np.arange(1, 256) / 255.0)[:, None].repeat(3, 1), atol=1e-12)


def test_reference_curve_values():
    srgb = CURVES["srgb"].forward(np.array([[0.5] * 3, [0.0031308] * 3, [0.001] * 3]))
    np.testing.assert_allclose(srgb[:, 0], [1.055 * 0.5 ** (1 / 2.4) - 0.055, 0.04044994, 0.01292], rtol=1e-6)
    np.testing.assert_allclose(CURVES["gamma"].forward(np.full((1, 3), 0.5)), 0.5 ** (1 / 2.2))
    pc = CURVES["perchannel"].forward(np.full((1, 3), 0.2))[0]
    assert len(set(np.round(pc, 6))) == 3
    film = CURVES["filmic"].forward(np.array([[0.01] * 3, [0.5] * 3, [0.9] * 3]))[:, 0]
    slope_mid = (CURVES["filmic"].forward(np.full((1, 3), 0.51)) - CURVES["filmic"].forward(np.full((1, 3), 0.49)))[0, 0] / 0.02
    slope_top = (1 - film[2]) / 0.1
    assert slope_top < slope_mid  # shoulder compresses highlights
    assert film[0] < 0.01 ** (1 / 2.2)  # toe below a plain gamma curve


# -- shake and mover ------------------------------------------------------------------------

def test_shake_translates_scene_content(sim_bracket):
    cam, bracket = sim_bracket(scene="window", seed=4, shake=12)
    shifts = [cam.truth.shift(f) for f in bracket.frames]
    assert all(-12 <= sx <= 12 and -12 <= sy <= 12 for sx, sy in shifts)
    assert len(set(shifts)) > 1
    ref = bracket.frames[3]
    e_ref = cam.truth.radiance(ref).astype(np.float32)
    m = 25  # |dx|, |dy| <= 2·shake: np.roll wraps that much
    for f in bracket.frames:
        dx, dy = cam.truth.expected_offset(f, ref)
        assert (dx, dy) == (cam.truth.shift(ref)[0] - cam.truth.shift(f)[0], cam.truth.shift(ref)[1] - cam.truth.shift(f)[1])
        e_k = cam.truth.radiance(f).astype(np.float32)
        rolled = np.roll(e_ref, (-dy, -dx), axis=(0, 1))
        np.testing.assert_array_equal(e_k[m:-m, m:-m], rolled[m:-m, m:-m])
        warped = cv2.warpAffine(e_k, np.float32([[1, 0, dx], [0, 1, dy]]), (e_k.shape[1], e_k.shape[0]))
        np.testing.assert_array_equal(warped[m:-m, m:-m], e_ref[m:-m, m:-m])
        if (dx, dy) != (0, 0):
            assert not np.array_equal(e_k[m:-m, m:-m], e_ref[m:-m, m:-m])
    steady = SimCamera(**SMALL)
    assert {steady.truth.shift(k) for k in range(5)} == {(0, 0)}


def test_mover_mask_moves_and_only_mover_differs():
    cam = SimCamera(scene="sky", seed=1, mover=True, **SMALL)
    still = SimCamera(scene="sky", seed=1, **SMALL)
    centroids = []
    for k in range(4):
        mask = cam.truth.mover_mask(k)
        assert mask.sum() > 0.5 * math.pi * 12**2
        assert not still.truth.mover_mask(k).any()
        e, e0 = cam.truth.radiance(k), still.truth.radiance(k)
        np.testing.assert_array_equal(e[~mask], e0[~mask])
        assert np.all((e[mask] > 0.3) & (e[mask] < 100))  # mid-range, never a source
        assert np.mean(e[mask] != e0[mask]) > 0.9
        centroids.append(np.argwhere(mask).mean(axis=0))
    steps = np.diff(np.array(centroids)[:, 1])
    np.testing.assert_allclose(steps, 160 / 12, atol=1.0)
    cam.set_exposure(1 / 60)
    f = cam.capture()
    assert np.array_equal(cam.truth.mover_mask(f), cam.truth.mover_mask(0))


# -- file scenes ----------------------------------------------------------------------------

def _radiance_map(h=40, w=60):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.exp(xx / 8.0) * (1.0 + 0.5 * np.sin(yy))
    return np.stack([base * 4.0, base * 2.0, base], axis=-1).astype(np.float32)


def test_exr_scene_loads_scaled_rgb(tmp_path):
    import OpenEXR

    img = _radiance_map()
    path = tmp_path / "scene.exr"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": img}) as f:
        f.write(str(path))
    cam = open_camera(f"sim://?scene={path}&scale=2")
    assert (cam.width, cam.height) == (60, 40)
    np.testing.assert_allclose(cam.truth.radiance(0), 2.0 * img, rtol=1e-6)
    shaken = SimCamera(scene=str(path), shake=5, seed=9)
    for k in range(3):
        e = shaken.truth.radiance(k)
        assert np.all(np.isfinite(e)) and np.all(e > 0)
    cam.set_exposure(1 / 60)
    assert cam.capture().pixels.shape == (40, 60, 3)


def test_hdr_scene_is_converted_to_rgb(tmp_path):
    img = _radiance_map()
    path = tmp_path / "scene.hdr"
    assert cv2.imwrite(str(path), img[..., ::-1].copy())
    cam = SimCamera(scene=str(path), width=30, height=20)
    e = cam.truth.radiance(0)
    assert e.shape == (20, 30, 3)
    ratios = e[..., 0] / e[..., 2]
    np.testing.assert_allclose(np.median(ratios), 4.0, rtol=0.03)


@pytest.mark.parametrize("layout", ["rgba_packed", "rgba_separate", "mixed_types", "y_only"])
def test_exr_scene_layouts_read_as_radiance_io_reads_them(tmp_path, layout):
    """RGBA (alpha ignored), R/G/B of different pixel types and Y-only (grey) EXR scenes load."""
    import OpenEXR

    from capture.radiance_io import read_radiance
    from capture.cameras.sim.scenes import load_radiance_map

    img = _radiance_map()
    planes = [np.ascontiguousarray(img[..., i]) for i in range(3)]
    alpha = np.full(img.shape[:2], 0.5, np.float32)
    channels = {
        "rgba_packed": {"RGBA": np.dstack([img, alpha])},
        "rgba_separate": {"R": planes[0], "G": planes[1], "B": planes[2], "A": alpha},
        "mixed_types": {"R": planes[0].astype(np.float16), "G": planes[1], "B": planes[2].astype(np.float16)},
        "y_only": {"Y": planes[1]},
    }[layout]
    path = tmp_path / f"{layout}.exr"
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels) as f:
        f.write(str(path))
    loaded = load_radiance_map(path)
    np.testing.assert_array_equal(loaded, read_radiance(path)[0])
    want = np.repeat(img[..., 1:2], 3, axis=2) if layout == "y_only" else img
    np.testing.assert_allclose(loaded, want, rtol=1e-3)
    cam = SimCamera(scene=str(path))
    assert (cam.width, cam.height) == (60, 40)
    np.testing.assert_allclose(cam.truth.radiance(0), want, rtol=1e-3)


def test_hdr_scene_exposure_header_is_applied(tmp_path):
    img = _radiance_map()
    plain = tmp_path / "plain.hdr"
    assert cv2.imwrite(str(plain), img[..., ::-1].copy())
    magic, rest = plain.read_bytes().split(b"\n", 1)
    exposed = tmp_path / "exposed.hdr"
    exposed.write_bytes(magic + b"\nEXPOSURE=4\n" + rest)
    from capture.cameras.sim.scenes import load_radiance_map

    np.testing.assert_allclose(load_radiance_map(exposed), load_radiance_map(plain) / 4, rtol=1e-6)


def test_luminance_chroma_exr_scene_is_a_camera_error_naming_the_file(tmp_path):
    import OpenEXR

    ones = np.ones((8, 8), np.float16)
    path = tmp_path / "ryby.exr"
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {"Y": ones, "RY": ones * 0.1, "BY": ones * -0.1}) as f:
        f.write(str(path))
    with pytest.raises(CameraError, match=r"ryby\.exr.*luminance/chroma") as info:
        SimCamera(scene=str(path))
    assert "\n" not in str(info.value)


# -- sensor ---------------------------------------------------------------------------------

def test_sensor_low_light_is_poisson_and_clips():
    s = SensorModel(full_well=20000, read_noise=0.0)
    x = np.full((400, 400), 2.0 / 20000, dtype=np.float32)  # mean 2 electrons
    e = s.expose(x, noise_rng(0, 0)) * s.clip_electrons
    np.testing.assert_allclose(e, np.rint(e), atol=1e-2)  # integer electron counts
    assert e.mean() == pytest.approx(2.0, abs=0.03) and e.var() == pytest.approx(2.0, abs=0.06)
    assert np.mean(e == 0) == pytest.approx(math.exp(-2.0), abs=0.01)
    hot = s.expose(np.full((10, 10), 50.0, dtype=np.float32), noise_rng(0, 1))
    assert np.all(hot == 1.0)
