"""What ``hdrcap merge`` and the daemon do to be fast must not change what they write: the preview bytes
encoded in memory are OpenCV's ``imwrite`` file, frames read while the caller works are the frames read
at once (errors included), and ``capture.cli`` loads no OpenCL modules before a command needs them."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from capture.frames import FrameReadError, read_bracket_files, start_reading
from capture.outputs import encode_preview, stage_encoded, stage_preview
from capture.radiance_io import commit_staged


@pytest.mark.parametrize("suffix,quality", [(".jpg", 92), (".jpeg", 70), (".png", 92)])
def test_preview_encoded_in_memory_is_the_file_imwrite_writes(tmp_path, suffix, quality):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (97, 131, 3), dtype=np.uint8)
    rgb[10:40, 20:90] = (250, 20, 5)  # flat areas and edges, as a tone-mapped preview has
    ref = tmp_path / f"ref{suffix}"
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if suffix != ".png" else []
    assert cv2.imwrite(str(ref), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    data = encode_preview(rgb, suffix, quality)
    assert data == ref.read_bytes()
    out = tmp_path / f"out{suffix}"
    commit_staged([(stage_encoded(out, data), out)])
    assert out.read_bytes() == ref.read_bytes()
    staged = tmp_path / f"staged{suffix}"
    commit_staged([(stage_preview(staged, rgb, quality), staged)])
    assert staged.read_bytes() == ref.read_bytes()


def test_encode_preview_refuses_what_stage_preview_refuses(tmp_path):
    with pytest.raises(ValueError, match="H×W×3 uint8"):
        encode_preview(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="unsupported preview format '.gif'"):
        encode_preview(np.zeros((4, 4, 3), np.uint8), ".gif")
    assert list(tmp_path.iterdir()) == []


def _frames(tmp_path, n=3, bad=None):
    rng = np.random.default_rng(5)
    paths = []
    for i in range(n):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), rng.integers(0, 256, (40, 50, 3), dtype=np.uint8))
        if i == bad:
            p.write_bytes(p.read_bytes()[:60])  # cut off: refused before decoding
        paths.append(p)
    return paths


def test_frames_read_in_the_background_are_the_frames_read_at_once(tmp_path):
    paths = _frames(tmp_path)
    now = read_bracket_files(paths)
    later = start_reading(paths)()
    assert [f.path for f in later] == paths
    for a, b in zip(now, later):
        np.testing.assert_array_equal(a.pixels, b.pixels)


def test_background_read_raises_the_first_bad_frame_in_order_and_checks_the_count_at_once(tmp_path):
    paths = _frames(tmp_path, 4, bad=1)
    finish = start_reading(paths)  # the bad frame is only found when the caller waits
    with pytest.raises(FrameReadError, match="f1.png: truncated PNG"):
        finish()
    with pytest.raises(FrameReadError, match="at most 3 frames"):
        start_reading(paths, max_frames=3)
    with pytest.raises(FrameReadError, match="1 frame given"):
        start_reading(paths[:1])


def test_a_command_without_opencl_work_loads_no_opencl_module(tmp_path):
    """``hdrcap curves list`` needs no device: neither the CLI nor the device choice loads pyopencl or the
    kernels' modules for it (they cost a merge a third of a second before its frames could decode)."""
    code = ("import sys; from capture.cli import main; "
            f"rc = main(['curves', 'list', '--store', {str(tmp_path / 's.sqlite')!r}]); "
            "print(rc, sorted(m for m in ('pyopencl', 'merge_cl.align', 'merge_cl.merge', 'capture.pipeline') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1].endswith(" []")
