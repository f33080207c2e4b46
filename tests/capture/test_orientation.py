"""EXIF orientation: applied on read like every viewer does, one orientation per bracket, recorded in the map."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image, ImageOps

from capture.cli import EXIT_OK, EXIT_USAGE, main
from capture.frames import FrameReadError, read_bracket_files, read_frame
from capture.radiance_io import read_radiance


def _write(path, pixels: np.ndarray, orientation: int | None, **kw) -> None:
    im = Image.fromarray(pixels)
    exif = Image.Exif()
    if orientation is not None:
        exif[0x0112] = orientation
    im.save(path, exif=exif, **kw)


def _pattern(h: int = 24, w: int = 40) -> np.ndarray:
    """An asymmetric RGB pattern: every one of the 8 transforms gives a different array."""
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([(yy * 9) % 256, (xx * 5) % 256, (yy * xx) % 256], axis=-1).astype(np.uint8)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientation_matches_pillow_exif_transpose(tmp_path, orientation):
    p = tmp_path / f"o{orientation}.png"
    _write(p, _pattern(), orientation)
    got = read_frame(p)
    with Image.open(p) as im:
        want = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    assert got.orientation == orientation
    assert got.pixels.shape == want.shape
    np.testing.assert_array_equal(got.pixels, want)


def test_jpeg_landscape_phone_frame_is_turned(tmp_path):
    """Orientation 8 (a phone held one way in landscape): stored 24×40, shown 40 high and 24 wide."""
    p = tmp_path / "phone.jpg"
    _write(p, _pattern(), 8, quality=95)
    f = read_frame(p)
    assert f.pixels.shape == (40, 24, 3) and f.jpeg
    with Image.open(p) as im:
        want = np.asarray(ImageOps.exif_transpose(im).convert("RGB")).astype(int)
    assert np.abs(f.pixels.astype(int) - want).max() <= 2  # two JPEG decoders, same picture


def test_missing_or_invalid_tag_is_as_stored(tmp_path):
    for name, orientation in (("none.png", None), ("bad.png", 9)):
        p = tmp_path / name
        _write(p, _pattern(), orientation)
        f = read_frame(p)
        assert f.orientation == 1
        np.testing.assert_array_equal(f.pixels, _pattern())


def test_mixed_orientations_are_refused_naming_the_frame(tmp_path):
    paths = []
    for i, o in enumerate((6, 6, 1)):
        p = tmp_path / f"f{i}.png"
        _write(p, _pattern(30, 30), o)  # square: the sizes agree, only the orientation differs
        paths.append(p)
    with pytest.raises(FrameReadError, match=r"f2\.png: EXIF orientation 1 .* f0\.png has 6"):
        read_bracket_files(paths)


def _bracket(tmp_path, sim_bracket, orientations):
    _, br = sim_bracket(count=3, ev_step=2.0, width=96, height=64)
    paths = []
    for i, (f, o) in enumerate(zip(br.frames, orientations)):
        p = tmp_path / f"f{i}.png"
        _write(p, np.rot90(f.pixels, k=-1 if o == 8 else 0).copy(), o)  # stored turned, so that tag 8 undoes it
        paths.append(str(p))
    return paths, [repr(float(t)) for t in br.times_s], br


def test_merge_applies_and_records_the_orientation(tmp_path, capsys, sim_bracket):
    paths, times, br = _bracket(tmp_path, sim_bracket, (8, 8, 8))
    out = tmp_path / "o.exr"
    assert main(["merge", *paths, "--times", *times, "-o", str(out), "--no-align"]) == EXIT_OK
    rad, meta = read_radiance(out)
    assert rad.shape == (64, 96, 3)  # as the scene was shot, not as stored (96 high, 64 wide)
    assert meta["exif_orientation"].startswith("8 (turned 90° counter-clockwise)")
    ref = tmp_path / "ref"
    ref.mkdir()
    plain, _, _ = _bracket(ref, sim_bracket, (1, 1, 1))
    out2 = tmp_path / "plain.exr"
    assert main(["merge", *plain, "--times", *times, "-o", str(out2), "--no-align"]) == EXIT_OK
    np.testing.assert_array_equal(rad, read_radiance(out2)[0])


def test_merge_refuses_mixed_orientations(tmp_path, capsys, sim_bracket):
    _, br = sim_bracket(count=3, ev_step=2.0, width=96, height=64)
    times = [repr(float(t)) for t in br.times_s]
    sq_paths = []
    for i, (f, o) in enumerate(zip(br.frames, (3, 1, 3))):  # 180°: same size, different orientation
        p = tmp_path / f"g{i}.png"
        _write(p, f.pixels[::-1, ::-1].copy() if o == 3 else f.pixels, o)
        sq_paths.append(str(p))
    out = tmp_path / "bad.exr"
    code = main(["merge", *sq_paths, "--times", *times, "-o", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert "g1.png: EXIF orientation 1 (as stored), but g0.png has 3" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()
