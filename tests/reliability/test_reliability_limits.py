"""Inputs that cannot eat memory (issue 16, case 4): image sizes read from the header and refused before
decoding (``HDRCAP_MAX_PIXELS``), frame counts refused before any file is read.

The commands run as subprocesses, so that the test sees their real stderr (no OpenCV traceback) and their
own peak memory (the child's VmHWM: a property of the work done, not of the machine's load).
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from capture.limits import DEFAULT_MAX_PIXELS, header_size, max_pixels, pixels_refused
from daemon_harness import patience

ROOT = Path(__file__).resolve().parents[2]


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)


def _png_claiming(w: int, h: int) -> bytes:
    """A well-formed PNG whose IHDR claims w×h (8-bit RGB) over a tiny compressed stream."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + _png_chunk(b"IEND", b""))


def _jpeg_claiming(w: int, h: int) -> bytes:
    """A real 64×48 JPEG whose SOF0 is rewritten to claim w×h."""
    data = bytearray(cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))[1].tobytes())
    sof = data.find(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", h, w)
    return bytes(data)


# The peak is VmHWM, this process image's own high-water mark: getrusage's ru_maxrss keeps the largest RSS
# across execve, so a child forked from a large test process would report the parent's size.
_MEASURED = ("import runpy, sys\n"
             "out = sys.argv.pop()\n"
             "try:\n"
             "    sys.argv[0] = 'hdrcap'\n"
             "    runpy.run_module('capture.cli', run_name='__main__')\n"
             "finally:\n"
             "    hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')][0].split()[1]\n"
             "    open(out, 'w').write(hwm)\n")


def _cli(*argv: object, env: dict[str, str] | None = None, rss_file: Path | None = None) -> tuple[int, str, int]:
    """``hdrcap ARGV`` in a subprocess: (exit code, stderr, its own peak RSS in MB when ``rss_file`` is given)."""
    e = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    cmd = [sys.executable, "-m", "capture.cli", *map(str, argv)] if rss_file is None else \
        [sys.executable, "-c", _MEASURED, *map(str, argv), str(rss_file)]
    p = subprocess.run(cmd, cwd=ROOT, env=e, capture_output=True, text=True, timeout=patience(300))
    peak = int(rss_file.read_text()) // 1024 if rss_file is not None else 0
    return p.returncode, p.stderr, peak


def _argv(command: str, paths: list[Path], tmp: Path) -> list[object]:
    times = ["1/250", "1/60", "1/15", "1/4"][:len(paths)] if len(paths) <= 4 else \
        [f"1/{2 ** (i % 12 + 1)}" for i in range(len(paths))]
    store = tmp / "s.sqlite"
    return {"merge": ["merge", *paths, "--times", *times, "-o", tmp / "o.exr"],
            "align": ["align", *paths],
            "calibrate": ["calibrate", "--from", *paths, "--times", *times, "--camera-id", "P", "--store", store],
            "calibrate-flat": ["calibrate-flat", "--from", *paths, "--camera-id", "P", "--store", store]}[command]


COMMANDS = ["merge", "align", "calibrate", "calibrate-flat"]


# Every command and both decoders in the unit tests; the rest of the grid (one subprocess each) is `slow`.
_COVERING = {("png", "merge"), ("jpeg", "align"), ("png", "calibrate"), ("jpeg", "calibrate-flat")}


@pytest.mark.parametrize("kind, command", [
    pytest.param(k, c, marks=() if (k, c) in _COVERING else pytest.mark.slow)
    for k in ("png", "jpeg") for c in COMMANDS])
def test_a_header_claiming_a_huge_image_is_one_line_before_decoding(tmp_path, command, kind):
    bomb = _png_claiming(100_000, 100_000) if kind == "png" else _jpeg_claiming(65_500, 65_500)
    good = cv2.imencode(f".{'png' if kind == 'png' else 'jpg'}", np.full((48, 64, 3), 90, np.uint8))[1].tobytes()
    paths = [tmp_path / f"f{i}.{kind}" for i in range(3)]
    for i, p in enumerate(paths):
        p.write_bytes(bomb if i == 1 else good)
    code, err, _ = _cli(*_argv(command, paths, tmp_path))
    assert code != 0
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and "cv2.error" not in err, err
    assert str(paths[1]) in err and "HDRCAP_MAX_PIXELS" in err
    assert not (tmp_path / "o.exr").exists() and not (tmp_path / "s.sqlite").exists()


@pytest.mark.slow  # two subprocesses, one decoding two 12 MP frames to measure its peak memory
def test_a_small_file_that_decodes_large_is_refused_by_the_limit_before_decoding(tmp_path):
    big = cv2.imencode(".png", np.zeros((3000, 4000, 3), np.uint8))[1].tobytes()  # 12 MP of zeros: ~35 kB
    assert len(big) < 200_000
    paths = [tmp_path / f"f{i}.png" for i in range(3)]
    for p in paths:
        p.write_bytes(big)
    code, err, peak_mb = _cli(*_argv("merge", paths, tmp_path), env={"HDRCAP_MAX_PIXELS": "1000000"},
                              rss_file=tmp_path / "rss")
    assert code != 0 and "4000×3000" in err and "12.0 MP" in err and "Traceback" not in err, err
    _, _, decoded_mb = _cli("align", paths[0], paths[0], rss_file=tmp_path / "rss")  # the same frames, decoded
    assert peak_mb + 60 < decoded_mb, (peak_mb, decoded_mb)  # 36 MB a frame, 3 frames: never decoded


def test_frame_counts_are_refused_before_any_frame_is_read(tmp_path):
    frame = cv2.imencode(".png", np.random.default_rng(1).integers(0, 255, (48, 64, 3), np.uint8))[1].tobytes()
    paths = []
    for i in range(1000):
        p = tmp_path / f"f{i:04d}.png"
        p.write_bytes(frame)
        paths.append(p)
    for command in ("merge", "align", "calibrate"):
        code, err, _ = _cli(*_argv(command, paths, tmp_path))
        assert code != 0 and "at most 32 frames" in err and "before reading" in err, (command, err)
        assert len(err.strip().splitlines()) == 1


def test_max_pixels_setting():
    assert DEFAULT_MAX_PIXELS > 100_000_000
    os.environ.pop("HDRCAP_MAX_PIXELS", None)
    assert max_pixels() == DEFAULT_MAX_PIXELS
    for bad in ("many", "0", "-5"):
        os.environ["HDRCAP_MAX_PIXELS"] = bad
        try:
            with pytest.raises(ValueError, match="HDRCAP_MAX_PIXELS"):
                max_pixels()
        finally:
            del os.environ["HDRCAP_MAX_PIXELS"]
    assert pixels_refused(_png_claiming(20_000, 20_000)) and pixels_refused(_png_claiming(10_000, 10_000)) is None


@settings(max_examples=40, deadline=None)
@given(w=st.integers(1, 300), h=st.integers(1, 300), ext=st.sampled_from([".png", ".jpg", ".tiff"]),
       grey=st.booleans())
def test_header_size_agrees_with_the_decoder(w, h, ext, grey):
    img = np.zeros((h, w) if grey else (h, w, 3), np.uint8)
    data = cv2.imencode(ext, img)[1].tobytes()
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert header_size(data) == (decoded.shape[1], decoded.shape[0])


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_header_size_never_raises_on_garbage(data):
    for prefix in (b"", b"\xff\xd8", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*"):
        got = header_size(prefix + data)
        assert got is None or (len(got) == 2 and all(isinstance(v, int) and v >= 0 for v in got))


def _bracket_pngs(tmp: Path, n: int, w: int, h: int) -> tuple[list[Path], list[str]]:
    """``n`` 8-bit frames of one smooth scene (four decades of radiance), a third of a stop apart, and their
    times: a bracket every stage takes (alignment, curve recovery, the exposure check, the noise fit)."""
    yy, xx = np.mgrid[0:h, 0:w]
    radiance = 10 ** (-1 + 4 * xx / w) * (1 + 0.3 * np.sin(yy / 7.0))
    rng = np.random.default_rng(0)
    paths, times = [], []
    for i in range(n):
        t = 2.0 ** (-i / 3)
        code = np.clip((radiance * t / 10) ** (1 / 2.2), 0, 1)[..., None].repeat(3, 2) * 255
        p = tmp / f"b{n}_{i:02d}.png"
        cv2.imwrite(str(p), np.clip(np.rint(code + rng.normal(0, 1, code.shape)), 0, 255).astype(np.uint8))
        paths.append(p)
        times.append(repr(t))
    return paths, times


@pytest.mark.slow  # four merges of up to 32 frames in fresh processes: about 45 s
def test_merge_peak_memory_grows_with_the_frames_bytes_not_faster(tmp_path):
    """Peak RSS (the child's VmHWM) of ``hdrcap merge`` with 32 frames against 4 frames of the same size.

    What may grow with the frame count: the decoded frames themselves (28 more, 1 x their bytes), one float32
    frame-sized buffer (4 x a frame's bytes), and the curve fit's sample system, which depends on the frame
    count but not on the frame size: per channel about 6 arrays of N x P float64 (P frames, N = 512 bracket
    rows + 512 per pair of neighbouring exposures). Anything kept per frame beyond its bytes (a float copy
    of each frame: 4 x; the fit's N x P x P outer products: 50 MB per channel at 32 frames) breaks the bound.
    """
    w, h = 640, 480
    frame_bytes = w * h * 3
    small, t_small = _bracket_pngs(tmp_path, 4, w, h)
    large, t_large = _bracket_pngs(tmp_path, 32, w, h)
    rss = tmp_path / "rss"
    # the kernel cache first: the merge kernel is built per frame count (-DNFRAMES), and PoCL's compiler
    # holds well over 100 MB while it builds, so a cold cache would measure the compiler, not the merge
    for paths, times in ((small, t_small), (large, t_large)):
        warm = _cli("merge", *paths, "--times", *times, "-o", tmp_path / "w.exr")
        assert warm[0] == 0, warm[1]
    peaks = {}
    for n, paths, times in ((4, small, t_small), (32, large, t_large)):
        code, err, peaks[n] = _cli("merge", *paths, "--times", *times, "-o", tmp_path / f"o{n}.exr", rss_file=rss)
        assert code == 0, err
    fit_bytes = 6 * (512 + 31 * 512) * 32 * 8
    allowed = (28 * frame_bytes + 4 * frame_bytes + fit_bytes) / 2**20
    k = allowed / (28 * frame_bytes / 2**20)
    assert peaks[32] - peaks[4] <= allowed, (peaks, f"allowed {allowed:.0f} MB = {k:.2f} x the 28 frames' bytes")
