"""Tests for calib.curve: the response curve type, its CSV and OpenCV ``.npy`` files, and the checks
that name the file, line, channel or code of a bad curve."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.curve import ResponseCurve, load_curve, save_curve, validate_inverse_response
from synthetic_response import TIMES, make_scene


@pytest.fixture(scope="module")
def scene() -> dict[str, object]:
    return make_scene()


def test_csv_round_trip_is_exact(scene, tmp_path: Path):
    curve = scene["curve"]
    path = tmp_path / "resp.csv"
    save_curve(curve, path)
    lines = path.read_text().splitlines()
    assert lines[0] == "code,r,g,b" and len(lines) == 257
    assert lines[1].startswith("0,") and lines[-1].startswith("255,")
    loaded = load_curve(path)
    np.testing.assert_array_equal(loaded.inverse, curve.inverse)
    assert loaded.method == "file:csv" and np.isnan(loaded.residual)
    assert os.listdir(tmp_path) == ["resp.csv"]  # no temp file left behind
    # Overwrite in place works (os.replace).
    save_curve(loaded, path)
    np.testing.assert_array_equal(load_curve(path).inverse, curve.inverse)


def test_opencv_layout_import(scene, tmp_path: Path):
    cal = cv2.createCalibrateDebevec()
    frames = scene["half"]
    crv = cal.process([np.ascontiguousarray(f[..., ::-1]) for f in frames], TIMES.astype(np.float32))
    assert crv.shape == (256, 1, 3)
    # OpenCV's curve is not always monotone; keep the test about the layout.
    crv = np.maximum.accumulate(crv, axis=0)
    path = tmp_path / "opencv.npy"
    np.save(path, crv)
    loaded = load_curve(path)
    expected = crv[:, 0, ::-1].T.astype(np.float64)
    expected /= expected[:, 128:129]
    np.testing.assert_allclose(loaded.inverse, expected, rtol=1e-12)
    # Channel order: our red row follows OpenCV's last (R of BGR) column.
    np.testing.assert_allclose(loaded.inverse[0], crv[:, 0, 2] / crv[128, 0, 2], rtol=1e-6)
    np.save(tmp_path / "rgb.npy", scene["curve"].inverse)
    np.testing.assert_array_equal(load_curve(tmp_path / "rgb.npy").inverse, scene["curve"].inverse)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _good_rows() -> list[str]:
    return [f"{z},{1 + z},{1 + z},{1 + z}" for z in range(256)]


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("code,r,g\n" + "\n".join(_good_rows()), "header"),
        ("code,r,g,b\n" + "\n".join(_good_rows()[:200]), "256 data rows"),
        ("code,r,g,b\n" + "\n".join(_good_rows()[:5] + ["5,1,2"] + _good_rows()[6:]), "line 7: expected 4 fields"),
        ("code,r,g,b\n" + "\n".join(_good_rows()[:5] + ["5,x,2,3"] + _good_rows()[6:]), "line 7: not a number"),
        ("code,r,g,b\n" + "\n".join(_good_rows()[:5] + ["9,6,6,6"] + _good_rows()[6:]), "expected code 5"),
        ("code,r,g,b\n" + "\n".join(_good_rows()[:5] + ["5,1,6,6"] + _good_rows()[6:]), "non-decreasing"),
        ("code,r,g,b\n" + "\n".join(_good_rows()[:5] + ["5,-1,6,6"] + _good_rows()[6:]), "> 0"),
        ("", "empty"),
    ],
)
def test_load_csv_errors_name_file(tmp_path: Path, body: str, match: str):
    path = _write(tmp_path / "bad.csv", body)
    with pytest.raises(ValueError, match=match) as exc:
        load_curve(path)
    assert "bad.csv" in str(exc.value)


def test_load_other_errors(tmp_path: Path):
    np.save(tmp_path / "wrong.npy", np.ones((256, 3)))
    with pytest.raises(ValueError, match=r"wrong\.npy.*\(256, 1, 3\)"):
        load_curve(tmp_path / "wrong.npy")
    with pytest.raises(ValueError, match=r"curve\.txt.*unsupported"):
        load_curve(_write(tmp_path / "curve.txt", "x"))
    with pytest.raises(ValueError, match="missing.csv"):
        load_curve(tmp_path / "missing.csv")


def test_validate_inverse_response_messages():
    good = np.tile(np.linspace(0.1, 2.0, 256), (3, 1))
    np.testing.assert_array_equal(validate_inverse_response(good), good)
    with pytest.raises(ValueError, match=r"shape \(3, 256\), got \(256, 3\)"):
        validate_inverse_response(good.T)
    bad = good.copy()
    bad[1, 7] = np.nan
    with pytest.raises(ValueError, match="not finite at channel 1, code 7"):
        validate_inverse_response(bad)
    bad = good.copy()
    bad[2, 0] = 0.0
    with pytest.raises(ValueError, match="> 0"):
        validate_inverse_response(bad)
    bad = good.copy()
    bad[0, 100] = 0.5
    with pytest.raises(ValueError, match="channel 0 drops .* code 99"):
        validate_inverse_response(bad)
    with pytest.raises(ValueError, match="unconstrained mask"):
        ResponseCurve(good, "x", 0.0, np.zeros((3, 255), bool))
