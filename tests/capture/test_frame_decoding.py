"""Frames decoded from JPEG straight to RGB: the same pixels as OpenCV's BGR decoding turned around, as stored
(no EXIF rotation), grey files still grey, and the frame header read for every kind of JPEG coding."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from capture.frames import _jpeg_frame_header, read_bracket_files, read_frame


def _textured(h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([x * 2, y * 2, (x + y)], axis=2).astype(np.float64)
    return np.clip(base + rng.normal(0, 12, (h, w, 3)), 0, 255).astype(np.uint8)


def _pil_jpeg(rgb: np.ndarray, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "JPEG", quality=93, **kw)
    return buf.getvalue()


def _opencv_rgb(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


@pytest.mark.parametrize("coding", ["baseline", "progressive", "subsampling-444", "opencv"])
def test_colour_jpeg_decodes_to_the_pixels_of_opencvs_bgr_decoding(tmp_path, coding):
    rgb = _textured(seed=len(coding))
    if coding == "opencv":
        data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 94])[1].tobytes()
    else:
        data = _pil_jpeg(rgb, progressive=coding == "progressive", subsampling=0 if coding.endswith("444") else -1)
    assert _jpeg_frame_header(data) == (8, 3)
    p = tmp_path / "f.jpg"
    p.write_bytes(data)
    f = read_frame(p)
    assert f.jpeg and not f.grey
    np.testing.assert_array_equal(f.pixels, _opencv_rgb(data))
    assert f.pixels.flags.c_contiguous and f.pixels.flags.writeable  # what merge_cl's zero-copy buffers take


def test_rgb_decoding_turns_the_pixels_once_by_the_exif_orientation(tmp_path):
    """An EXIF Orientation tag (6: rotate 90° clockwise to display) turns the pixels exactly once: OpenCV's
    own orientation handling is off on the RGB path (``IMREAD_IGNORE_ORIENTATION``) and
    :mod:`capture.orientation` applies the tag, so the frame is upright as viewers show the file."""
    rgb = _textured(64, 160, seed=3)
    ex = Image.Exif()
    ex[0x0112] = 6
    data = _pil_jpeg(rgb, exif=ex.tobytes())
    p = tmp_path / "rot.jpg"
    p.write_bytes(data)
    f = read_frame(p)
    assert f.pixels.shape == (160, 64, 3)
    np.testing.assert_array_equal(f.pixels, np.rot90(_opencv_rgb(data), k=-1))  # IMREAD_UNCHANGED: as stored


def test_grey_jpeg_stays_grey(tmp_path):
    grey = _textured(seed=5)[..., 1]
    buf = io.BytesIO()
    Image.fromarray(grey, "L").save(buf, "JPEG", quality=93)
    data = buf.getvalue()
    assert _jpeg_frame_header(data) == (8, 1)
    p = tmp_path / "g.jpg"
    p.write_bytes(data)
    f = read_frame(p)
    assert f.grey and f.pixels.shape == (*grey.shape, 3)
    want = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    for c in range(3):
        np.testing.assert_array_equal(f.pixels[..., c], want)


def test_frame_header_absent_or_cut_off():
    assert _jpeg_frame_header(b"\xff\xd8\xff\xda\x00\x02") is None  # a scan before any frame header
    assert _jpeg_frame_header(b"\xff\xd8\xff\xc0\x00\x11\x08") is None  # cut off inside it
    assert _jpeg_frame_header(b"\x89PNG\r\n\x1a\n") is None


def test_bracket_decoded_in_parallel_keeps_the_order_given(tmp_path):
    paths = []
    for k in range(5):
        data = _pil_jpeg(_textured(seed=10 + k))
        paths.append(tmp_path / f"{4 - k}.jpg")
        paths[-1].write_bytes(data)
    frames = read_bracket_files(paths)
    assert [f.path for f in frames] == paths
    for f in frames:
        np.testing.assert_array_equal(f.pixels, _opencv_rgb(f.path.read_bytes()))
