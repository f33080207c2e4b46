"""RAW frames: DNGs of the simulated camera's raw mode decode linearly and merge linearly.

The DNGs are written by ``tests/dng_writer.py`` (tifffile) from ``SimCamera(raw_bits=12)``
frames: the RGB frame is sampled through an RGGB Bayer filter, 256 DN of black level
are added and WhiteLevel is 4095 + 256, so a correct decoder returns the sim's
normalised exposure X' at every CFA site and a demosaiced estimate elsewhere.

Accuracy against the sim's truth uses a smooth HDR scene (a 13-stop horizontal
log ramp with slowly varying tints, a radiance-map file scene): demosaicing
cannot recover the procedural scenes' 5-px textures and 1000:1 edges from a
Bayer mosaic, and that error (0.3 stops RMS on ``window``) is not what these
tests are about; the exact black/white handling is checked at the CFA sites of
the ``window`` scene.
"""

from __future__ import annotations

import os
import time
from datetime import datetime, timedelta

import numpy as np
import OpenEXR
import pytest
import rawpy

from capture.bracket import capture_bracket, plan_bracket
from capture.cli import EXIT_OK, EXIT_USAGE, main
from capture.cameras.folder import FolderSource
from capture.frames import FrameReadError, read_bracket_files, read_frame
from capture.pipeline import process_bracket
from capture.radiance_io import read_radiance, write_radiance
from capture.raw import RawDecodeError, decode_raw, read_raw_metadata
from capture.cameras.sim import SimCamera
from tests.dng_writer import mosaic_rggb, write_frame_dng
from tests.metrics import log2_errors_after_scale, rms

BLACK, BITS = 256, 12
WHITE = (1 << BITS) - 1 + BLACK
W, H = 160, 120


@pytest.fixture(scope="module")
def smooth_scene(tmp_path_factory) -> str:
    """A smooth 13-stop HDR radiance map (full wells/s) as an EXR file scene."""
    u = np.linspace(0.0, 1.0, W)[None, :]
    v = np.linspace(0.0, 1.0, H)[:, None]
    ramp = 2.0 ** (-4.0 + 13.0 * u) * np.ones_like(v)
    img = np.stack([ramp * (1 + 0.4 * np.sin(2 * np.pi * v)),
                    ramp * (1 + 0.2 * np.cos(np.pi * (u + v))),
                    ramp * (1 + 0.4 * np.cos(2 * np.pi * v))], axis=-1)
    path = tmp_path_factory.mktemp("scene") / "smooth.exr"
    write_radiance(path, img.astype(np.float32), {}, float32=True)
    return str(path)


@pytest.fixture(scope="module")
def smooth_bracket(smooth_scene):
    cam = SimCamera(scene=smooth_scene, raw_bits=BITS, width=W, height=H)
    return cam, capture_bracket(cam, plan_bracket(1 / 60, 2.0, 5, cam.supported_exposures_s()))


@pytest.fixture(scope="module")
def dng_bracket(tmp_path_factory, smooth_bracket):
    """The 5-frame smooth bracket as DNGs, named by exposure order, with their sim frames."""
    _, br = smooth_bracket
    folder = tmp_path_factory.mktemp("dng")
    paths = []
    for i, f in enumerate(br.frames):
        p = folder / f"IMG_{i:04d}.dng"
        write_frame_dng(p, f, black_level=BLACK)
        paths.append(p)
    return paths


def test_libraw_opens_the_dng_with_its_tags(tmp_path, sim_bracket):
    _, br = sim_bracket(count=3, raw_bits=BITS, width=W, height=H)
    f = br.frames[1]
    when = datetime(2024, 5, 1, 12, 30, 15)
    p = tmp_path / "IMG_0001.DNG"
    write_frame_dng(p, f, black_level=BLACK, f_number=5.6, captured_at=when)
    with rawpy.imread(str(p)) as raw:
        assert raw.raw_type == rawpy.RawType.Flat and raw.color_desc == b"RGBG"
        np.testing.assert_array_equal(raw.raw_pattern, [[0, 1], [3, 2]])  # R G / G B
        assert list(raw.black_level_per_channel) == [BLACK] * 4 and raw.white_level == WHITE
        np.testing.assert_array_equal(raw.raw_image_visible, mosaic_rggb(f.pixels) + BLACK)
    m = read_raw_metadata(p)
    assert m.exposure_s == pytest.approx(f.meta.exposure_s, rel=1e-9)
    assert (m.iso, m.f_number, m.captured_at) == (f.meta.iso, 5.6, when)
    ident = f.meta.camera
    assert (m.make, m.model, m.serial) == (ident.make, ident.model, ident.serial)


