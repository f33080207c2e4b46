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

from collections.abc import Callable, Sequence
from typing import TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from merge_cl.histogram import code_histograms
from merge_cl.noise import subsample

__all__ = ["as_frame_list", "default_sampling", "CLIP_RADII", "narrowing_clip_radius", "bracket_cdfs", "channel_histograms", "pair_counts",
           "pair_from_counts", "pair_histograms", "pair_quantile_tuples", "pair_rows", "pair_weighted_rows",
           "quantile_tuples", "sample_grossberg", "sample_pairs", "samples_from_cdfs", "tuples_from_cdfs"]

def default_sampling(jpeg: bool) -> str:
    """The samples Debevec's and Robertson's solvers take by default: ``"pairs"``, for every bit depth, on
    the frames as MTB registers them (:func:`sample_pairs`), each tuple weighted by the pixels it stands for
    (:func:`pair_rows`).

    Chosen on the robustness family (bench/family.py, docs/accuracy.md) and checked on the real brackets:
    the whole bracket's histograms assume that every frame sees the same pixels, which a shift of a few
    pixels across a large dark or bright area breaks, and JPEG's ringing around clipped areas breaks at the
    top of the curve; pairs read the brightness transfer over one pixel set. ``jpeg`` is kept for the
    callers that tell the two apart; both get the same rule.
    """
    return "pairs"


#: Radii (px) of the clipped areas' surroundings that pair sampling leaves out (:func:`sample_pairs`), in the
#: order :func:`narrowing_clip_radius` tries them: the first keeps JPEG's ringing out of the samples; the
#: narrower ones serve brackets whose clipped areas' surroundings leave too few samples to determine the curve.
CLIP_RADII: tuple[int, ...] = (8, 4, 2)

_T = TypeVar("_T")


def narrowing_clip_radius(solve: Callable[[int], _T]) -> _T:
    """``solve(radius)`` for each of :data:`CLIP_RADII` in turn, the first that is not refused (``ValueError``).

    A bracket of few or small frames with large clipped areas (three frames of a sunlit scene of flat
    blocks) can keep too few pair tuples outside an 8 px band around every clipped pixel to determine the
    curve (Debevec & Malik's ``N (P - 1) >= 255``, or too few codes unclipped in two frames). A narrower band
    leaves less of a JPEG's ringing out, but keeps the pairs' one pixel set; the whole bracket's histograms,
    the callers' last resort, have neither.
    The last radius's refusal is raised. The curve records the radius it was sampled with (its method)."""
    for radius in CLIP_RADII[:-1]:
        try:
            return solve(radius)
        except ValueError:
            continue
    return solve(CLIP_RADII[-1])


