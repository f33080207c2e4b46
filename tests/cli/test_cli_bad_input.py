"""Bad input loses nothing: one line naming the file or option, exit 2, no traceback, no partial output,
inputs and the calibration store unchanged (the review of output paths, truncated frames, curve files,
option ranges)."""

from __future__ import annotations

import hashlib
import os
import sqlite3
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.curve import ResponseCurve
from calib.curve_file import export_curve
from calib.store import CalibrationStore, CameraKey
from capture.cli import EXIT_OK, EXIT_USAGE, main
from capture.radiance_io import read_radiance, write_radiance

W, H = 96, 72


@pytest.fixture(autouse=True)
def _scratch_default_store(tmp_path, monkeypatch):
    """Nothing here may touch the user's calibration store."""
    monkeypatch.setenv("HDRCAP_STORE", str(tmp_path / "default.sqlite"))


def _written_bracket(tmp_path, sim_bracket, name: str, encode) -> tuple[list[Path], list[str]]:
    """Three frames of a simulated bracket written as ``name.format(i)`` by ``encode(pixels) -> bytes``, and their times."""
    _, br = sim_bracket(count=3, ev_step=2.0, width=W, height=H)
    paths = []
    for i, f in enumerate(br.frames):
        p = tmp_path / name.format(i)
        p.write_bytes(encode(f.pixels))
        paths.append(p)
    return paths, [repr(float(t)) for t in br.times_s]


@pytest.fixture()
def bracket(tmp_path, sim_bracket):
    """Three 8-bit PNG frames of a simulated bracket, and their times."""
    return _written_bracket(tmp_path, sim_bracket, "f{}.png",
                            lambda px: cv2.imencode(".png", cv2.cvtColor(px, cv2.COLOR_RGB2BGR))[1].tobytes())


@pytest.fixture()
def store_with_curve(tmp_path):
    """A store holding one (gamma 2.2) curve, id 1, for camera ``P``."""
    store = tmp_path / "s.sqlite"
    z = np.maximum(np.arange(256), 0.5) / 255.0
    curve = ResponseCurve(inverse=np.tile(z**2.2, (3, 1)), method="test", residual=0.0,
                          unconstrained=np.zeros((3, 256), bool))
    with CalibrationStore(store) as st:
        st.add_curve(CameraKey.parse("P"), curve)
    return store


def run(capfd, argv):
    """``hdrcap ARGV`` in-process; stderr captured at the file-descriptor level (libjpeg/libpng print there)."""
    code = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return code, out, err


def digest(*paths: Path) -> dict[str, str | None]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None for p in paths}


def store_rows(store: Path):
    if not store.exists():
        return None
    db = sqlite3.connect(store)
    try:
        return db.execute("SELECT id FROM curves").fetchall(), db.execute("SELECT id FROM models").fetchall()
    finally:
        db.close()


def leftovers(folder: Path) -> list[str]:
    """Temporary files a failed write could leave (``.NAME.XXXX.tmp.EXT``, ``.NAME.XXXX.tmp``)."""
    return sorted(p.name for p in folder.rglob("*") if ".tmp" in p.name)


