"""Histogram-based sample selection for response recovery.

Grossberg & Nayar 2003, "Determining the camera response from images: what is
knowable?" (IEEE TPAMI 25(11)) show that, for a static scene, everything a
bracket tells about the response is contained in the *brightness transfer
functions* between exposures, and that those can be read off the image
**histograms** alone: if ``F_j`` is the cumulative histogram of frame ``j``,
the codes ``F_j^{-1}(q)`` for a fixed quantile ``q`` are (up to histogram
noise) the codes one scene point produces in every frame.  No pixel
correspondence is used, so the samples are insensitive to small misalignment,
camera shake and moving objects, and their statistics do not depend on the
image size.

How the quantiles are chosen
----------------------------
Per channel, the CDF values ``F_j(z)`` of all frames and codes split ``[0, 1]``
into *elementary intervals*; inside one interval every ``F_j^{-1}`` is
constant, so each interval is exactly one distinct code tuple ``(Z_1..Z_P)``
and the set of intervals is the complete histogram information (at most
``P * 255 + 1`` tuples).  Each interval is sampled at its midpoint (never on a
step of a CDF, so the inversion is unambiguous).  Tuples whose codes are all
``0`` or ``255`` (clipped in every frame, no information) are dropped.  When
more than ``n_samples`` tuples remain, ``n_samples`` are taken evenly spaced
*in tuple index*, not in quantile: every tuple boundary is a code step in some
frame, so this spreads the samples over the code range of every frame instead
of over the pixel population (a large flat sky would otherwise take most of
the samples).  Deterministic: no randomness anywhere.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from merge_cl.histogram import code_histograms

__all__ = ["as_frame_list", "bracket_cdfs", "channel_histograms", "quantile_tuples", "sample_grossberg"]



def as_frame_list(frames: Sequence[NDArray[np.uint8]]) -> list[NDArray[np.uint8]]:
    """Validate a bracket and return it as a list of arrays (no copies).

    Every frame must be ``uint8``, either ``H x W`` (grey) or ``H x W x 3``
    (RGB), all of the same shape; at least 2 frames.  Raises ``ValueError``.
    """
    if isinstance(frames, np.ndarray) and frames.ndim in (3, 4):
        frames = list(frames)
    try:
        out = [np.asarray(f) for f in frames]
    except TypeError:
        raise ValueError("frames must be a sequence of uint8 images") from None
    if len(out) < 2:
        raise ValueError(f"need at least 2 frames, got {len(out)}")
    shape0 = out[0].shape
    for j, f in enumerate(out):
        if f.dtype != np.uint8:
            raise ValueError(f"frame {j} has dtype {f.dtype}, expected uint8")
        if not (f.ndim == 2 or (f.ndim == 3 and f.shape[2] == 3)):
            raise ValueError(f"frame {j} has shape {f.shape}, expected HxW or HxWx3")
        if f.shape != shape0:
            raise ValueError(
                f"frame {j} has shape {f.shape}, frame 0 has {shape0}: all frames "
                "must have the same shape"
            )
        if f.size == 0:
            raise ValueError(f"frame {j} is empty (shape {f.shape})")
    return out


def channel_histograms(frame: NDArray[np.uint8], mask: NDArray[np.bool_] | None = None) -> NDArray[np.int64]:
    """Per-channel 256-bin histograms of one frame, shape ``(C, 256)``.

    ``C`` is 1 for a grey frame, 3 for RGB.  ``mask`` (H×W bool) keeps only
    the pixels where it is True.  Every pixel counts: spatial subsampling
    would break the correspondence-free property under hand shake (frames
    shifted against each other would sample different scene rows).  Without
    a mask the counts come from :func:`merge_cl.histogram.code_histograms`
    (an OpenCL kernel, ~3× faster than OpenCV's ``calcHist`` on a CPU device); with one,
    from ``calcHist`` with that mask.
    """
    if mask is None:
        return code_histograms([frame])[0]
    as_frame_list([frame, frame])  # the same shapes as without a mask (HxW or HxWx3 uint8)
    f = frame if frame.ndim == 3 else frame[:, :, None]
    f = np.ascontiguousarray(f)
    m = None if mask is None else np.ascontiguousarray(mask, dtype=np.uint8)
    hist = np.empty((f.shape[2], 256), dtype=np.int64)
    for c in range(f.shape[2]):
        hist[c] = cv2.calcHist([f], [c], m, [256], [0, 256]).ravel().astype(np.int64)
    return hist


def _channel_tuples_weighted(cdfs: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """All informative code tuples for one channel and their quantile widths.

    ``cdfs`` is ``(P, 256)``.  Returns ``(T, P)`` uint8 codes ordered by
    increasing quantile and ``(T,)`` float64 widths (the share of pixels each
    tuple stands for).
    """
    steps = np.unique(np.concatenate(([0.0, 1.0], cdfs[:, :255].ravel())))
    steps = steps[(steps >= 0.0) & (steps <= 1.0)]
    q = 0.5 * (steps[:-1] + steps[1:])
    widths = np.diff(steps)
    # F_j^{-1}(q) = min{z : F_j(z) >= q}; q never equals a step, so side is moot.
    codes = np.stack([np.searchsorted(c, q, side="left") for c in cdfs], axis=1)
    codes = np.minimum(codes, 255).astype(np.uint8)
    informative = ((codes > 0) & (codes < 255)).any(axis=1)
    return codes[informative], widths[informative]


def _channel_tuples(cdfs: NDArray[np.float64]) -> NDArray[np.uint8]:
    """All informative code tuples for one channel; ``cdfs`` is ``(P, 256)``.

    Returns ``(T, P)`` uint8, ordered by increasing quantile.
    """
    return _channel_tuples_weighted(cdfs)[0]


def bracket_cdfs(frames: Sequence[NDArray[np.uint8]], mask: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """Cumulative histogram of every frame and channel, ``(C, P, 256)``: ``F_j(z)`` of Grossberg &
    Nayar 2003, the only thing :func:`sample_grossberg` and :func:`quantile_tuples` read from the
    frames. Computed once, it can be passed to both (``cdfs=``): the histograms are nearly all of a
    calibration's cost (12 MP × 5 frames: ~45 ms with the OpenCL kernel, ~150 ms with ``calcHist``).
    """
    return _checked_cdfs(frames, mask)[1]


def _checked_cdfs(
    frames: Sequence[NDArray[np.uint8]], mask: NDArray[np.bool_] | None,
    cdfs: NDArray[np.float64] | None = None,
) -> tuple[list[NDArray[np.uint8]], NDArray[np.float64]]:
    flist = as_frame_list(frames)
    if cdfs is not None:
        channels = 1 if flist[0].ndim == 2 else 3
        if np.shape(cdfs) != (channels, len(flist), 256):
            raise ValueError(f"cdfs has shape {np.shape(cdfs)}, expected {(channels, len(flist), 256)}")
        return flist, np.asarray(cdfs, dtype=np.float64)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != flist[0].shape[:2]:
            raise ValueError(f"mask has shape {mask.shape}, frames are {flist[0].shape[:2]}")
        if not mask.any():
            raise ValueError("mask excludes every pixel")
    if mask is None:  # every frame in one call: one launch per frame, one read-back
        hists = code_histograms(flist).transpose(1, 0, 2)  # (C, P, 256)
    else:
        hists = np.stack([channel_histograms(f, mask) for f in flist], axis=1)
    return flist, np.cumsum(hists, axis=2) / hists.sum(axis=2, keepdims=True)


def quantile_tuples(
    frames: Sequence[NDArray[np.uint8]], mask: NDArray[np.bool_] | None = None,
    cdfs: NDArray[np.float64] | None = None,
) -> list[tuple[NDArray[np.uint8], NDArray[np.float64]]]:
    """Every informative histogram tuple of every channel, with its pixel share.

    The complete, unsubsampled form of :func:`sample_grossberg` (Grossberg &
    Nayar 2003): per channel ``(codes, widths)`` with ``codes`` ``(T, P)``
    uint8 (``T <= P * 255 + 1``) and ``widths`` ``(T,)`` the fraction of the
    (masked) pixels each tuple stands for.  A solver that weights each tuple
    by its width sees the same data as one that visits every pixel of an
    aligned bracket whose brightness transfer is monotone, at a cost that does
    not depend on the image size.
    """
    _, cdfs = _checked_cdfs(frames, mask, cdfs)
    return [_channel_tuples_weighted(cdfs[c]) for c in range(cdfs.shape[0])]


def sample_grossberg(
    frames: Sequence[NDArray[np.uint8]], n_samples: int = 512, mask: NDArray[np.bool_] | None = None,
    cdfs: NDArray[np.float64] | None = None,
) -> NDArray[np.uint8]:
    """Correspondence-free samples by histogram (CDF) inversion, Grossberg & Nayar 2003.

    Parameters
    ----------
    frames:
        ``P >= 2`` uint8 frames of equal shape, ``H x W`` or ``H x W x 3``.
        Order does not matter (the samples keep the frame order).
    n_samples:
        Maximum number of sample rows per channel (``>= 1``).
    mask:
        Optional H×W bool: only these pixels count, in every frame (e.g. to
        leave out registration borders or a known moving region). The same
        pixel set in every frame keeps the histograms comparable.
    cdfs:
        Optional :func:`bracket_cdfs` of these frames (and mask), to reuse them.

    Returns
    -------
    ``(C, N, P)`` uint8: for channel ``c`` and sample ``i``, ``Z[c, i, j]`` is
    the code in frame ``j`` at one common quantile.  ``C`` is 1 for grey input,
    3 for RGB.  ``N = min(n_samples, T_min)`` where ``T_min`` is the smallest
    number of informative tuples over the channels (see the module docstring),
    so the array is rectangular; rows whose codes are all 0 or 255 are never
    returned.  ``N`` may be 0 for a bracket with no informative tuple.
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)):
        raise ValueError(f"n_samples must be an integer, got {n_samples!r}")
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    flist, cdfs = _checked_cdfs(frames, mask, cdfs)
    tuples = [_channel_tuples(cdfs[c]) for c in range(cdfs.shape[0])]
    n = min(int(n_samples), min(t.shape[0] for t in tuples))
    n_frames = len(flist)
    if n == 0:
        return np.zeros((len(tuples), 0, n_frames), dtype=np.uint8)
    out = np.empty((len(tuples), n, n_frames), dtype=np.uint8)
    for c, t in enumerate(tuples):
        idx = np.round(np.linspace(0, t.shape[0] - 1, n)).astype(np.intp)
        out[c] = t[idx]
    return out
