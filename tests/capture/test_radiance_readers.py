"""Radiance map readers on files hdrcap does not write itself.

RGBE header variables (EXPOSURE=, COLORCORR=), EXR channel layouts and pixel-type mixes, grey
and scaled PFMs. Pixel data is always encoded by OpenCV or the OpenEXR package; only header text
is built by hand around it.
"""

from __future__ import annotations

import cv2
import numpy as np
import OpenEXR
import pytest

from capture.radiance_io import RadianceFileError, read_radiance, write_radiance

H, W = 6, 10


def _rgb(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.exp(rng.uniform(-4, 4, (H, W, 3))).astype(np.float32)


# -- Radiance RGBE header variables --------------------------------------------------------

def _opencv_hdr(tmp_path, rgb: np.ndarray) -> bytes:
    p = tmp_path / "opencv.hdr"
    assert cv2.imwrite(str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return p.read_bytes()


def _with_header_lines(data: bytes, lines: list[bytes], before_magic: list[bytes] = ()) -> bytes:
    """OpenCV's RGBE file with ``lines`` inserted after its magic line (``before_magic`` before it)."""
    magic, rest = data.split(b"\n", 1)
    assert magic in (b"#?RADIANCE", b"#?RGBE")
    return b"".join(line + b"\n" for line in before_magic) + magic + b"\n" + b"".join(l + b"\n" for l in lines) + rest


def test_rgbe_exposure_lines_accumulate_and_divide(tmp_path):
    data = _opencv_hdr(tmp_path, _rgb())
    (tmp_path / "plain.hdr").write_bytes(data)
    (tmp_path / "exp.hdr").write_bytes(_with_header_lines(data, [b"EXPOSURE=2.0", b"SOFTWARE=x", b"EXPOSURE=4"]))
    stored, _ = read_radiance(tmp_path / "plain.hdr")
    true, _ = read_radiance(tmp_path / "exp.hdr")
    np.testing.assert_allclose(true, stored / 8.0, rtol=1e-6)


def test_rgbe_colorcorr_lines_divide_per_channel(tmp_path):
    data = _opencv_hdr(tmp_path, _rgb(1))
    (tmp_path / "plain.hdr").write_bytes(data)
    lines = [b"COLORCORR=2 1 0.5", b"EXPOSURE=0.5", b"COLORCORR=1 2 1"]
    (tmp_path / "cc.hdr").write_bytes(_with_header_lines(data, lines))
    stored, _ = read_radiance(tmp_path / "plain.hdr")
    true, _ = read_radiance(tmp_path / "cc.hdr")
    np.testing.assert_allclose(true, stored / (np.array([2.0, 2.0, 0.5]) * 0.5), rtol=1e-6)


def test_rgbe_exposure_in_lines_before_the_magic_line(tmp_path):
    data = _opencv_hdr(tmp_path, _rgb(2))
    (tmp_path / "plain.hdr").write_bytes(data)
    (tmp_path / "lead.hdr").write_bytes(_with_header_lines(data, [b"EXPOSURE=2"], [b"VIEW= -vtv", b"EXPOSURE=3"]))
    stored, _ = read_radiance(tmp_path / "plain.hdr")
    true, _ = read_radiance(tmp_path / "lead.hdr")
    np.testing.assert_allclose(true, stored / 6.0, rtol=1e-6)


@pytest.mark.parametrize("line", [b"EXPOSURE=0", b"EXPOSURE=abc", b"EXPOSURE=-1", b"COLORCORR=1 1"])
def test_rgbe_bad_header_value_is_one_line_naming_the_file(tmp_path, line):
    p = tmp_path / "bad.hdr"
    p.write_bytes(_with_header_lines(_opencv_hdr(tmp_path, _rgb()), [line]))
    with pytest.raises(RadianceFileError, match="bad.hdr") as info:
        read_radiance(p)
    assert "\n" not in str(info.value)


def test_own_rgbe_files_carry_no_exposure_and_round_trip(tmp_path):
    rgb = _rgb(3)
    p = write_radiance(tmp_path / "m.hdr", rgb)
    header = p.read_bytes().split(b"\n\n", 1)[0]
    assert b"EXPOSURE=" not in header and b"COLORCORR=" not in header
    back, _ = read_radiance(p)
    assert np.all(np.abs(back - rgb) <= rgb.max(axis=2, keepdims=True) / 128)


# -- OpenEXR channel layouts ---------------------------------------------------------------

def _exr(path, channels) -> str:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))
    return str(path)