def assert_user_error(code, err, *fragments):
    assert code == EXIT_USAGE, err
    assert err.startswith("hdrcap: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for f in fragments:
        assert str(f) in err, err


# -- 1. outputs never overwrite an input or the store ------------------------------------------------


def test_curves_export_onto_the_store_is_refused(tmp_path, capfd, store_with_curve):
    store = store_with_curve
    with CalibrationStore(store) as st:  # WAL mode: -wal and -shm exist while a connection is open
        st.list_curves()
    before = digest(store)
    for target, extra in ((store, []), (store, ["--format", "json"]), (Path(f"{store}-wal"), ["--format", "csv"]),
                          (Path(f"{store}-shm"), ["--format", "json"])):
        code, _, err = run(capfd, ["curves", "--store", store, "export", "1", "-o", target, *extra])
        assert_user_error(code, err, target.name)
    assert digest(store) == before and store_rows(store) == ([(1,)], [])
    # through a second name for the same file (a hard link) too
    link = tmp_path / "alias.json"
    os.link(store, link)
    code, _, err = run(capfd, ["curves", "--store", store, "export", "1", "-o", link])
    assert_user_error(code, err, "alias.json", "calibration store")
    assert digest(store) == before


def test_merge_preview_onto_an_input_frame_is_refused(tmp_path, capfd, bracket):
    paths, times = bracket
    before = digest(*paths)
    out = tmp_path / "pv.exr"
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--preview", paths[0], "-o", out])
    assert_user_error(code, err, "--preview", "f0.png", "input frame")
    assert digest(*paths) == before and not out.exists() and not leftovers(tmp_path)


def test_merge_output_linked_to_an_input_or_the_preview_is_refused(tmp_path, capfd, bracket):
    paths, times = bracket
    before = digest(*paths)
    alias = tmp_path / "alias.exr"
    os.link(paths[1], alias)  # the same inode under an .exr name
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "-o", alias])
    assert_user_error(code, err, "-o", "alias.exr", "input frame")
    # -o and --preview naming one file
    (tmp_path / "x.exr").write_bytes(b"old")
    os.link(tmp_path / "x.exr", tmp_path / "x.jpg")
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--preview", tmp_path / "x.jpg",
                               "-o", tmp_path / "x.exr"])
    assert_user_error(code, err, "--preview", "x.jpg", "also the -o output")
    assert (tmp_path / "x.exr").read_bytes() == b"old"
    assert digest(*paths) == before and not leftovers(tmp_path)


def test_calibrate_plot_onto_an_input_is_refused_and_stores_nothing(tmp_path, capfd, bracket):
    paths, times = bracket
    store = tmp_path / "s.sqlite"
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.full((H, W), 255, np.uint8))
    before = digest(*paths, mask)
    for plot in (paths[2], mask):
        code, _, err = run(capfd, ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P",
                                   "--mask", mask, "--plot", plot, "--store", store])
        assert_user_error(code, err, "--plot", plot.name, "input")
    assert digest(*paths, mask) == before and store_rows(store) is None


def test_store_that_is_an_input_is_refused(tmp_path, capfd, bracket):
    paths, times = bracket
    before = digest(*paths)
    code, _, err = run(capfd, ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P",
                               "--store", paths[0]])
    assert_user_error(code, err, "--store", "f0.png", "input frame")
    assert digest(*paths) == before


def test_tonemap_output_that_is_its_input_or_a_folder_is_refused(tmp_path, capfd):
    src = write_radiance(tmp_path / "in.exr", np.full((8, 8, 3), 0.5, np.float32))
    (tmp_path / "same.jpg").symlink_to(src)
    (tmp_path / "dir.jpg").mkdir()
    before = digest(src)
    code, _, err = run(capfd, ["tonemap", src, "-o", tmp_path / "same.jpg"])
    assert_user_error(code, err, "same.jpg", "input")
    code, _, err = run(capfd, ["tonemap", src, "-o", tmp_path / "dir.jpg"])
    assert_user_error(code, err, "-o", "dir.jpg", "is a folder")
    assert digest(src) == before and (tmp_path / "dir.jpg").is_dir() and not list((tmp_path / "dir.jpg").iterdir())
    assert not leftovers(tmp_path)


# -- 2. truncated frames -----------------------------------------------------------------------------


def _jpeg(pixels, **params) -> bytes:
    flags = [cv2.IMWRITE_JPEG_QUALITY, 95] + sum(([getattr(cv2, k), v] for k, v in params.items()), [])
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR), flags)
    assert ok
    return buf.tobytes()


@pytest.fixture()
def jpeg_bracket(tmp_path, sim_bracket):
    return _written_bracket(tmp_path, sim_bracket, "j{}.jpg", _jpeg)


