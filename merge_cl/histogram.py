"""Per-channel 256-bin code histograms of 8-bit frames, counted by an OpenCL kernel.

The histograms of every frame and channel are what correspondence-free
response recovery reads from a bracket (Grossberg & Nayar 2003, "Determining
the camera response from images: what is knowable?", IEEE TPAMI 25(11): the
brightness transfer function between two exposures is the composition of one
frame's cumulative histogram with the other's inverse).  At 12 MP × 5 frames
× 3 channels that is 180 M increments, nearly all of a calibration's cost.
OpenCV's ``calcHist`` counts one histogram per call, and runs of equal codes
chain each increment to the store before it; the kernel of ``histogram.cl``
counts three channels from one read into four sub-histograms per channel
(docs/benchmarks.md compares the two).

Arrays in, arrays out.  On a CPU device the frames are read in place
(``USE_HOST_PTR``); elsewhere (a GPU, where 12 KB of private counters per
work-item does not suit the hardware and the frames would first cross the
bus) the same counts come from ``cv2.calcHist`` on the host.

Kernel: ``histogram.cl`` (``code_histogram``).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from .context import in_buffer, kernel, out_buffer, read_back, runtime

__all__ = ["code_histograms"]

CHUNK = 1 << 18
"""Pixels counted by one work-item (a 12 MP frame is 46 items, enough to keep every core busy)."""

_MAX_PIXELS = 1 << 32


def _validate(frames: Sequence[NDArray[np.uint8]]) -> list[NDArray[np.uint8]]:
    out = [np.asarray(f) for f in frames]
    if not out:
        raise ValueError("code_histograms needs at least one frame")
    shape0 = out[0].shape
    for j, f in enumerate(out):
        if f.dtype != np.uint8:
            raise ValueError(f"frame {j} has dtype {f.dtype}, expected uint8")
        if not (f.ndim == 2 or (f.ndim == 3 and f.shape[2] == 3)):
            raise ValueError(f"frame {j} has shape {f.shape}, expected HxW or HxWx3")
        if f.shape != shape0:
            raise ValueError(f"frame {j} has shape {f.shape}, frame 0 has {shape0}")
        if f.size == 0:
            raise ValueError(f"frame {j} is empty (shape {f.shape})")
        if f.shape[0] * f.shape[1] >= _MAX_PIXELS:
            raise ValueError(f"frame {j} has {f.shape[0] * f.shape[1]} pixels, at most {_MAX_PIXELS - 1} are counted")
    return out


def _host_histograms(frames: list[NDArray[np.uint8]], channels: int) -> NDArray[np.int64]:
    hist = np.empty((len(frames), channels, 256), dtype=np.int64)
    for j, f in enumerate(frames):
        f3 = np.ascontiguousarray(f if f.ndim == 3 else f[:, :, None])
        for c in range(channels):
            hist[j, c] = cv2.calcHist([f3], [c], None, [256], [0, 256]).ravel().astype(np.int64)
    return hist


def code_histograms(frames: Sequence[NDArray[np.uint8]]) -> NDArray[np.int64]:
    """Per-channel 256-bin histograms of every frame, shape ``(P, C, 256)`` int64.

    Parameters
    ----------
    frames:
        ``P >= 1`` uint8 frames of one shape, ``H x W`` (grey, ``C = 1``) or
        ``H x W x 3`` (interleaved RGB, ``C = 3``).  Every pixel counts.

    Returns
    -------
    ``hist[j, c, z]``: the number of pixels of frame ``j`` whose channel ``c``
    has code ``z`` (``hist[j, c].sum() == H * W``), equal to
    ``cv2.calcHist([frame], [c], None, [256], [0, 256])``.

    Raises ``ValueError`` for frames that are not uint8 grey/RGB of one shape.
    """
    flist = _validate(frames)
    channels = 1 if flist[0].ndim == 2 else 3
    rt = runtime()
    if not rt.is_cpu:
        return _host_histograms(flist, channels)
    npix = flist[0].shape[0] * flist[0].shape[1]
    items = -(-npix // CHUNK)
    partial = np.empty((len(flist), items, channels * 256), dtype=np.uint32)
    knl = kernel("histogram.cl", "code_histogram", f"-DCH={channels}")
    # keep every frame's buffer alive until the queue has finished with it
    bufs = [in_buffer(f) for f in flist]
    pbuf = out_buffer(partial)
    for j, buf in enumerate(bufs):
        knl(rt.queue, (items,), (1,), buf, np.uint32(npix), np.uint32(CHUNK), pbuf, np.uint32(j * items))
    read_back(pbuf, partial)
    return partial.sum(axis=1, dtype=np.int64).reshape(len(flist), channels, 256)
