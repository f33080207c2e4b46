"""Radiance files: round trips, metadata, atomic writes, clear errors, real RGBE files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from capture.radiance_io import RadianceFileError, read_radiance, write_radiance

DATA = Path(os.environ.get("HDRCAP_TEST_DATA", Path(__file__).resolve().parents[2] / ".." / "shared" / "data"))


def _map(seed=0, shape=(31, 47)):
    rng = np.random.default_rng(seed)
    return np.exp(rng.uniform(-9, 9, (*shape, 3))).astype(np.float32)


@pytest.mark.parametrize("ext, rtol", [(".exr", 1e-3), (".hdr", 1 / 128), (".pfm", 0.0)])
def test_round_trip(tmp_path, ext, rtol):
    rad = _map()
    path = write_radiance(tmp_path / f"m{ext}", rad, {"camera": "x"})
    back, _ = read_radiance(path)
    assert back.shape == rad.shape
    # RGBE shares one exponent per pixel: its error is relative to the pixel's largest channel
    scale = rad.max(axis=2, keepdims=True) if ext == ".hdr" else rad
    assert np.all(np.abs(back - rad) <= rtol * scale)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"m{ext}"]  # no temporary left behind


def test_exr_half_by_default_float32_on_request_and_metadata(tmp_path):
    rad = _map()
    write_radiance(tmp_path / "h.exr", rad, {"exposure_times_s": "0.25,1.0"})
    write_radiance(tmp_path / "f.exr", rad, float32=True)
    half, meta = read_radiance(tmp_path / "h.exr")
    full, _ = read_radiance(tmp_path / "f.exr")
    assert meta["exposure_times_s"] == "0.25,1.0"
    np.testing.assert_array_equal(full, rad)
    assert not np.array_equal(half, rad)  # half precision really was used
    assert (tmp_path / "h.exr").stat().st_size < (tmp_path / "f.exr").stat().st_size


def test_exr_values_beyond_half_range_are_not_clipped(tmp_path):
    rad = _map()
    rad[0, 0] = 1e6
    write_radiance(tmp_path / "big.exr", rad)
    back, _ = read_radiance(tmp_path / "big.exr")
    assert back[0, 0, 0] == pytest.approx(1e6, rel=1e-6)


def test_bad_extension_and_missing_folder(tmp_path):
    with pytest.raises(RadianceFileError, match=r"x\.png.*unsupported"):
        write_radiance(tmp_path / "x.png", _map())
    with pytest.raises(RadianceFileError, match="does not exist"):
        write_radiance(tmp_path / "nope" / "x.exr", _map())


def test_failed_write_leaves_old_file_intact(tmp_path):
    target = tmp_path / "m.exr"
    write_radiance(target, _map(1))
    before = target.read_bytes()
    with pytest.raises(RadianceFileError):
        write_radiance(target, np.zeros((4, 4, 2), np.float32))
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.exr"]


@pytest.mark.parametrize("ext", [".exr", ".hdr"])
def test_os_error_creating_the_temporary_names_the_output(tmp_path, monkeypatch, ext):
    """An unwritable folder or a full disk: RadianceFileError naming the path and the OS's reason, the
    OSError kept as the cause (the daemon tells a full disk by it), nothing left behind."""
    import errno
    import tempfile

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tempfile, "mkstemp", full)
    with pytest.raises(RadianceFileError, match=rf"m\{ext}: cannot write \(No space left on device\)") as info:
        write_radiance(tmp_path / f"m{ext}", _map())
    assert isinstance(info.value.__cause__, OSError) and info.value.__cause__.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []


def test_failed_rename_removes_every_staged_temporary(tmp_path, monkeypatch):
    from capture.radiance_io import commit_staged, stage_radiance

    a = stage_radiance(tmp_path / "a.exr", _map())
    b = stage_radiance(tmp_path / "b.pfm", _map())
    real = os.replace

    def second_fails(src, dst):
        if str(dst).endswith("b.pfm"):
            raise PermissionError(13, "Permission denied")
        real(src, dst)

    monkeypatch.setattr(os, "replace", second_fails)
    with pytest.raises(RadianceFileError, match=r"b\.pfm: cannot write \(Permission denied\)"):
        commit_staged([(a, tmp_path / "a.exr"), (b, tmp_path / "b.pfm")])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr"]


def test_exr_values_below_half_range_are_not_flushed_to_zero(tmp_path):
    """A map of very long exposures (or times in the wrong unit) is far below half's smallest normal
    number, 2^-14: it is written as float32, not as zeros and subnormals."""
    rad = _map() * np.float32(1e-12)
    write_radiance(tmp_path / "tiny.exr", rad)
    back, _ = read_radiance(tmp_path / "tiny.exr")
    np.testing.assert_array_equal(back, rad)
    write_radiance(tmp_path / "ok.exr", _map())  # an ordinary map stays half
    assert (tmp_path / "ok.exr").stat().st_size < (tmp_path / "tiny.exr").stat().st_size


def test_unreadable_file_named(tmp_path):
    p = tmp_path / "junk.exr"
    p.write_bytes(b"not an exr")
    with pytest.raises(RadianceFileError, match="junk.exr"):
        read_radiance(p)


@pytest.mark.real_data
def test_reads_debevec_memorial_hdr_with_view_line_first():
    path = DATA / "memorial" / "memorial.hdr"
    if not path.is_file():
        pytest.skip(f"real data not found at {path} (set HDRCAP_TEST_DATA)")
    assert path.read_bytes()[:4] != b"#?RA"  # the header really starts with another line
    rad, _ = read_radiance(path)
    assert rad.shape == (768, 512, 3)
    assert np.all(np.isfinite(rad)) and rad.max() > 100 * np.median(rad)


def test_outputs_get_ordinary_permissions(tmp_path):
    from capture import radiance_io

    path = write_radiance(tmp_path / "m.exr", _map())
    assert path.stat().st_mode & 0o777 == 0o666 & ~radiance_io._UMASK


def test_exr_written_on_the_worker_pool_equals_the_single_threaded_file(tmp_path):
    """Importing radiance_io gives OpenEXR a pool of one thread per core (its default is none);
    the file is byte for byte the one a single-threaded write makes."""
    import OpenEXR

    pool = OpenEXR.global_thread_count()
    assert pool == max(1, min(os.cpu_count() or 1, 16))
    rng = np.random.default_rng(2)
    rad = np.exp(rng.normal(0.0, 2.0, (301, 517, 3))).astype(np.float32)
    a = write_radiance(tmp_path / "pool.exr", rad, {"source": "test"})
    try:
        OpenEXR.set_global_thread_count(0)
        b = write_radiance(tmp_path / "single.exr", rad, {"source": "test"})
    finally:
        OpenEXR.set_global_thread_count(pool)
    assert a.read_bytes() == b.read_bytes()


def test_half_conversion_in_bands_equals_numpy():
    """The threaded float32 → half conversion of EXR writes is numpy's astype, rounding, subnormals,
    overflow and NaN included, on a map large enough to be split."""
    from capture.radiance_io import _to_half

    rng = np.random.default_rng(8)
    rgb = np.exp(rng.normal(0.0, 6.0, (601, 700, 3))).astype(np.float32)
    rgb[0, 0] = [np.nan, np.inf, 7e4]
    rgb[-1, -1] = [1e-8, 6e-5, 65519.0]
    with np.errstate(over="ignore"):  # 7e4 and 65519 overflow to inf on purpose, in both
        got = _to_half(rgb)
        want = rgb.astype(np.float16)
    assert got.dtype == np.float16 and got.shape == rgb.shape
    np.testing.assert_array_equal(got.view(np.uint16), want.view(np.uint16))


@pytest.mark.parametrize("height", [1, 255, 256, 257, 700])
def test_rgbe_written_in_strips_is_opencvs_file_byte_for_byte(tmp_path, height):
    """Strips of scanlines encoded apart and written under one header are the file OpenCV writes for the
    whole map (every RGBE scanline is run-length coded on its own), at strip boundaries and heights below,
    at and above one strip; values span the format's range, with zeros and runs that the RLE codes."""
    import cv2

    rng = np.random.default_rng(height)
    rgb = (rng.lognormal(0.0, 4.0, (height, 333, 3))).astype(np.float32)
    rgb[:, 40:120] = 2.5  # a run
    rgb[height // 2, :, 1] = 0.0
    write_radiance(tmp_path / "strips.hdr", rgb)
    assert cv2.imwrite(str(tmp_path / "opencv.hdr"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert (tmp_path / "strips.hdr").read_bytes() == (tmp_path / "opencv.hdr").read_bytes()
    back, _ = read_radiance(tmp_path / "strips.hdr")
    assert np.all(np.abs(back - rgb) <= rgb.max(axis=2, keepdims=True) / 128)  # one exponent per pixel


@pytest.mark.parametrize("name", ["none", "rle", "zips", "zip", "piz", "pxr24"])
def test_lossless_exr_compressions_round_trip_exactly(tmp_path, name):
    from capture.radiance_io import EXR_COMPRESSIONS
    import OpenEXR

    rad = _map()
    path = write_radiance(tmp_path / "m.exr", rad, compression=name)
    back, _ = read_radiance(path)
    np.testing.assert_array_equal(back, rad.astype(np.float16).astype(np.float32))
    with OpenEXR.File(str(path)) as f:
        assert f.header()["compression"] == EXR_COMPRESSIONS[name]


def test_unknown_exr_compression_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="'zip9'"):
        write_radiance(tmp_path / "m.exr", _map(), compression="zip9")
    assert list(tmp_path.iterdir()) == []


def test_outputs_staged_together_are_all_or_nothing(tmp_path):
    """Both outputs appear, or neither does and no temporary is left, whichever of them fails."""
    from capture.outputs import stage_preview
    from capture.radiance_io import stage_radiance, write_staged_together

    rad, prev = _map(), np.full((6, 5, 3), 128, np.uint8)
    exr, jpg = tmp_path / "m.exr", tmp_path / "m.jpg"
    done = write_staged_together([(exr, lambda: stage_radiance(exr, rad)), (jpg, lambda: stage_preview(jpg, prev))])
    assert done == [exr, jpg] and exr.is_file() and jpg.is_file()
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    bad_preview = np.zeros((6, 5), np.uint8)  # not H×W×3: stage_preview refuses it
    with pytest.raises(RadianceFileError, match="preview must be"):
        write_staged_together([(exr, lambda: stage_radiance(exr, rad * 2)), (jpg, lambda: stage_preview(jpg, bad_preview))])
    with pytest.raises(RadianceFileError, match="radiance must be"):
        write_staged_together([(exr, lambda: stage_radiance(exr, rad[..., 0])), (jpg, lambda: stage_preview(jpg, prev))])
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # old files kept, nothing left over
