"""Flat-field (vignetting) calibration: ground truth from the simulated camera's cos⁴ optics.

Also the calibration store's schema v3 records (vignetting, absolute scale,
noise model): round trips, migration from v2, checksum failures.
"""

from __future__ import annotations

import logging
import sqlite3

import cv2
import numpy as np
import pytest

from calib.absolute import AbsoluteScale
from calib.store import MIGRATIONS, SCHEMA_VERSION, CalibrationStore, CameraKey, StoreError
from calib.vignetting import VignettingModel, calibrate_vignetting, correct_vignetting
from capture.cli import EXIT_OK, EXIT_USAGE, main
from capture.radiance_io import read_radiance
from capture.cameras.sim import SimCamera
from merge_cl.noise import NoiseModel

W, H = 240, 180
SIM = dict(scene="flat", vignette=0.3, vignette_cx=0.45, vignette_cy=0.55, width=W, height=H)


def _frames(n: int, seed: int, exposure: float, **opts) -> tuple[SimCamera, list[np.ndarray]]:
    cam = SimCamera(seed=seed, **{**SIM, **opts})
    cam.set_exposure(exposure)
    return cam, [cam.capture().pixels for _ in range(n)]


def _linear(cam: SimCamera, pixels: np.ndarray) -> np.ndarray:
    if pixels.dtype != np.uint8:
        return pixels.astype(np.float64)
    inv = cam.truth.inverse_response
    return np.stack([inv[c][pixels[..., c]] for c in range(3)], axis=-1)


