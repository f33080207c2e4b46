"""merge_cl.histogram: the OpenCL code histograms against np.bincount, on every path the kernel has."""

from __future__ import annotations

import numpy as np
import pytest

import merge_cl.histogram as hist_mod
from calib.sampling import bracket_cdfs, channel_histograms
from merge_cl.histogram import CHUNK, code_histograms


def bincount_reference(frames: list[np.ndarray]) -> np.ndarray:
    """(P, C, 256) by np.bincount, one channel at a time."""
    out = []
    for f in frames:
        f3 = f if f.ndim == 3 else f[:, :, None]
        out.append([np.bincount(f3[..., c].ravel(), minlength=256) for c in range(f3.shape[2])])
    return np.asarray(out, dtype=np.int64)


def smooth_frames(shape: tuple[int, ...], n: int, seed: int) -> list[np.ndarray]:
    """Frames with long runs of equal codes (flat and clipped areas: the sub-histograms' case) and noise."""
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        ramp = np.linspace(-60, 320, shape[1])[None, :] * (1 + 0.3 * k) + np.zeros(shape[:2])
        if len(shape) == 3:
            ramp = ramp[..., None] * np.array([1.0, 0.8, 1.2]) + rng.normal(0, 2, shape)
        else:
            ramp = ramp + rng.normal(0, 2, shape)
        frames.append(np.clip(np.round(ramp), 0, 255).astype(np.uint8))
    return frames


@pytest.mark.parametrize(
    "shape",
    [
        (1, 1, 3), (1, 5, 3), (3, 7, 3), (37, 53, 3),  # tails: fewer pixels than one 4-pixel step, odd counts
        (613, 451, 3),  # 276 463 pixels: two work-items, the second partial
        (1, 1), (3, 7), (613, 451),  # grey
    ],
)
def test_counts_equal_bincount(shape):
    frames = smooth_frames(shape, 3, seed=sum(shape))
    got = code_histograms(frames)
    np.testing.assert_array_equal(got, bincount_reference(frames))
    assert got.shape == (3, 1 if len(shape) == 2 else 3, 256)
    assert (got.sum(axis=2) == shape[0] * shape[1]).all()


def test_chunk_boundaries_count_each_pixel_once():
    # exactly k chunks, and one pixel more; all pixels one code, so a pixel counted twice or missed shows
    for npix in (CHUNK, 2 * CHUNK, 2 * CHUNK + 1):
        f = np.full((npix, 1, 3), 200, dtype=np.uint8)
        f[-1, 0] = (0, 255, 7)  # the last pixel, on the far side of the boundary
        h = code_histograms([f])[0]
        assert h[0, 200] == npix - 1 and h[0, 0] == 1
        assert h[1, 200] == npix - 1 and h[1, 255] == 1
        assert h[2, 200] == npix - 1 and h[2, 7] == 1
        assert h.sum() == 3 * npix


def test_read_only_and_strided_frames_are_counted_as_they_are():
    frames = smooth_frames((64, 96, 3), 1, seed=5) + smooth_frames((64, 192, 3), 1, seed=6)
    ro = frames[0].copy()
    ro.setflags(write=False)
    strided = frames[1][:, ::2]  # every other column: not contiguous
    assert not strided.flags.c_contiguous
    got = code_histograms([ro, strided])
    np.testing.assert_array_equal(got, bincount_reference([ro, strided]))


def test_host_path_gives_the_same_counts(monkeypatch):
    """A non-CPU device counts on the host (cv2.calcHist); the counts must not depend on the path."""
    frames = smooth_frames((101, 77, 3), 3, seed=8)
    kernel_counts = code_histograms(frames)

    class NotCpu:
        is_cpu = False

    monkeypatch.setattr(hist_mod, "runtime", lambda: NotCpu())
    np.testing.assert_array_equal(code_histograms(frames), kernel_counts)
    grey = [f[..., 1] for f in frames]
    np.testing.assert_array_equal(code_histograms(grey), bincount_reference(grey))


@pytest.mark.parametrize(
    ("frames", "message"),
    [
        ([], "at least one frame"),
        ([np.zeros((4, 4, 3), np.uint16)], "dtype uint16"),
        ([np.zeros((4, 4, 4), np.uint8)], "expected HxW or HxWx3"),
        ([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)], "frame 1 has shape"),
        ([np.zeros((0, 4, 3), np.uint8)], "empty"),
    ],
)
def test_bad_frames_are_refused(frames, message):
    with pytest.raises(ValueError, match=message):
        code_histograms(frames)


def test_calibration_histograms_use_the_kernel_and_keep_the_mask_path():
    frames = smooth_frames((90, 70, 3), 3, seed=2)
    ref = bincount_reference(frames)
    np.testing.assert_array_equal(channel_histograms(frames[0]), ref[0])
    cdfs = bracket_cdfs(frames)
    np.testing.assert_allclose(cdfs, np.cumsum(ref, axis=2).transpose(1, 0, 2) / (90 * 70), rtol=0, atol=1e-15)
    mask = np.zeros((90, 70), bool)
    mask[10:50, 5:60] = True
    masked = bincount_reference([f[mask][:, None, :] for f in frames])
    np.testing.assert_array_equal(channel_histograms(frames[1], mask), masked[1])
