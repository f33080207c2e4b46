"""Absolute calibration: the simulated camera's true luminance (CD_M2_PER_UNIT cd/m² per unit) is the ground truth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import OpenEXR
import pytest

from calib.absolute import (
    REC709_CHROMATICITIES,
    calibrate_absolute,
    grey_card_luminance,
    luminance,
    parse_region,
    to_luminance_units,
)
from calib.curve import ResponseCurve, normalise_inverse, save_curve
from capture.cli import EXIT_OK, EXIT_USAGE, main
from capture.pipeline import process_bracket
from capture.radiance_io import read_radiance
from capture.cameras.sim import CD_M2_PER_UNIT

W, H = 240, 180
COLS, ROWS = 8, 6  # the checker scene's patch grid


def _patches() -> list[tuple[int, int, int, int]]:
    pw, ph = W / COLS, H / ROWS
    return [(int(j * pw + 6), int(i * ph + 6), int(pw - 12), int(ph - 12)) for i in range(ROWS) for j in range(COLS)]


def _mean(img: np.ndarray, r) -> float:
    x, y, w, h = r
    return float(img[y:y + h, x:x + w].mean())


@pytest.fixture(scope="module")
def checker(sim_bracket):
    cam, br = sim_bracket(count=5, scene="checker", curve="filmic", width=W, height=H)
    truth = cam.truth.luminance(br.frames[0])
    # Patches the 5-frame bracket exposes well (the brightest clip in its shortest frame).
    usable = [r for r in _patches() if 5.0 < _mean(truth, r) < 5.0e4]
    return cam, br, truth, sorted(usable, key=lambda r: _mean(truth, r))


def test_luminance_weights_and_grey_card():
    assert luminance(np.ones(3)) == pytest.approx(1.0)
    np.testing.assert_allclose(luminance(np.eye(3)), [0.2126, 0.7152, 0.0722])
    assert grey_card_luminance(0.18, 1000.0) == pytest.approx(180.0 / math.pi)
    with pytest.raises(ValueError, match="reflectance"):
        grey_card_luminance(1.5, 100.0)
    assert parse_region("1, 2,3,4") == (1, 2, 3, 4)
    for bad in ("1,2,3", "a,b,c,d", "0,0,0,5", "-1,0,2,2"):
        with pytest.raises(ValueError, match="region"):
            parse_region(bad)


@pytest.mark.slow
def test_calibrated_map_matches_true_luminance_within_1_percent(checker):
    cam, br, truth, patches = checker
    res = process_bracket(br.pixels, br.times_s, inverse_response=cam.truth.inverse_response, align=False,
                          preview=False)
    ref = patches[len(patches) // 2]
    scale = calibrate_absolute(res.radiance, ref, _mean(truth, ref))
    y = luminance(to_luminance_units(res.radiance, scale))
    ratios = np.array([_mean(y, r) / _mean(truth, r) for r in patches])
    assert len(patches) >= 30  # four decades of luminance are checked
    assert np.max(np.abs(ratios - 1.0)) < 0.01
    # The sim's true inverse gives the merge full wells/s, so the factor is the sim's own photometric scale.
    assert scale.factor == pytest.approx(CD_M2_PER_UNIT, rel=0.01)


def test_region_must_lie_inside_and_be_positive():
    rad = np.ones((10, 12, 3), np.float32)
    with pytest.raises(ValueError, match="not inside the 12x10 map"):
        calibrate_absolute(rad, (8, 0, 5, 5), 100.0)
    with pytest.raises(ValueError, match="not positive"):
        calibrate_absolute(np.zeros_like(rad), (0, 0, 5, 5), 100.0)
    with pytest.raises(ValueError, match="reference luminance"):
        calibrate_absolute(rad, (0, 0, 5, 5), -3.0)


def _error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    assert code == EXIT_USAGE, err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_cli_absolute_round_trip(tmp_path, capsys, checker):
    cam, br, truth, patches = checker
    paths = []
    for i, f in enumerate(br.frames):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    curve = tmp_path / "true.csv"
    save_curve(ResponseCurve(normalise_inverse(cam.truth.inverse_response), "truth", 0.0, np.zeros((3, 256), bool)),
               curve)
    store = str(tmp_path / "s.sqlite")
    times = [repr(float(t)) for t in br.times_s]
    merge = ["merge", *paths, "--times", *times, "--no-align", "--curve", str(curve), "--store", store]
    rel = tmp_path / "rel.exr"
    assert main(merge + ["--float32", "-o", str(rel)]) == EXIT_OK
    ref = patches[len(patches) // 2]
    region = ",".join(map(str, ref))
    meter = _mean(truth, ref)
    # Before any calibration --units cd/m2 is refused, nothing written.
    out = tmp_path / "abs.exr"
    err = _error(capsys, merge + ["--units", "cd/m2", "--camera-id", "rig", "-o", str(out)])
    assert "no absolute scale" in err or "does not exist" in err
    assert not out.exists()
    assert main(["calibrate-absolute", "--from", str(rel), "--region", region, "--luminance", repr(meter),
                 "--camera-id", "rig", "--iso", "100", "--store", store]) == EXIT_OK
    assert "stored absolute scale" in capsys.readouterr().out
    assert main(merge + ["--units", "cd/m2", "--camera-id", "rig", "--iso", "100", "--float32",
                         "-o", str(out)]) == EXIT_OK
    rad, meta = read_radiance(out)
    assert meta["units"].startswith("cd/m2")
    with OpenEXR.File(str(out)) as f:
        header = dict(f.header())
    assert header.get("whiteLuminance") == 1.0, header
    np.testing.assert_allclose(header["chromaticities"], REC709_CHROMATICITIES, atol=1e-6)
    y = luminance(rad)
    ratios = np.array([_mean(y, r) / _mean(truth, r) for r in patches])
    assert np.max(np.abs(ratios - 1.0)) < 0.01
    capsys.readouterr()
    # Errors: one line, exit 2, no output.
    bad = tmp_path / "bad.hdr"
    assert ".exr" in _error(capsys, merge + ["--units", "cd/m2", "--camera-id", "rig", "-o", str(bad)])
    assert "no absolute scale" in _error(capsys, merge + ["--units", "cd/m2", "--camera-id", "rig",
                                                          "--iso", "200", "-o", str(tmp_path / "b.exr")])
    base = ["calibrate-absolute", "--camera-id", "rig", "--store", store]
    assert "already in cd/m2" in _error(capsys, base + ["--from", str(out), "--region", region, "--luminance", "5"])
    assert "not inside" in _error(capsys, base + ["--from", str(rel), "--region", "230,0,20,20", "--luminance", "5"])
    assert "--region" in _error(capsys, base + ["--from", str(rel), "--region", "1,2,3", "--luminance", "5"])
    assert "not both" in _error(capsys, base + ["--from", str(rel), "--region", region, "--luminance", "5",
                                                "--reflectance", "0.18", "--illuminance", "100"])
    assert "--luminance" in _error(capsys, base + ["--from", str(rel), "--region", region])
    assert "no such file" in _error(capsys, base + ["--from", str(tmp_path / "nope.exr"), "--region", region,
                                                    "--luminance", "5"])
    assert not bad.exists() and not (tmp_path / "b.exr").exists()
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]


def test_cli_grey_card(tmp_path, capsys, checker):
    cam, br, truth, patches = checker
    res = process_bracket(br.pixels, br.times_s, inverse_response=cam.truth.inverse_response, align=False,
                          preview=False)
    from capture.radiance_io import write_radiance

    rel = tmp_path / "rel.exr"
    write_radiance(rel, res.radiance, {"curve": "truth"}, float32=True)
    ref = patches[len(patches) // 2]
    illum = _mean(truth, ref) * math.pi / 0.18  # the lux that makes an 18 % card this bright
    store = str(tmp_path / "s.sqlite")
    assert main(["calibrate-absolute", "--from", str(rel), "--region", ",".join(map(str, ref)), "--reflectance", "0.18",
                 "--illuminance", repr(illum), "--camera-id", "rig", "--store", store]) == EXIT_OK
    capsys.readouterr()
    from calib.store import CalibrationStore, CameraKey

    with CalibrationStore(store, readonly=True) as st:
        scale = st.current_absolute_scale(CameraKey.parse("rig")).value
    assert scale.method == "grey card"
    y = luminance(to_luminance_units(res.radiance, scale))
    assert _mean(y, patches[-1]) == pytest.approx(_mean(truth, patches[-1]), rel=0.01)