def _block_flatness(img: np.ndarray, block: int = 10) -> float:
    """Largest |block mean / median − 1| over block×block cells (noise averaged out, vignetting kept)."""
    small = cv2.resize(img.mean(axis=2).astype(np.float32), (W // block, H // block), interpolation=cv2.INTER_AREA)
    return float(np.max(np.abs(small / np.median(small) - 1.0)))


@pytest.mark.parametrize("kind, n, opts", [("radial", 2, {"raw_bits": 12}), ("map", 6, {"raw_bits": 12}),
                                           ("auto", 6, {"curve": "filmic"})])
def test_correction_restores_flat_field_within_2_percent(kind, n, opts):
    cam, cal = _frames(n, seed=1, exposure=1 / 60, **opts)
    model = calibrate_vignetting([_linear(cam, p) for p in cal], kind=kind)
    assert model.kind == ("map" if kind == "auto" else kind)
    # An independent frame: another seed (noise stream) and another exposure.
    other, (frame,) = _frames(1, seed=7, exposure=1 / 30, **opts)
    lin = _linear(other, frame)
    assert _block_flatness(lin) > 0.2  # the uncorrected frame is far from flat
    assert _block_flatness(correct_vignetting(lin, model)) < 0.02
    # The model itself against the optics' true gain, everywhere.
    assert np.max(np.abs(model.gain().mean(axis=2) / cam.truth.vignetting() - 1.0)) < 0.01


def test_radial_fit_finds_the_optical_centre():
    cam, cal = _frames(2, seed=2, exposure=1 / 60, raw_bits=12)
    model = calibrate_vignetting([_linear(cam, p) for p in cal], kind="radial")
    assert abs(model.centre[0] - 0.45 * (W - 1)) < 2.0 and abs(model.centre[1] - 0.55 * (H - 1)) < 2.0
    assert model.residual < 0.01


def test_model_checks_sizes_and_frames():
    cam, cal = _frames(1, seed=3, exposure=1 / 60, raw_bits=12)
    model = calibrate_vignetting([_linear(cam, cal[0])], kind="radial")
    with pytest.raises(ValueError, match="240x180"):
        correct_vignetting(np.ones((10, 10, 3), np.float32), model)
    with pytest.raises(ValueError, match="frame 1"):
        calibrate_vignetting([np.ones((20, 20, 3)), np.ones((20, 21, 3))])
    with pytest.raises(ValueError, match="frame 0"):
        calibrate_vignetting([np.zeros((20, 20, 3))])


@pytest.mark.parametrize("kind", ["radial", "map"])
def test_record_round_trip(kind):
    cam, cal = _frames(4, seed=4, exposure=1 / 60, raw_bits=12)
    model = calibrate_vignetting([_linear(cam, p) for p in cal], kind=kind)
    params, data = model.to_record()
    back = VignettingModel.from_record(params, data)
    np.testing.assert_array_equal(back.gain(), model.gain())


def _cos4_flat(h: int = 120, w: int = 160, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A strong natural falloff V = cos⁴(atan(1.2 ρ)) (corner gain 0.17) and ρ of every pixel."""
    yy, xx = np.mgrid[0:h, 0:w]
    rho = np.hypot(xx - (w - 1) / 2, yy - (h - 1) / 2) / (0.5 * np.hypot(w - 1, h - 1))
    v = np.cos(np.arctan(1.2 * rho)) ** 4
    noise = 1 + 0.01 * np.random.default_rng(seed).standard_normal((h, w, 3))
    return (v[..., None] * noise).astype(np.float32), rho


@pytest.mark.parametrize("kind, n", [("radial", 1), ("map", 4)])
def test_fit_that_extrapolates_to_non_positive_gain_is_refused(kind, n):
    """Corners left out of the flat field (ρ < 0.85): the even polynomial reached V = −0.025 in the
    corners and the corrected field ran from −73 to 2830.  Now refused, naming ρ, instead of clamped."""
    frame, rho = _cos4_flat()
    with pytest.raises(ValueError, match=r"does not constrain the corners: the radial fit reaches gain "
                                         r"-?[\d.e-]+ <= 0 at rho=1\.000 \(the usable pixels reach rho=0\.8"):
        calibrate_vignetting([frame] * n, valid=rho < 0.85, kind=kind)
    # The whole frame usable: accepted, and the gain is positive everywhere.
    model = calibrate_vignetting([frame] * n, kind=kind)
    assert model.gain().min() > 0.1
    assert np.isfinite(correct_vignetting(frame, model)).all()


def test_models_with_non_positive_gain_in_the_frame_cannot_be_made():
    """__post_init__ checks the gain over the whole frame, not only the map's cells (a stored record
    with such a model is refused when read, so correct_vignetting never divides by ≤ 0)."""
    with pytest.raises(ValueError, match=r"radial gain reaches -?[\d.]+ <= 0 at rho=1\.000 inside the 100x60 frame"):
        VignettingModel("radial", 100, 60, (49.5, 29.5), (-0.5, -0.6, 0.0))
    ok = VignettingModel("radial", 100, 60, (49.5, 29.5), (-0.5, -0.4, 0.0))  # 0.1 in the corners
    assert ok.gain().min() == pytest.approx(0.1, abs=1e-6)
    grid = np.ones((3, 2, 2))
    grid[:, :, 1] = 0.05  # linear extrapolation beyond the right cell centres goes below 0
    with pytest.raises(ValueError, match=r"map gain extrapolates to -[\d.]+ <= 0 at pixel \(99, 0\)"):
        VignettingModel("map", 100, 60, (49.5, 29.5), (0.0, 0.0, 0.0), grid)
    grid[:, :, 1] = 0.8
    assert VignettingModel("map", 100, 60, (49.5, 29.5), (0.0, 0.0, 0.0), grid).gain().min() > 0
    params, data = ok.to_record()
    params["coeffs"] = [-0.5, -0.6, 0.0]
    with pytest.raises(ValueError, match="radial gain reaches"):
        VignettingModel.from_record(params, data)


# -- store (schema v3) ------------------------------------------------------

KEY = CameraKey("hdrcap", "SimCam", "SIM-0001")


def _model(seed: int = 5) -> VignettingModel:
    cam, cal = _frames(1, seed=seed, exposure=1 / 60, raw_bits=12)
    return calibrate_vignetting([_linear(cam, cal[0])], kind="radial")


def test_store_round_trips_all_three_records(tmp_path):
    model = _model()
    scale = AbsoluteScale(factor=123.5, reference_cd_m2=250.0, region=(1, 2, 3, 4), measured_relative=2.0243)
    noise = NoiseModel.from_electrons(20000.0, 3.0)
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        assert st.schema_version == SCHEMA_VERSION == 3
        vid = st.add_vignetting(KEY, model, {"lens": "50mm", "aperture": "4"})
        st.add_vignetting(KEY, _model(6), {"lens": "50mm", "aperture": "8"})
        sid = st.add_absolute_scale(KEY, scale, {"iso": "100"})
        st.add_noise_model(KEY, noise, {"iso": "100"})
    with CalibrationStore(tmp_path / "s.sqlite", readonly=True) as st:
        v = st.current_vignetting(KEY, {"lens": "50mm", "aperture": "4"})
        assert v.id == vid and v.settings == {"lens": "50mm", "aperture": "4"}
        np.testing.assert_array_equal(v.value.gain(), model.gain())
        assert st.current_vignetting(KEY).settings["aperture"] == "8"  # any settings: the newest
        assert st.current_vignetting(KEY, {"lens": "50mm"}) is None  # exact match only
        assert st.current_vignetting(CameraKey("other", "", "")) is None
        a = st.current_absolute_scale(KEY, {"iso": "100"})
        assert a.id == sid and a.value == scale
        assert NoiseModel(**st.current_noise_model(KEY).value) == noise
        assert st.list_curves() == []


def test_migration_from_v2_keeps_curves(tmp_path, sim_bracket):
    from calib.debevec import calibrate_debevec

    _, br = sim_bracket(count=3, width=160, height=120)
    curve = calibrate_debevec(br.pixels, br.times_s)
    path = tmp_path / "v2.sqlite"
    db = sqlite3.connect(path)
    for k in range(2):
        db.executescript(MIGRATIONS[k])
    db.execute("PRAGMA user_version=2")
    db.commit()
    db.close()
    with CalibrationStore(path) as st:  # writable open migrates v2 → v3 (curves untouched)
        cid = st.add_curve(KEY, curve)
    db = sqlite3.connect(path)
    db.execute("DROP TABLE models")  # back to a v2 file holding a curve
    db.execute("PRAGMA user_version=2")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="needs migrating"):
        CalibrationStore(path, readonly=True)
    with CalibrationStore(path) as st:
        assert st.schema_version == 3
        np.testing.assert_array_equal(st.get_curve(cid).curve.inverse, curve.inverse)
        st.add_noise_model(KEY, {"gain": 5e-5, "read": 1.5e-4})
        assert st.current_noise_model(KEY).value == {"gain": 5e-5, "read": 1.5e-4}


def test_checksum_failure_skips_and_refuses(tmp_path, caplog):
    path = tmp_path / "s.sqlite"
    with CalibrationStore(path) as st:
        old = st.add_vignetting(KEY, _model(5))
        new = st.add_vignetting(KEY, _model(6))
        sid = st.add_absolute_scale(KEY, AbsoluteScale(2.0, 10.0, (0, 0, 1, 1), 5.0))
    db = sqlite3.connect(path)
    db.execute("UPDATE models SET params = replace(params, '\"kind\":\"radial\"', '\"kind\":\"map\"') WHERE id=?", (new,))
    db.execute("UPDATE models SET params = replace(params, '\"factor\":2.0', '\"factor\":3.0') WHERE id=?", (sid,))
    db.commit()
    db.close()
    with caplog.at_level(logging.WARNING, logger="hdrcap.calib.store"), CalibrationStore(path) as st:
        assert st.current_vignetting(KEY).id == old  # the corrupt newer record is skipped
        assert st.current_absolute_scale(KEY) is None
        with pytest.raises(StoreError, match=f"record {new} .*checksum"):
            st.get_model(new)
    assert f"record {sid}" in caplog.text and "checksum" in caplog.text


def test_noise_model_rejects_bad_values(tmp_path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        with pytest.raises(ValueError, match="read"):
            st.add_noise_model(KEY, {"gain": 1e-4, "read": -1.0})
        with pytest.raises(ValueError, match="gain"):
            st.add_noise_model(KEY, {"read": 1.0})


# -- CLI --------------------------------------------------------------------


def _one_line_error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == EXIT_USAGE, err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def _write_pngs(folder, prefix, frames):
    paths = []
    for i, p in enumerate(frames):
        path = folder / f"{prefix}{i}.png"
        cv2.imwrite(str(path), cv2.cvtColor(p, cv2.COLOR_RGB2BGR))
        paths.append(str(path))
    return paths


def test_cli_calibrate_flat_then_merge_flat_field(tmp_path, capsys):
    from calib.curve import ResponseCurve, normalise_inverse

    store = str(tmp_path / "s.sqlite")
    uri = f"sim://?scene=flat&vignette=0.3&vignette_cx=0.45&width={W}&height={H}"
    cam = SimCamera.from_uri(uri.replace("sim://?", "sim://?seed=9&"))
    with CalibrationStore(store) as st:  # the true curve, so 8-bit frames linearise exactly
        st.add_curve(CameraKey.parse("rig"), ResponseCurve(normalise_inverse(cam.truth.inverse_response), "truth",
                                                           0.0, np.zeros((3, 256), bool)))
    assert main(["calibrate-flat", "--camera", uri, "--camera-id", "rig", "--lens", "50mm", "--aperture", "4",
                 "--count", "4", "--store", store]) == EXIT_OK
    assert "stored vignetting model" in capsys.readouterr().out
    # An independent bracket of the flat target (another seed).
    shots = []
    for t in (1 / 125, 1 / 30):
        cam.set_exposure(t)
        shots.append(cam.capture())
    paths = _write_pngs(tmp_path, "b", [s.pixels for s in shots])
    times = [repr(s.meta.exposure_s) for s in shots]
    base = ["merge", *paths, "--times", *times, "--no-align", "--camera-id", "rig", "--store", store]
    out = tmp_path / "flat.exr"
    assert main(base + ["--flat-field", "--lens", "50mm", "--aperture", "4", "-o", str(out)]) == EXIT_OK
    capsys.readouterr()
    rad, meta = read_radiance(out)
    assert "flat_field" in meta
    assert _block_flatness(rad) < 0.02
    plain = tmp_path / "plain.exr"
    assert main(base + ["-o", str(plain)]) == EXIT_OK
    assert _block_flatness(read_radiance(plain)[0]) > 0.2
    capsys.readouterr()
    # No model for that aperture / that camera: one line, exit 2, nothing written.
    bad = tmp_path / "bad.exr"
    err = _one_line_error(capsys, base + ["--flat-field", "--aperture", "8", "-o", str(bad)])
    assert "no vignetting model stored" in err and not bad.exists()
    err = _one_line_error(capsys, ["merge", *paths, "--times", *times, "--camera-id", "other", "--store", store,
                                   "--flat-field", "-o", str(bad)])
    assert "other" in err and not bad.exists()


def test_cli_calibrate_flat_errors(tmp_path, capsys):
    store = tmp_path / "s.sqlite"
    uri = f"sim://?scene=flat&vignette=0.3&width={W}&height={H}"
    assert "--camera URI or --from" in _one_line_error(capsys, ["calibrate-flat", "--store", str(store)])
    cam, frames = _frames(2, seed=1, exposure=1 / 60)
    paths = _write_pngs(tmp_path, "f", frames)
    assert "--camera-id" in _one_line_error(capsys, ["calibrate-flat", "--from", *paths, "--store", str(store)])
    err = _one_line_error(capsys, ["calibrate-flat", "--from", *paths, "--camera-id", "x", "--store", str(store)])
    assert "response curve" in err  # 8-bit frames and no curve stored
    err = _one_line_error(capsys, ["calibrate-flat", "--camera", uri, "--exposure", "1", "--count", "1",
                                   "--store", str(store)])
    assert "frame 0" in err and "clipped" in err  # 1 s clips the flat target
    assert not store.exists() or CalibrationStore(store).list_models("vignetting") == []