def test_decode_subtracts_black_and_scales_by_the_white_level(tmp_path, sim_bracket):
    """At each CFA site the decoded channel is (DN − black)·65535/(white − black), whatever the frame's peak.

    The codes are capped at 85 % of white (no pixel reaches it) and the file's
    AsShotNeutral is far from neutral: LibRaw's default ``adjust_maximum_thr``
    would rescale such a frame by its own peak, and camera white balance would
    scale R and B — both break the linear merge.
    """
    _, br = sim_bracket(count=3, raw_bits=BITS, width=W, height=H)
    f = br.frames[2]
    cap = int(0.85 * ((1 << BITS) - 1))
    codes = np.minimum(f.pixels, cap)
    assert (codes == cap).any()
    capped = type(f)(pixels=codes, meta=f.meta)
    p = tmp_path / "peak85.dng"
    write_frame_dng(p, capped, black_level=BLACK, as_shot_neutral=(0.5, 1.0, 0.7))
    raw = decode_raw(p)
    assert raw.pixels.dtype == np.uint16 and raw.pixels.shape == (H, W, 3)
    expected = codes.astype(np.float64) * 65535.0 / ((1 << BITS) - 1)
    sites = {0: (slice(0, None, 2), slice(0, None, 2)), 1: (slice(0, None, 2), slice(1, None, 2)),
             2: (slice(1, None, 2), slice(1, None, 2))}
    for c, (ys, xs) in sites.items():
        np.testing.assert_allclose(raw.pixels[ys, xs, c], expected[ys, xs, c], atol=1.0, err_msg=f"channel {c}")
    assert raw.white_level == WHITE and raw.black_level == (BLACK,) * 4


def test_decoded_channels_match_the_sim_truth(dng_bracket, smooth_bracket):
    """Every channel (demosaiced sites included) is the true exposure E·t: no gain, no offset, no tone curve."""
    cam, br = smooth_bracket
    truth = cam.truth.radiance(br.frames[0])
    for path, f in zip(dng_bracket, br.frames):
        decoded = decode_raw(path).pixels / 65535.0
        x = truth * f.meta.exposure_s
        sim_own = f.pixels / float((1 << BITS) - 1)
        for c in range(3):
            m = (x[..., c] > 0.05) & (x[..., c] < 0.9)
            err = np.log2(np.maximum(decoded[..., c][m], 1e-9) / x[..., c][m])
            noise = rms(np.log2(np.maximum(sim_own[..., c][m], 1e-9) / x[..., c][m]))
            assert abs(np.median(err)) < 0.005, (path.name, c, np.median(err))  # measured ≤ 0.002
            assert rms(err) < 1.3 * noise, (path.name, c, rms(err), noise)  # measured ≤ 1.13× the sim's noise


def test_sim_raw_bracket_merges_linearly(sim_bracket):
    """The sim's raw frames themselves (``sim://?raw=12``, no DNG) take the merge's linear 16-bit path."""
    cam, br = sim_bracket(count=3, ev_step=2.0, raw_bits=BITS, width=W, height=H)
    assert br.frames[0].pixels.dtype == np.uint16 and br.frames[0].meta.bit_depth == BITS
    res = process_bracket(br.pixels, br.times_s, align=False, preview=False)
    assert res.curve_source == "linear"
    truth = cam.truth.radiance(br.frames[0])
    x = truth[..., None] * br.times_s
    mask = ((x > 0.01) & (x < 0.9)).any(axis=-1)
    err = rms(log2_errors_after_scale(res.radiance, truth, mask))
    assert err < 0.08, err  # measured 0.059 (shot + read noise of single-frame pixels)


