"""Command-line errors: one clear line, a non-zero exit, no traceback, no partial output."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.cli import EXIT_CAMERA, EXIT_OK, EXIT_USAGE, main


@pytest.fixture()
def frames(tmp_path, sim_bracket):
    _, br = sim_bracket(count=3, ev_step=2.0, width=160, height=120)
    paths = []
    for i, f in enumerate(br.frames):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    return paths, [repr(float(t)) for t in br.times_s]


def run(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    return code, err


def _no_outputs(folder):
    return [p.name for p in folder.iterdir() if p.suffix in (".exr", ".hdr", ".pfm") or ".tmp" in p.name]


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda p, t: (p[:1], t[:1]), "at least 2 frames"),
        (lambda p, t: (p, t[:2]), "--times gives 2 values for 3 frames"),
        (lambda p, t: (p, [t[0], t[0], t[2]]), "duplicates"),
        (lambda p, t: (p, [t[0], "0", t[2]]), "--times"),
        (lambda p, t: (p, [t[0], "fast", t[2]]), "--times"),
        (lambda p, t: (p[:2] + ["/nonexistent/x.png"], t), "x.png: no such file"),
        (lambda p, t: (p, None), "no EXIF ExposureTime"),
    ],
)
def test_bad_merge_input(tmp_path, capsys, frames, mutate, message):
    paths, times = mutate(*frames)
    argv = ["merge", *paths]
    if times is not None:
        argv += ["--times", *times]
    out = tmp_path / "out.exr"
    code, err = run(capsys, argv + ["-o", str(out)])
    assert code == EXIT_USAGE
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists() and not _no_outputs(tmp_path)


def test_mismatched_size_names_the_frame(tmp_path, capsys, frames):
    paths, times = frames
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10, 3), np.uint8))
    code, err = run(capsys, ["merge", paths[0], str(small), "--times", *times[:2], "-o", str(tmp_path / "o.exr")])
    assert code == EXIT_USAGE and "small.png: size 10×10 differs" in err


def test_unreadable_and_bad_extension(tmp_path, capsys, frames):
    paths, times = frames
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\xff\xd8 not really")
    code, err = run(capsys, ["merge", paths[0], str(junk), "--times", *times[:2], "-o", str(tmp_path / "o.exr")])
    # a JPEG start marker and then no marker up to the end: stray bytes are skipped (as libjpeg does), the end
    # of the file comes before the end-of-image marker
    assert code == EXIT_USAGE and "junk.jpg: truncated JPEG" in err
    code, err = run(capsys, ["merge", *paths, "--times", *times, "-o", str(tmp_path / "o.tif")])
    assert code == EXIT_USAGE and "unsupported output format" in err


def test_first_bad_frame_in_order_is_named(tmp_path, capsys, frames):
    """Frames are decoded in parallel; the error still names the first bad one in the order given
    (the second bad file is smaller, so it fails first in time)."""
    paths, times = frames
    big_bad = tmp_path / "first_bad.png"
    big_bad.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(4_000_000))
    small_bad = tmp_path / "second_bad.png"
    small_bad.write_bytes(b"junk")
    code, err = run(capsys, ["merge", paths[0], str(big_bad), str(small_bad), "--times", *times[:3],
                             "-o", str(tmp_path / "o.exr")])
    assert code == EXIT_USAGE and "first_bad.png: not a readable image" in err and "second_bad" not in err


@pytest.mark.parametrize("ext", [".exr", ".hdr", ".pfm"])
def test_merge_writes_each_format_and_preview(tmp_path, capsys, frames, ext):
    paths, times = frames
    out = tmp_path / f"o{ext}"
    code = main(["merge", *paths, "--times", *times, "--preview", str(tmp_path / "p.jpg"), "-o", str(out)])
    assert code == EXIT_OK
    assert out.is_file() and (tmp_path / "p.jpg").is_file()
    assert cv2.imread(str(tmp_path / "p.jpg")).shape == (120, 160, 3)


def test_bad_curve_file(tmp_path, capsys, frames):
    paths, times = frames
    curve = tmp_path / "c.csv"
    curve.write_text("code,r,g,b\n0,1,1,1\n")
    code, err = run(capsys, ["merge", *paths, "--times", *times, "--curve", str(curve), "-o", str(tmp_path / "o.exr")])
    assert code == EXIT_USAGE and "c.csv" in err


def test_camera_that_cannot_be_opened(tmp_path, capsys):
    code, err = run(capsys, ["daemon", "--camera", "nosuch://x", "--out", str(tmp_path), "--brackets", "1"])
    assert code == EXIT_CAMERA and "nosuch" in err
    code, err = run(capsys, ["daemon", "--camera", "sim://?scene=nope", "--out", str(tmp_path), "--brackets", "1"])
    assert code == EXIT_CAMERA and "nope" in err


def test_daemon_writes_dated_outputs(tmp_path, capsys):
    code = main(["daemon", "--camera", "sim://?scene=checker&width=160&height=120&shake=3",
                 "--out", str(tmp_path), "--brackets", "2", "--frames", "3", "--interval", "0"])
    assert code == EXIT_OK
    exrs = sorted(tmp_path.glob("*/*.exr"))
    jpgs = sorted(tmp_path.glob("*/*.jpg"))
    assert len(exrs) == 2 and len(jpgs) == 2
    assert all(p.name.startswith("hdrcap_SimCam_SIM-0000_") for p in exrs)
    assert not list(tmp_path.glob("*/.*tmp*"))
    printed = capsys.readouterr().out
    assert all(str(p) in printed for p in exrs)