def _plane(rgb, i, dtype=np.float32):
    return np.ascontiguousarray(rgb[..., i]).astype(dtype)


@pytest.mark.parametrize("types", [
    (np.float16, np.float32, np.float16),  # mixed R, G, B
    (np.float32, np.float16, np.float16),
])
def test_exr_channels_of_different_pixel_types(tmp_path, types):
    rgb = _rgb(4)
    p = _exr(tmp_path / "mixed.exr", {c: _plane(rgb, i, t) for i, (c, t) in enumerate(zip("RGB", types))})
    back, _ = read_radiance(p)
    assert back.dtype == np.float32 and back.shape == (H, W, 3)
    np.testing.assert_allclose(back, rgb, rtol=1e-3)


def test_exr_half_rgb_with_float_alpha(tmp_path):
    rgb = _rgb(5)
    chans = {c: _plane(rgb, i, np.float16) for i, c in enumerate("RGB")}
    chans["A"] = np.ones((H, W), np.float32)
    back, _ = read_radiance(_exr(tmp_path / "rgbh_af.exr", chans))
    np.testing.assert_allclose(back, rgb, rtol=1e-3)


@pytest.mark.parametrize("layout", ["packed", "separate"])
def test_exr_rgba_alpha_ignored(tmp_path, layout):
    rgb = _rgb(6)
    a = np.full((H, W), 0.25, np.float32)
    chans = ({"RGBA": np.dstack([rgb, a])} if layout == "packed"
             else {**{c: _plane(rgb, i) for i, c in enumerate("RGB")}, "A": a})
    back, _ = read_radiance(_exr(tmp_path / f"{layout}.exr", chans))
    np.testing.assert_array_equal(back, rgb)


def test_exr_y_only_reads_as_grey(tmp_path):
    y = _plane(_rgb(7), 1)
    back, _ = read_radiance(_exr(tmp_path / "y.exr", {"Y": y}))
    np.testing.assert_array_equal(back, np.repeat(y[..., None], 3, axis=2))


def test_exr_luminance_chroma_is_refused_not_read_as_grey(tmp_path):
    ones = np.ones((H, W), np.float16)
    p = _exr(tmp_path / "ryby.exr", {"Y": ones * 0.5, "RY": ones, "BY": ones * -0.5})
    with pytest.raises(RadianceFileError, match=r"ryby\.exr.*luminance/chroma EXR") as info:
        read_radiance(p)
    assert "\n" not in str(info.value)


# -- PFM -----------------------------------------------------------------------------------

def test_grey_pfm_reads_as_grey(tmp_path):
    y = _plane(_rgb(8), 0)
    p = tmp_path / "grey.pfm"
    assert cv2.imwrite(str(p), y)
    assert p.read_bytes()[:3] == b"Pf\n"
    back, _ = read_radiance(p)
    np.testing.assert_array_equal(back, np.repeat(y[..., None], 3, axis=2))


def test_pfm_values_are_divided_by_abs_scale(tmp_path):
    """The documented convention (module docstring): OpenCV's, stored values / |scale|."""
    rgb = _rgb(9)
    p = write_radiance(tmp_path / "m.pfm", rgb)
    data = p.read_bytes()
    magic, dims, scale, raster = data.split(b"\n", 3)
    assert (magic, float(scale)) == (b"PF", -1.0)  # our writer: little endian, |scale| = 1
    np.testing.assert_array_equal(read_radiance(p)[0], rgb)
    q = tmp_path / "scaled.pfm"
    q.write_bytes(b"\n".join([magic, dims, b"-2.0", raster]))
    np.testing.assert_array_equal(read_radiance(q)[0], rgb / 2)