def test_dng_bracket_merges_linearly(dng_bracket, smooth_bracket):
    cam, br = smooth_bracket
    frames = read_bracket_files(dng_bracket)
    times = [f.exif_exposure_s for f in frames]
    np.testing.assert_allclose(times, br.times_s, rtol=1e-9)  # ExposureTime read from the DNG
    assert frames[0].pixels.dtype == np.uint16
    res = process_bracket([f.pixels for f in frames], times, align=False, preview=False)
    assert res.curve_source == "linear"
    truth = cam.truth.radiance(br.frames[0])
    x = truth[..., None] * br.times_s
    mask = ((x > 0.01) & (x < 0.9)).any(axis=-1)  # seen well exposed by some frame
    assert mask.mean() > 0.95
    err = rms(log2_errors_after_scale(res.radiance, truth, mask))
    assert err < 0.08, err  # measured 0.027 (the sim's own raw frames merged directly: 0.028)
    scales = [np.mean(np.log2(res.radiance[..., c][mask[..., c]] / truth[..., c][mask[..., c]])) for c in range(3)]
    assert np.ptp(scales) < 0.02, scales  # one gain for all channels: no white balance applied


def _exr_pixel_type(path) -> np.dtype:
    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        return np.asarray(ch["RGB"].pixels if "RGB" in ch else ch["R"].pixels).dtype


@pytest.mark.parametrize("float32", [False, True])
def test_hdrcap_merge_dngs_to_exr(tmp_path, capsys, dng_bracket, float32):
    out = tmp_path / "out.exr"
    argv = ["merge", *map(str, dng_bracket), "-o", str(out)] + (["--float32"] if float32 else [])
    assert main(argv) == EXIT_OK, capsys.readouterr().err
    assert "curve: linear" in capsys.readouterr().out
    rad, meta = read_radiance(out)
    frames = read_bracket_files(dng_bracket)
    times = [f.exif_exposure_s for f in frames]
    ref = process_bracket([f.pixels for f in frames], times, align=True, preview=False, verify=True).radiance
    assert [float(t) for t in meta["exposure_times_s"].split(",")] == pytest.approx(times, rel=1e-12)
    assert meta["curve"] == "linear" and meta["camera"].startswith(frames[0].make)
    assert _exr_pixel_type(out) == (np.float32 if float32 else np.float16)
    rel = np.abs(rad - ref) / ref
    # half keeps 11 significant bits (2^-11 relative rounding); float32 is the merge's own precision
    assert rel.max() <= (1e-7 if float32 else 2.0 ** -11), rel.max()


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_corrupt_dng_is_a_one_line_error(tmp_path, capfd, dng_bracket, damage):
    data = dng_bracket[1].read_bytes()
    bad = tmp_path / "IMG_BAD.dng"
    bad.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"II*\x00" + os.urandom(4000))
    with pytest.raises(FrameReadError, match=r"IMG_BAD\.dng: not a decodable RAW file"):
        read_frame(bad)
    capfd.readouterr()
    out = tmp_path / "out.exr"
    code = main(["merge", str(dng_bracket[0]), str(bad), str(dng_bracket[2]), "-o", str(out)])
    err = capfd.readouterr().err  # fd 2 as well: LibRaw's own "Unexpected end of file" must not show
    assert code == EXIT_USAGE
    assert err.count("\n") == 1 and "IMG_BAD.dng" in err and "Traceback" not in err, err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["IMG_BAD.dng"]


def test_undecodable_raw_bytes_name_the_frame(tmp_path):
    with pytest.raises(RawDecodeError, match="IMG_0001.CR2: not a decodable RAW file"):
        decode_raw(b"\x00" * 1000, "IMG_0001.CR2")
    p = tmp_path / "x.dng"
    p.write_bytes(b"II*\x00garbage")
    with pytest.raises(RawDecodeError, match="x.dng"):
        decode_raw(p)


def test_folder_groups_dngs_by_capture_time_and_exposure(tmp_path, sim_bracket):
    """Two brackets of DNGs whose names interleave and whose mtimes are equal: only the tags can group them."""
    _, br = sim_bracket(count=3, raw_bits=BITS, width=64, height=48)
    start = datetime(2024, 5, 1, 12, 0, 0)
    old = time.time() - 60
    expected = []
    for b in range(2):
        names = []
        for i, f in enumerate(br.frames):
            name = f"IMG_{2 * i + b:04d}.DNG"  # bracket 0: 0, 2, 4; bracket 1: 1, 3, 5
            write_frame_dng(tmp_path / name, f, black_level=BLACK, captured_at=start + timedelta(seconds=60 * b + i))
            os.utime(tmp_path / name, (old, old))
            names.append(name)
        expected.append(names)
    fs = FolderSource(tmp_path, move=False, settle_s=1.0, gap_s=5.0)
    assert fs.brackets() == []  # sizes not yet seen stable
    groups = fs.brackets()
    assert [[p.name for p in g.paths] for g in groups] == expected
    for g in groups:
        np.testing.assert_allclose(g.times_s, br.times_s, rtol=1e-9)
        res = process_bracket([f.pixels for f in read_bracket_files(g.paths)], g.times_s, align=False, preview=False)
        assert res.curve_source == "linear" and np.isfinite(res.radiance).all() and (res.radiance > 0).all()