@pytest.mark.parametrize("command", ["merge", "align", "calibrate"])
def test_truncated_jpeg_is_refused_without_decoder_noise(tmp_path, capfd, jpeg_bracket, command):
    paths, times = jpeg_bracket
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) * 2 // 3])
    store, out = tmp_path / "s.sqlite", tmp_path / "o.exr"
    argv = {"merge": ["merge", *paths, "--times", *times, "-o", out],
            "align": ["align", *paths],
            "calibrate": ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P", "--store", store]}
    code, stdout, err = run(capfd, argv[command])
    # one line: libjpeg's "Premature end of JPEG file" never gets printed
    assert_user_error(code, err, "j1.jpg", "truncated JPEG")
    assert "Premature" not in err and not stdout
    assert not out.exists() and store_rows(store) is None and not leftovers(tmp_path)


def test_truncated_png_and_tiff_are_refused_without_decoder_noise(tmp_path, capfd, bracket):
    paths, times = bracket
    data = paths[2].read_bytes()
    paths[2].write_bytes(data[:-200])
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "-o", tmp_path / "o.exr"])
    assert_user_error(code, err, "f2.png", "truncated PNG")
    assert "libpng" not in err
    tif = tmp_path / "t.tif"
    cv2.imwrite(str(tif), cv2.imread(str(paths[0])))
    tif.write_bytes(tif.read_bytes()[:-300])
    code, _, err = run(capfd, ["align", paths[0], tif])
    assert_user_error(code, err, "t.tif", "truncated TIFF")
    assert "TIFF_Error" not in err


def _png(pixels) -> bytes:
    ok, buf = cv2.imencode(".png", pixels)
    assert ok
    return buf.tobytes()