#: Pixels per frame above which :func:`sample_pairs` counts a regular row and column subsample.
PAIR_PIXEL_BUDGET = 3_000_000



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
    (an OpenCL kernel, faster than OpenCV's ``calcHist`` on a CPU device); with one,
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
    calibration's cost.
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
    return tuples_from_cdfs(cdfs)


def tuples_from_cdfs(cdfs: NDArray[np.float64]) -> list[tuple[NDArray[np.uint8], NDArray[np.float64]]]:
    """:func:`quantile_tuples` from the cumulative histograms ``(C, P, 256)`` alone (summed brackets'
    histograms: :func:`samples_from_cdfs`)."""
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
    _, cdfs = _checked_cdfs(frames, mask, cdfs)
    return samples_from_cdfs(cdfs, n_samples)


def samples_from_cdfs(cdfs: NDArray[np.float64], n_samples: int = 512) -> NDArray[np.uint8]:
    """:func:`sample_grossberg` from the cumulative histograms ``(C, P, 256)`` alone.

    The histograms are all the sampler reads, and the histograms of several brackets of one exposure
    series add up to the histogram of one bracket of all their scenes side by side (each frame's
    pixels are the union of theirs, every scene point keeps its codes): so many brackets, reduced to
    their counts (:func:`merge_cl.histogram.code_histograms`) wherever they are, summed and
    normalised here, give one sample set for one solve.
    """
    tuples = [_channel_tuples(cdfs[c]) for c in range(cdfs.shape[0])]
    n = min(int(n_samples), min(t.shape[0] for t in tuples))
    n_frames = cdfs.shape[1]
    if n == 0:
        return np.zeros((len(tuples), 0, n_frames), dtype=np.uint8)
    out = np.empty((len(tuples), n, n_frames), dtype=np.uint8)
    for c, t in enumerate(tuples):
        idx = np.round(np.linspace(0, t.shape[0] - 1, n)).astype(np.intp)
        out[c] = t[idx]
    return out


def _overlap_views(
    frames: Sequence[NDArray[np.uint8]], offsets: Sequence[tuple[int, int]] | None,
) -> tuple[list[NDArray[np.uint8]], tuple[slice, slice]]:
    """Each frame's view of the region every frame covers, and that region in the reference's coordinates.

    ``offsets[k] = (dx, dy)`` as :func:`merge_cl.align.align_mtb` gives them (frame k read at
    ``(x - dx, y - dy)`` lines up with the reference); ``None``: the frames are registered.
    """
    h, w = frames[0].shape[:2]
    if offsets is None:
        return list(frames), (slice(0, h), slice(0, w))
    if len(offsets) != len(frames):
        raise ValueError(f"{len(frames)} frames but {len(offsets)} offsets")
    dx = [int(o[0]) for o in offsets]
    dy = [int(o[1]) for o in offsets]
    x0, x1 = max(0, *dx), min(w, *(w + d for d in dx))  # reference columns every frame covers
    y0, y1 = max(0, *dy), min(h, *(h + d for d in dy))
    if x1 - x0 < 16 or y1 - y0 < 16:
        raise ValueError(f"the offsets leave no common region of the frames (x {x0}..{x1}, y {y0}..{y1})")
    views = [f[y0 - oy : y1 - oy, x0 - ox : x1 - ox] for f, ox, oy in zip(frames, dx, dy)]
    return views, (slice(y0, y1), slice(x0, x1))


#: One pair of neighbouring exposures: ``(a, b, per_channel)``, ``a`` the shorter frame's index, per channel
#: the ``(T, 2)`` codes and ``(T,)`` pixel shares of its histogram tuples (:func:`pair_histograms`).
PairTuples = tuple[int, int, list[tuple[NDArray[np.uint8], NDArray[np.float64]]]]


def pair_histograms(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    mask: NDArray[np.bool_] | None = None,
    offsets: Sequence[tuple[int, int]] | None = None,
    clip_radius: int = 8,
) -> list[PairTuples]:
    """The histogram tuples of every pair of neighbouring exposures (see :func:`sample_pairs`), both codes
    in 1..254: all that :func:`sample_pairs` and :func:`pair_quantile_tuples` read from the frames. Computed
    once, it can be passed to both (``pairs=``), as :func:`bracket_cdfs` is for the whole bracket."""
    return list(_pair_tuples(frames, times_s, mask, offsets, clip_radius))


def _pair_tuples(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    mask: NDArray[np.bool_] | None,
    offsets: Sequence[tuple[int, int]] | None,
    clip_radius: int,
):
    """:func:`pair_histograms`, one pair at a time."""
    for a, b, counts in _pair_counts(frames, times_s, mask, offsets, clip_radius):
        pair = pair_from_counts(a, b, counts)
        if pair is not None:
            yield pair


def pair_from_counts(a: int, b: int, counts: NDArray[np.floating]) -> PairTuples | None:
    """The histogram tuples of one pair (``a`` the shorter frame) from its two frames' code counts
    ``(2, C, 256)`` over the pair's kept pixels (:func:`pair_counts`), both codes in 1..254; None when the
    pair kept no pixel. Counts of many brackets of one exposure series, summed, give the tuples of all
    their scenes side by side, as :func:`samples_from_cdfs` does for the whole bracket's histograms."""
    counts = np.asarray(counts, dtype=np.float64)
    total = counts.sum(axis=2, keepdims=True)
    if not (total > 0).all():
        return None
    cdf = np.cumsum(counts, axis=2) / total
    per_channel = []
    for c in range(counts.shape[1]):
        t, share = _channel_tuples_weighted(np.stack([cdf[0, c], cdf[1, c]]))
        both = ((t > 0) & (t < 255)).all(axis=1)  # both codes informative: a row that ties the pair
        per_channel.append((t[both], share[both]))
    return int(a), int(b), per_channel


def pair_counts(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    mask: NDArray[np.bool_] | None = None,
    offsets: Sequence[tuple[int, int]] | None = None,
    clip_radius: int = 8,
) -> tuple[NDArray[np.intp], NDArray[np.int64]]:
    """What :func:`sample_pairs` reads from the frames, as counts that add up across brackets: the pairs of
    neighbouring exposures ``(P-1, 2)`` (shorter frame first) and, per pair, both frames' code histograms
    over the pixels the pair keeps ``(P-1, 2, C, 256)`` (:func:`pair_from_counts` makes its tuples)."""
    pairs, counts = [], []
    for a, b, c in _pair_counts(frames, times_s, mask, offsets, clip_radius):
        pairs.append((a, b))
        counts.append(c)
    return np.asarray(pairs, dtype=np.intp).reshape(-1, 2), np.asarray(counts, dtype=np.int64)


def _pair_counts(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    mask: NDArray[np.bool_] | None,
    offsets: Sequence[tuple[int, int]] | None,
    clip_radius: int,
):
    """``(a, b, counts (2, C, 256))`` of every pair of neighbouring exposures, in exposure order."""
    if isinstance(clip_radius, bool) or not isinstance(clip_radius, (int, np.integer)) or clip_radius < 0:
        raise ValueError(f"clip_radius must be an integer >= 0, got {clip_radius!r}")
    flist = as_frame_list(frames)
    times = np.asarray(times_s, dtype=np.float64)
    if times.shape != (len(flist),):
        raise ValueError(f"{len(flist)} frames but {times.size} exposure times")
    h, w = flist[0].shape[:2]
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (h, w):
            raise ValueError(f"mask has shape {mask.shape}, frames are {(h, w)}")
    views, window = _overlap_views(flist, offsets)  # a mask is in the reference's coordinates
    step = max(1, int(np.ceil(np.sqrt(views[0].shape[0] * views[0].shape[1] / PAIR_PIXEL_BUDGET))))
    views = [subsample(v, step) for v in views]  # = v[::step, ::step], contiguous
    if views[0].ndim == 2:
        views = [v[:, :, None] for v in views]
    n_ch = views[0].shape[2]
    base = np.full(views[0].shape[:2], 255, np.uint8) if mask is None else \
        np.ascontiguousarray(mask[window][::step, ::step]).astype(np.uint8) * np.uint8(255)
    kernel = np.ones((2 * clip_radius + 1, 2 * clip_radius + 1), np.uint8)
    order = np.argsort(times, kind="stable")
    for a, b in zip(order[:-1], order[1:]):
        planes = [np.ascontiguousarray(views[b][..., 0])] if n_ch == 1 else cv2.split(views[b])
        top = planes[0] if n_ch == 1 else cv2.max(cv2.max(planes[0], planes[1]), planes[2])
        clipped = cv2.compare(top, 255, cv2.CMP_EQ)  # any channel at 255
        if clip_radius:
            clipped = cv2.dilate(clipped, kernel)
        keep = cv2.bitwise_and(base, cv2.bitwise_not(clipped))
        counts = np.zeros((2, n_ch, 256), np.int64)
        if cv2.countNonZero(keep):
            for i, k in enumerate((a, b)):
                counts[i] = np.stack([cv2.calcHist([views[k]], [c], keep, [256], [0, 256]).ravel()
                                      for c in range(n_ch)])
        yield int(a), int(b), counts


def _embed(t: NDArray[np.uint8], a: int, b: int, n_frames: int) -> NDArray[np.uint8]:
    """Pair tuples as bracket rows: the pair's codes in columns ``a`` and ``b``, 0 (censored) elsewhere."""
    full = np.zeros((t.shape[0], n_frames), np.uint8)
    full[:, a], full[:, b] = t[:, 0], t[:, 1]
    return full


def pair_quantile_tuples(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    mask: NDArray[np.bool_] | None = None,
    offsets: Sequence[tuple[int, int]] | None = None,
    clip_radius: int = 8,
    pairs: list[PairTuples] | None = None,
) -> list[tuple[NDArray[np.uint8], NDArray[np.float64]]]:
    """Every tuple of :func:`sample_pairs` with its share of the pair's pixels, as :func:`quantile_tuples`
    gives them for the whole bracket: per channel ``(codes (T, P), widths (T,))``, each pair's widths
    summing to at most 1 (a solver weighting by width then sees every pair as many pixels as it kept).
    ``pairs``: :func:`pair_histograms` of these frames and options, to reuse them."""
    n_frames = len(as_frame_list(frames))
    channels = 1 if np.asarray(frames[0]).ndim == 2 else 3
    return pair_weighted_rows(pairs if pairs is not None else _pair_tuples(frames, times_s, mask, offsets, clip_radius),
                              n_frames, channels)


def pair_weighted_rows(pairs, n_frames: int, channels: int) -> list[tuple[NDArray[np.uint8], NDArray[np.float64]]]:
    """:func:`pair_quantile_tuples` from the pairs' tuples (:func:`pair_histograms`, :func:`pair_from_counts`)."""
    rows: list[list[tuple[NDArray[np.uint8], NDArray[np.float64]]]] | None = None
    for a, b, per_channel in pairs:
        if rows is None:
            rows = [[] for _ in per_channel]
        for c, (t, share) in enumerate(per_channel):
            rows[c].append((_embed(t, a, b, n_frames), share))
    if rows is None:
        return [(np.zeros((0, n_frames), np.uint8), np.zeros(0)) for _ in range(channels)]
    return [(np.concatenate([r[0] for r in rc]), np.concatenate([r[1] for r in rc])) for rc in rows]


def sample_pairs(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    n_samples: int = 512,
    mask: NDArray[np.bool_] | None = None,
    offsets: Sequence[tuple[int, int]] | None = None,
    clip_radius: int = 8,
    pairs: list[PairTuples] | None = None,
    return_weights: bool = False,
) -> NDArray[np.uint8] | tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """Histogram tuples per pair of neighbouring exposures, without the longer frame's clipped surroundings.

    Grossberg & Nayar 2003 read the brightness transfer between two
    exposures off their histograms; this applies it to each pair of frames
    neighbouring in exposure time, over the pixels that are neither clipped
    (any channel at 255) in the pair's longer frame nor within
    ``clip_radius`` pixels of such a pixel. A camera's JPEG blurs and rings
    around clipped areas (chroma subsampling and the 8×8 transform): pixels
    that the scene would have clipped read 230–254, and in a histogram they
    are indistinguishable from real highlights, so the quantile
    correspondence of :func:`sample_grossberg` is wrong at the top of every
    frame that clips (the top of the curve comes out too steep). Leaving those
    pixels out of both frames of the pair keeps the two histograms over one
    pixel set, so it needs the frames registered (``offsets`` from
    :func:`merge_cl.align.align_mtb`, or ``None`` for a tripod bracket): it is
    not correspondence-free.

    Above :data:`PAIR_PIXEL_BUDGET` pixels a regular subsample of rows and
    columns is counted (the same positions in every frame, so registered
    frames stay comparable).

    Returns ``(C, N, P)`` uint8 like :func:`sample_grossberg`: each row holds
    one tuple of a pair, the other frames' codes 0 (censored: no
    information), up to ``n_samples`` rows per pair and channel, spread evenly
    in tuple index, every channel the same ``N``. ``pairs``: :func:`pair_histograms` of these frames and
    options, to reuse them. ``return_weights``: also each row's share of its pair's pixels (:func:`pair_rows`).
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    n_frames = len(as_frame_list(frames))
    n_ch = 1 if np.asarray(frames[0]).ndim == 2 else 3
    rows, weights = pair_rows(pairs if pairs is not None else _pair_tuples(frames, times_s, mask, offsets, clip_radius),
                              n_frames, n_ch, n_samples)
    return (rows, weights) if return_weights else rows


def pair_rows(pairs, n_frames: int, n_ch: int, n_samples: int = 512,
              ) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """:func:`sample_pairs`'s rows from the pairs' tuples (:func:`pair_histograms`, :func:`pair_from_counts`),
    and each row's share of its pair's pixels ``(C, N)``, scaled to mean 1 per channel.

    A histogram tuple stands for the pixels between two quantiles of its pair (its width), and a row picked
    from ``T`` tuples of a pair for ``T / picked`` of them: a rare code (a film's toe, a few hundred pixels)
    has as many tuples as a common one, so rows taken alike would weigh it as much as the rest of the frame.
    Robertson's fit weighs its tuples by these widths (:func:`pair_quantile_tuples`); Debevec's takes the
    same weights as row weights (:func:`calib.debevec.solve_debevec_channel`)."""
    rows: list[list[NDArray[np.uint8]]] = [[] for _ in range(n_ch)]
    shares: list[list[NDArray[np.float64]]] = [[] for _ in range(n_ch)]
    for a, b, per_channel in pairs:
        for c, (t, share) in enumerate(per_channel):
            if t.shape[0]:
                pick = np.round(np.linspace(0, t.shape[0] - 1, min(int(n_samples), t.shape[0]))).astype(np.intp)
                rows[c].append(_embed(t[pick], a, b, n_frames))
                shares[c].append(np.asarray(share, np.float64)[pick] * (t.shape[0] / len(pick)))
    per_channel_rows = [np.concatenate(r) if r else np.zeros((0, n_frames), np.uint8) for r in rows]
    per_channel_w = [np.concatenate(w) if w else np.zeros(0) for w in shares]
    n = min(r.shape[0] for r in per_channel_rows)
    out = np.empty((n_ch, n, n_frames), np.uint8)
    weights = np.ones((n_ch, n))
    for c, (r, w) in enumerate(zip(per_channel_rows, per_channel_w)):
        keep = np.round(np.linspace(0, r.shape[0] - 1, n)).astype(np.intp) if n else np.zeros(0, np.intp)
        out[c] = r[keep]
        wk = w[keep]
        if wk.size and wk.sum() > 0:
            weights[c] = wk / wk.mean()
    return out, weights