def test_raw_brackets_align_exactly(sim_bracket):
    """12-bit linear frames (uint16 holding 0..4095) still align to the true shifts."""
    from capture.pipeline import bracket_bit_depth, to_8bit_for_alignment
    from merge_cl.align import align_mtb

    cam, br = sim_bracket(raw_bits=12, shake=8, count=5, scene="window", seed=2)
    assert bracket_bit_depth(br.pixels) == 12
    grey = [to_8bit_for_alignment(f, 12) for f in br.pixels]
    assert all(g.dtype == np.uint8 and g.max() > 128 for g in grey)  # the 8-bit range is used
    res = align_mtb(grey, times=br.times_s)
    expected = [cam.truth.expected_offset(f, br.frames[res.reference]) for f in br.frames]
    assert res.offsets == expected
    # the pipeline's threaded mapping gives the same frames, in order, at the bracket's depth
    from capture.pipeline import frames_for_alignment

    mapped = frames_for_alignment(br.pixels)
    assert len(mapped) == len(grey) and all(np.array_equal(a, b) for a, b in zip(mapped, grey))
    assert frames_for_alignment(grey)[2] is grey[2]  # 8-bit frames pass through


def test_per_channel_black_levels_put_white_at_65535_in_every_channel(tmp_path, monkeypatch):
    """A 2×2 BlackLevelRepeatDim DNG: each channel is scaled by 65535 / (white − its own black).

    LibRaw alone scales every channel by 65535 / (white − min black), so the channels with a
    higher black topped out below 65535 (B at 0.9768·65535 here).
    """
    import tests.dng_writer as dng_writer

    blacks = (200, 260, 240, 300)  # at R, G1 / G2, B of the RGGB tile
    white = 4095 + 300
    h, w = 64, 96
    codes = np.empty((h, w, 3), np.uint32)
    codes[..., 0], codes[..., 1], codes[..., 2] = 819, 1638, 410
    cfa = mosaic_rggb(codes) + np.tile(np.array([[blacks[0], blacks[1]], [blacks[2], blacks[3]]]), (h // 2, w // 2))
    cfa[:, w // 2:] = white  # right half at the white level in every channel
    real_imwrite = dng_writer.tifffile.imwrite

    def with_black_pattern(path, data, **kw):
        kw["extratags"] = [t for t in kw["extratags"] if t[0] != 50714] + [
            (50713, "H", 2, (2, 2), True),  # BlackLevelRepeatDim
            (50714, "I", 4, blacks, True),  # BlackLevel, row by row
        ]
        return real_imwrite(path, data, **kw)

    monkeypatch.setattr(dng_writer.tifffile, "imwrite", with_black_pattern)
    p = tmp_path / "pattern.dng"
    dng_writer.write_dng(p, cfa.astype(np.uint16), black_level=0, white_level=white, exposure_s=1 / 64)
    monkeypatch.undo()
    frame = decode_raw(p)
    assert sorted(frame.black_level) == sorted(blacks) and frame.white_level == white
    assert np.all(frame.pixels[4:-4, w // 2 + 4:-4] == 65535)  # white → 65535 in R, G and B
    got = frame.pixels[8:-8, 8:w // 2 - 8].reshape(-1, 3).mean(axis=0) / 65535
    g = 0.5 * (1638 / (white - blacks[1]) + 1638 / (white - blacks[2]))  # G1 and G2 averaged by the demosaic
    np.testing.assert_allclose(got, [819 / (white - blacks[0]), g, 410 / (white - blacks[3])], rtol=2e-4)


def test_one_black_level_keeps_unit_multipliers():
    from capture.raw import _black_compensation

    assert _black_compensation((256, 256, 256, 256), 4351) == [1.0, 1.0, 1.0, 1.0]
    assert _black_compensation((200, 300, 200, 300), 300) == [1.0, 1.0, 1.0, 1.0]  # nonsense levels: LibRaw's own
    np.testing.assert_allclose(_black_compensation((200, 260, 300, 240), 4395),
                               [1.0, 4195 / 4135, 4195 / 4095, 4195 / 4155])