def test_image_complete_skips_stray_bytes_between_jpeg_segments(tmp_path):
    """libjpeg decodes a JPEG with extraneous bytes before a marker (a warning): it is complete, not refused;
    cut before its end it is still incomplete."""
    from capture.frames import image_complete

    px = np.random.default_rng(2).integers(0, 256, (40, 50, 3), dtype=np.uint8)
    data = cv2.imencode(".jpg", px)[1].tobytes()
    seg = 4 + int.from_bytes(data[4:6], "big")  # end of the first segment after SOI (APP0)
    odd = data[:seg] + b"\x00\x00" + data[seg:]
    (tmp_path / "odd.jpg").write_bytes(odd)
    (tmp_path / "cut.jpg").write_bytes(odd[: len(odd) * 2 // 3])
    assert cv2.imread(str(tmp_path / "odd.jpg")) is not None
    assert image_complete(tmp_path / "odd.jpg")
    assert not image_complete(tmp_path / "cut.jpg")


def test_image_complete_follows_subifds_of_raw_like_tiffs(tmp_path):
    """Camera RAW files keep a thumbnail in IFD0 and the full image in a SubIFD (tag 330): a file cut in the
    full image's data is incomplete although IFD0's own strips are whole."""
    import tifffile

    from capture.frames import image_complete

    p = tmp_path / "sub.tif"
    with tifffile.TiffWriter(p) as tw:
        tw.write(np.zeros((8, 8, 3), np.uint8), subifds=1, subfiletype=1)  # IFD0: the thumbnail
        tw.write(np.random.default_rng(3).integers(0, 4095, (200, 300), dtype=np.uint16), subfiletype=0)
    data = p.read_bytes()
    (tmp_path / "cut.tif").write_bytes(data[: len(data) // 2])
    assert image_complete(p)
    assert not image_complete(tmp_path / "cut.tif")


def test_image_complete(tmp_path):
    from capture.frames import image_complete

    rng = np.random.default_rng(1)
    px = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)

    def check(name: str, data: bytes) -> bool:
        p = tmp_path / name
        p.write_bytes(data)
        return image_complete(p)

    jpg, prog = _jpeg(px), _jpeg(px, IMWRITE_JPEG_PROGRESSIVE=1)
    assert check("a.jpg", jpg) and check("p.jpg", prog)
    assert check("pad.jpg", jpg + bytes(4096)) and check("padff.jpg", jpg + b"\xff" * 100)
    assert check("trailer.jpg", jpg + b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)  # motion photo
    for cut in (2, 40, len(jpg) // 2, len(jpg) - 2, len(jpg) - 1):
        assert not check("cut.jpg", jpg[:cut]), cut
        assert not check("cutpad.jpg", jpg[:cut] + bytes(1000)), cut  # pre-allocated, not yet written
    assert not check("pcut.jpg", prog[: len(prog) * 3 // 4])
    png = _png(px)
    assert check("a.png", png) and check("trail.png", png + b"junk")
    for cut in (8, 20, len(png) // 2, len(png) - 12, len(png) - 1):
        assert not check("cut.png", png[:cut]), cut
    ok, tif = cv2.imencode(".tif", px)
    tif = tif.tobytes()
    assert check("a.tif", tif) and not check("cut.tif", tif[: len(tif) // 2])
    assert not check("cutifd.tif", tif[:-6])
    # other files: exist, are files and not empty
    assert check("x.cr3", b"\x00\x00\x00\x18ftypcrx ") and not check("empty.jpg", b"")
    assert not image_complete(tmp_path / "missing.jpg") and not image_complete(tmp_path)


# -- 3. unwritable outputs -----------------------------------------------------------------------------


def test_output_folder_not_writable_is_refused_before_work(tmp_path, capfd, bracket, store_with_curve, monkeypatch):
    paths, times = bracket
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == ro else real_access(p, mode, **kw))
    src = write_radiance(tmp_path / "in.exr", np.full((8, 8, 3), 0.5, np.float32))
    for argv, option in (
        (["merge", *paths, "--times", *times, "-o", ro / "o.exr"], "-o"),
        (["merge", *paths, "--times", *times, "--preview", ro / "p.jpg", "-o", tmp_path / "o.exr"], "--preview"),
        (["tonemap", src, "-o", ro / "x.jpg"], "-o"),
        (["curves", "--store", store_with_curve, "export", "1", "-o", ro / "c.json"], "-o"),
        (["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P", "--store", tmp_path / "s2.sqlite",
          "--plot", ro / "c.png"], "--plot"),
    ):
        code, _, err = run(capfd, argv)
        assert_user_error(code, err, option, "ro", "not writable")
    assert not list(ro.iterdir()) and not (tmp_path / "o.exr").exists() and store_rows(tmp_path / "s2.sqlite") is None


def test_output_write_failure_is_one_line_and_leaves_no_temp(tmp_path, capfd, bracket, store_with_curve,
                                                             monkeypatch):
    """Past the up-front check (e.g. permissions the check cannot see): the OS error names the output."""
    paths, times = bracket
    src = write_radiance(tmp_path / "in.exr", np.full((8, 8, 3), 0.5, np.float32))

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    for argv, name in (
        (["merge", *paths, "--times", *times, "-o", tmp_path / "o.exr"], "o.exr"),
        (["tonemap", src, "-o", tmp_path / "x.jpg"], "x.jpg"),
        (["curves", "--store", store_with_curve, "export", "1", "-o", tmp_path / "c.json"], "c.json"),
        (["curves", "--store", store_with_curve, "export", "1", "-o", tmp_path / "c.csv"], "c.csv"),
    ):
        code, _, err = run(capfd, argv)
        assert_user_error(code, err, name, "Permission denied")
        assert not (tmp_path / name).exists()
    assert not leftovers(tmp_path)


def test_rename_failure_removes_the_temporary(tmp_path, capfd, monkeypatch):
    src = write_radiance(tmp_path / "in.exr", np.full((8, 8, 3), 0.5, np.float32))

    def busy(a, b):
        raise OSError(16, "Device or resource busy")

    monkeypatch.setattr(os, "replace", busy)
    code, _, err = run(capfd, ["tonemap", src, "-o", tmp_path / "x.jpg"])
    assert_user_error(code, err, "x.jpg", "Device or resource busy")
    assert not (tmp_path / "x.jpg").exists() and not leftovers(tmp_path)


# -- 4. the merge preview ------------------------------------------------------------------------------


@pytest.mark.parametrize("preview, fragment", [("nodir/p.jpg", "does not exist"), ("p.txt", "unsupported output format"),
                                               ("pv.exr", "unsupported output format")])
def test_bad_preview_is_refused_before_merging(tmp_path, capfd, bracket, preview, fragment):
    paths, times = bracket
    out = tmp_path / "pv.exr"
    code, stdout, err = run(capfd, ["merge", *paths, "--times", *times, "--preview", tmp_path / preview, "-o", out])
    assert_user_error(code, err, "--preview", Path(preview).name, fragment)
    assert not out.exists() and not stdout and not leftovers(tmp_path)


def test_preview_that_fails_to_encode_leaves_neither_file(tmp_path, capfd, bracket, monkeypatch):
    paths, times = bracket
    out, pv = tmp_path / "o.exr", tmp_path / "p.jpg"
    out.write_bytes(b"previous map")
    # the .exr goes through OpenEXR, the preview through OpenCV's imencode (capture.outputs.encode_preview)
    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: (False, None))
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--preview", pv, "-o", out])
    assert_user_error(code, err, "p.jpg", "could not encode the preview")
    assert out.read_bytes() == b"previous map" and not pv.exists() and not leftovers(tmp_path)


# -- 5. calibrate --plot -------------------------------------------------------------------------------


def test_plot_in_a_missing_folder_stores_nothing_on_any_retry(tmp_path, capfd, bracket):
    paths, times = bracket
    store = tmp_path / "s.sqlite"
    with CalibrationStore(store):
        pass
    for _ in range(2):
        code, _, err = run(capfd, ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P",
                                   "--store", store, "--plot", tmp_path / "nodir" / "c.png"])
        assert_user_error(code, err, "--plot", "c.png", "does not exist")
    assert store_rows(store) == ([], [])


def test_plot_that_fails_to_render_stores_nothing(tmp_path, capfd, bracket, monkeypatch):
    from matplotlib.figure import Figure

    paths, times = bracket
    store = tmp_path / "s.sqlite"

    def full(self, *a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", full)
    code, _, err = run(capfd, ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P",
                               "--store", store, "--plot", tmp_path / "c.png"])
    assert_user_error(code, err, "--plot", "c.png", "No space left on device")
    assert store_rows(store) is None and not (tmp_path / "c.png").exists() and not leftovers(tmp_path)


def test_plot_and_store_are_both_written(tmp_path, capfd, bracket):
    paths, times = bracket
    store, plot = tmp_path / "s.sqlite", tmp_path / "c.png"
    code, out, err = run(capfd, ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P",
                                 "--store", store, "--plot", plot])
    assert code == EXIT_OK, err
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and store_rows(store)[0] == [(1,)]
    assert f"wrote {plot}" in out and not leftovers(tmp_path)


# -- 6, 7. --curve files -------------------------------------------------------------------------------


def test_exported_json_curve_is_accepted_by_merge_and_calibrate_flat(tmp_path, capfd, bracket, store_with_curve):
    paths, times = bracket
    with CalibrationStore(store_with_curve, readonly=True) as st:
        js = export_curve(st.get_curve(1), tmp_path / "c1.json")
    out = tmp_path / "o.exr"
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--curve", js, "-o", out])
    assert code == EXIT_OK, err
    assert read_radiance(out)[1]["curve"] == str(js)
    flats = []
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (W / 2) ** 2
    for k in range(2):
        p = tmp_path / f"flat{k}.png"
        cv2.imwrite(str(p), np.repeat((180 * (1 - 0.2 * r2))[..., None], 3, axis=2).astype(np.uint8))
        flats.append(p)
    store = tmp_path / "flat.sqlite"
    code, out_text, err = run(capfd, ["calibrate-flat", "--from", *flats, "--camera-id", "P", "--curve", js,
                                      "--store", store])
    assert code == EXIT_OK, err
    assert "stored vignetting model 1" in out_text


def _bad_curve_files(tmp_path: Path) -> dict[str, Path]:
    files = {}
    files["zero.npy"] = tmp_path / "zero.npy"
    files["zero.npy"].write_bytes(b"")
    files["str.npy"] = tmp_path / "str.npy"
    np.save(files["str.npy"], np.full((3, 256), "a"))
    files["cplx.npy"] = tmp_path / "cplx.npy"
    np.save(files["cplx.npy"], np.tile(np.linspace(0.01, 2, 256), (3, 1)) + 1j)
    files["binary.csv"] = tmp_path / "binary.csv"
    files["binary.csv"].write_bytes(b"\xff\xfe\x00\x01")
    files["trunc.json"] = tmp_path / "trunc.json"
    files["trunc.json"].write_text('{"format": "hdrcap-resp')
    files["folder.json"] = tmp_path / "folder.json"
    files["folder.json"].mkdir()
    files["missing.csv"] = tmp_path / "missing.csv"
    return files


@pytest.mark.parametrize("name", ["zero.npy", "str.npy", "cplx.npy", "binary.csv", "trunc.json", "folder.json",
                                  "missing.csv"])
def test_unreadable_curve_file_is_one_line_naming_it(tmp_path, capfd, bracket, name):
    paths, times = bracket
    bad = _bad_curve_files(tmp_path)[name]
    out = tmp_path / "o.exr"
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--curve", bad, "-o", out])
    assert_user_error(code, err, "--curve", name)
    assert not out.exists() and "Warning" not in err
    code, _, err = run(capfd, ["calibrate-flat", "--from", *paths, "--camera-id", "P", "--curve", bad,
                               "--store", tmp_path / "s.sqlite"])
    assert_user_error(code, err, "--curve", name)
    assert store_rows(tmp_path / "s.sqlite") is None


# -- 9, 10. options and frames whose values cannot be used ---------------------------------------------


@pytest.mark.parametrize("times, fragment", [(["1e300", "1e-300", "1"], "outside"), (["1e30", "1e29", "1e28"], "outside"),
                                             (["1e-8", "1e-5", "2e4"], "stops")])
def test_times_a_float32_merge_cannot_hold_are_refused(tmp_path, capfd, bracket, times, fragment):
    paths, _ = bracket
    out, store = tmp_path / "o.exr", tmp_path / "s.sqlite"
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "-o", out])
    assert_user_error(code, err, "--times", fragment)
    code, _, err = run(capfd, ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P", "--store", store])
    assert_user_error(code, err, "--times", fragment)
    assert not out.exists() and store_rows(store) is None


def test_long_times_within_bounds_give_a_map_not_zeros(tmp_path, capfd, bracket):
    """Radiances far below half float's range are written as float32 instead of flushed to zero."""
    paths, times = bracket
    out = tmp_path / "o.exr"
    long_times = [repr(float(t) * 1e9) for t in times]  # the bracket's ratios, at 1e7 .. 1e8 s
    code, _, err = run(capfd, ["merge", *paths, "--times", *long_times, "--no-align", "-o", out])
    assert code == EXIT_OK, err
    rad, _ = read_radiance(out)
    assert np.isfinite(rad).all() and np.count_nonzero(rad) > 0.99 * rad.size


def test_daemon_config_that_is_not_text_names_it(tmp_path, capfd, bracket):
    paths, _ = bracket
    code, _, err = run(capfd, ["daemon", "--config", paths[0], "--out", tmp_path / "out", "--brackets", "1"])
    assert_user_error(code, err, "--config", "f0.png", "not a TOML file")
    assert not (tmp_path / "out").exists()


def test_grey_frame_among_colour_frames_is_named(tmp_path, capfd, bracket):
    paths, times = bracket
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), cv2.imread(str(paths[1]), cv2.IMREAD_GRAYSCALE))
    out = tmp_path / "o.exr"
    code, _, err = run(capfd, ["merge", paths[0], grey, paths[2], "--times", *times, "-o", out])
    assert_user_error(code, err, "grey.png: greyscale", "f0.png is colour")
    code, _, err = run(capfd, ["align", paths[0], grey])  # a tie: the first frame's kind wins
    assert_user_error(code, err, "grey.png: greyscale")
    assert not out.exists()


@pytest.mark.parametrize("option", [["--key", "inf"], ["--key", "nan"], ["--key", "-1"], ["--white", "0"],
                                    ["--operator", "drago", "--bias", "1"], ["--operator", "durand", "--contrast", "1"],
                                    ["--operator", "durand", "--sigma-range", "inf"],
                                    ["--operator", "reinhard-local", "--phi=-inf"]])
def test_tonemap_option_out_of_range_is_refused(tmp_path, capfd, option):
    src = write_radiance(tmp_path / "in.exr", np.full((8, 8, 3), 0.5, np.float32))
    out = tmp_path / "t.jpg"
    code, _, err = run(capfd, ["tonemap", src, "-o", out, *option])
    assert_user_error(code, err, option[-2] if "=" not in option[-1] else option[-1].split("=")[0])
    assert not out.exists() and not leftovers(tmp_path)


@pytest.mark.parametrize("luminance", ["1e300", "1e-300"])
def test_absolute_scale_beyond_float32_is_refused(tmp_path, capfd, luminance):
    src = write_radiance(tmp_path / "rel.exr", np.full((16, 16, 3), 2.0, np.float32))
    store = tmp_path / "s.sqlite"
    code, _, err = run(capfd, ["calibrate-absolute", "--from", src, "--region", "0,0,8,8", "--luminance", luminance,
                               "--camera-id", "A", "--store", store])
    assert_user_error(code, err, "--luminance", "float32")
    assert store_rows(store) is None
    code, _, err = run(capfd, ["calibrate-absolute", "--from", src, "--region", "0,0,8,8", "--luminance", "200",
                               "--camera-id", "A", "--store", store])
    assert code == EXIT_OK, err
    assert store_rows(store) == ([], [(1,)])


def test_messages_spanning_lines_are_joined(tmp_path, capfd, bracket, monkeypatch):
    """Whatever a command raises, the CLI prints one line."""

    def boom(*a, **k):
        raise ValueError("first line\nsecond line")

    monkeypatch.setattr(sys.modules["merge_cl.align"], "align_mtb", boom)
    paths, _ = bracket
    code, _, err = run(capfd, ["align", *paths])
    assert_user_error(code, err, "f0.png, f1.png, f2.png: cannot align: first line second line")


def test_cli_joins_a_message_that_spans_lines(capfd, monkeypatch):
    import capture.commands.cameras as cameras_cmd

    def boom():
        raise ValueError("first line\nsecond line")

    monkeypatch.setattr(cameras_cmd, "list_cameras", boom)
    code, _, err = run(capfd, ["cameras"])
    assert_user_error(code, err, "first line second line")


def test_merge_refuses_options_that_would_be_ignored(tmp_path, capfd, bracket):
    """--reference without alignment, and --lens/--aperture/--iso without --flat-field or --units, used to be
    accepted and do nothing: the user asked for something the file does not have."""
    paths, times = bracket
    out = tmp_path / "o.exr"
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--no-align", "--reference", "0", "-o", out])
    assert code == EXIT_USAGE and "--reference 0" in err and "--no-align" in err and not out.exists()
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--lens", "50mm", "--iso", "400", "-o", out])
    assert code == EXIT_USAGE and "--lens --iso" in err and "--flat-field" in err and not out.exists()
    assert len(err.strip().splitlines()) == 1


def test_merge_records_the_camera_id_whose_calibration_it_used(tmp_path, capfd, bracket, store_with_curve):
    """PNG frames carry no EXIF identity: the map's camera attribute names the --camera-id (it said 'unknown')."""
    paths, times = bracket
    out = tmp_path / "o.exr"
    code, _, err = run(capfd, ["merge", *paths, "--times", *times, "--camera-id", "P", "--store", store_with_curve,
                               "-o", out])
    assert code == EXIT_OK, err
    assert read_radiance(out)[1]["camera"] == "P"
