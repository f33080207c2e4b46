"""Fleet calibration: one response curve from many brackets of an archive (``hdrcap calibrate
--from-archive``).

Each worker reduces a bracket to the statistics Debevec & Malik's solver reads with histogram sampling
(Grossberg & Nayar 2003): the code histograms of its frames, 3 × P × 256 counts
(:func:`merge_cl.histogram.code_histograms`), a few kB whatever the frame size. The driver sums them per
exposure series (the sum is the histogram of every scene at once, :func:`calib.sampling.samples_from_cdfs`)
and solves once (:func:`calib.debevec.calibrate_debevec_histograms`). Histograms only add up across
brackets of one exposure series, so the largest series is solved and brackets of other series are
reported as skipped, with the series they have.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .sources import BracketSpec
from .task import _frames_and_times

__all__ = ["BracketHistograms", "bracket_histograms", "solve_fleet"]


@dataclass
class BracketHistograms:
    """One bracket reduced for the fleet solve (frames in increasing exposure), or why it could not be."""

    key: str
    status: str  # "reduced" | "failed" | "skipped"
    reason: str | None = None
    times_s: tuple[float, ...] = ()
    histograms: np.ndarray | None = None  # (C, P, 256) int64
    image_size: tuple[int, int] = (0, 0)
    worker: str = field(default_factory=lambda: f"pid {os.getpid()}")


def bracket_histograms(spec: BracketSpec) -> BracketHistograms:
    """The task of a fleet calibration: read one bracket and count its codes per frame and channel."""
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
    hists = code_histograms([frames[i].pixels for i in order]).transpose(1, 0, 2)
    if frames[0].grey:
        hists = hists[:1]
    return BracketHistograms(spec.key, "reduced", None, tuple(float(times[i]) for i in order),
                             np.asarray(hists, dtype=np.int64), frames[0].pixels.shape[:2])


def series_of(times_s: Sequence[float]) -> tuple[float, ...]:
    """An exposure series as a key: the times in stops, to a thousandth of a stop."""
    return tuple(round(float(np.log2(t)), 3) for t in times_s)


def solve_fleet(reduced: Sequence[BracketHistograms],
                on_skip: Callable[[BracketHistograms], None] = lambda r: None):
    """Sum the histograms of the largest exposure series and fit one curve; ``(curve, used, skipped)``.

    ``on_skip`` receives each bracket of another series (status set to ``skipped`` with the reason)."""
    from calib.debevec import calibrate_debevec_histograms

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
    pixels = sum(r.image_size[0] * r.image_size[1] for r in used)
    curve = calibrate_debevec_histograms(total, np.mean([r.times_s for r in used], axis=0), used[0].image_size)
    curve.summary.update({"brackets": len(used), "pixels_per_frame_total": int(pixels)})
    return curve, used, skipped
