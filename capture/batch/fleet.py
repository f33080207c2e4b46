"""Fleet calibration: one response curve from many brackets of an archive (``hdrcap calibrate
--from-archive``).

Each worker reduces a bracket to the counts Debevec & Malik's and Robertson's solvers read with histogram
sampling (Grossberg & Nayar 2003), a few kB whatever the frame size: the code histograms of its frames,
3 × P × 256 (:func:`merge_cl.histogram.code_histograms`), and, unless only those are asked for, each pair
of neighbouring exposures' histograms over the pixels the pair keeps (the longer frame's clipped
surroundings left out, frames registered by MTB first: :func:`calib.sampling.pair_counts`). The driver
sums them per exposure series (the sums are the counts of every scene side by side:
:func:`calib.sampling.samples_from_cdfs`, :func:`calib.sampling.pair_from_counts`) and solves once, with
``hdrcap calibrate``'s default sampling (:func:`calib.sampling.default_sampling`: the pairs, weighted by
their pixels). Counts only add up across brackets of one exposure series, so the largest
series is solved and brackets of other series are reported as skipped, with the series they have.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .sources import BracketSpec
from .task import OPENCL_LOCK, _frames_and_times

__all__ = ["BracketHistograms", "bracket_histograms", "solve_fleet"]

#: The solvers a fleet calibration offers (both read histogram counts only).
FLEET_METHODS = ("debevec", "robertson")


@dataclass
class BracketHistograms:
    """One bracket reduced for the fleet solve (frames in increasing exposure), or why it could not be."""

    key: str
    status: str  # "reduced" | "failed" | "skipped"
    reason: str | None = None
    times_s: tuple[float, ...] = ()
    histograms: np.ndarray | None = None  # (C, P, 256) int64
    image_size: tuple[int, int] = (0, 0)
    pair_counts: np.ndarray | None = None  # (P-1, 2, C, 256) int64, pairs (k, k+1); None: not counted
    jpeg: bool = False
    worker: str = field(default_factory=lambda: f"pid {os.getpid()}")


def bracket_histograms(spec: BracketSpec, pairs: bool = True) -> BracketHistograms:
    """The task of a fleet calibration: read one bracket and count its codes per frame and channel, and
    (``pairs``) per pair of neighbouring exposures on the MTB-registered frames."""
    from calib.sampling import pair_counts
    from merge_cl.align import align_mtb
    from merge_cl.histogram import code_histograms

    from ..frames import FrameReadError

    if spec.error:
        return BracketHistograms(spec.key, "failed", spec.error)
    try:
        frames, times = _frames_and_times(spec)
    except (FrameReadError, ValueError, OSError) as exc:
        return BracketHistograms(spec.key, "failed", " ".join(str(exc).split()))
    if frames[0].pixels.dtype != np.uint8:
        return BracketHistograms(spec.key, "failed", f"{frames[0].path}: 16-bit frames are linear; "
                                                     "calibration needs 8-bit frames")
    order = np.argsort(times)
    pixels = [frames[i].pixels for i in order]
    sorted_times = np.asarray([times[i] for i in order], dtype=np.float64)
    counts = None
    with OPENCL_LOCK:  # the process's one OpenCL queue and kernels (alignment, histograms)
        if pairs:
            try:
                offsets = align_mtb(pixels, times=sorted_times, names=[frames[i].path.name for i in order]).offsets
                counts = pair_counts(pixels, sorted_times, offsets=offsets)[1]
            except ValueError as exc:  # no common region of the registered frames
                return BracketHistograms(spec.key, "failed", " ".join(str(exc).split()))
        hists = code_histograms(pixels).transpose(1, 0, 2)
    if frames[0].grey:  # one channel, replicated to RGB on reading
        hists, counts = hists[:1], None if counts is None else counts[:, :, :1]
    return BracketHistograms(spec.key, "reduced", None, tuple(float(t) for t in sorted_times),
                             np.asarray(hists, dtype=np.int64), frames[0].pixels.shape[:2], counts,
                             all(f.jpeg for f in frames))


def series_of(times_s: Sequence[float]) -> tuple[float, ...]:
    """An exposure series as a key: the times in stops, to a thousandth of a stop."""
    return tuple(round(float(np.log2(t)), 3) for t in times_s)


def _solve(method: str, sampling: str, hists: np.ndarray, counts: np.ndarray | None, times: np.ndarray,
           size: tuple[int, int]):
    from calib.debevec import calibrate_debevec_histograms
    from calib.robertson import calibrate_robertson_histograms

    fn = calibrate_debevec_histograms if method == "debevec" else calibrate_robertson_histograms
    pairs = None if counts is None else (np.stack([np.arange(len(counts)), np.arange(1, len(counts) + 1)], 1),
                                         counts)
    return fn(hists, times, size, sampling=sampling, pair_counts=pairs)


def solve_fleet(reduced: Sequence[BracketHistograms], method: str = "debevec", sampling: str | None = None,
                on_skip: Callable[[BracketHistograms], None] = lambda r: None):
    """Sum the counts of the largest exposure series and fit one curve; ``(curve, sampling, used, skipped)``.

    ``sampling``: ``"bracket"``, ``"pairs"`` or ``"both"``; None: ``hdrcap calibrate``'s default for the
    series' frames, falling back to the whole bracket's histograms (as ``hdrcap calibrate`` does) where the
    pairs leave too few samples. ``on_skip`` receives each bracket of another series (status set to
    ``skipped`` with the reason)."""
    from calib.sampling import default_sampling

    groups: dict[tuple, list[BracketHistograms]] = defaultdict(list)
    for r in reduced:
        if r.status == "reduced":
            groups[(series_of(r.times_s), r.histograms.shape[0])].append(r)
    if not groups:
        raise ValueError("no bracket of the archive could be read for calibration")
    best = max(groups, key=lambda k: (len(groups[k]), k))
    used = groups[best]
    skipped = [r for k, g in groups.items() if k != best for r in g]
    main = ", ".join(f"{t:g}" for t in used[0].times_s)
    for r in skipped:
        r.status = "skipped"
        r.reason = (f"exposure series {', '.join(f'{t:g}' for t in r.times_s)} s differs from the archive's "
                    f"main series ({main} s, {len(used)} brackets); solved with those")
        on_skip(r)
    total = np.sum([r.histograms for r in used], axis=0)
    counts = None if any(r.pair_counts is None for r in used) else np.sum([r.pair_counts for r in used], axis=0)
    times = np.mean([r.times_s for r in used], axis=0)
    chosen = sampling or default_sampling(all(r.jpeg for r in used))
    if chosen != "bracket" and counts is None:
        raise ValueError(f"{chosen} sampling needs the pairs' counts, which these brackets were reduced without")
    try:
        curve = _solve(method, chosen, total, counts, times, used[0].image_size)
    except ValueError:
        if sampling is not None or chosen == "bracket":
            raise
        chosen = "bracket"  # the default's pairs leave too few samples: the whole brackets' histograms
        curve = _solve(method, chosen, total, None, times, used[0].image_size)
    pixels = sum(r.image_size[0] * r.image_size[1] for r in used)
    curve.summary.update({"brackets": len(used), "pixels_per_frame_total": int(pixels)})
    return curve, chosen, used, skipped
