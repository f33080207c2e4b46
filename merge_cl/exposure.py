"""Exposure times verified from the pixels.

For neighbouring frames j, k in exposure order, co-located samples well
exposed in both (codes above ``LOW_SIGNAL`` of the white level and below the
white-level cut-off, after alignment offsets) give the exposure ratio
through the inverse response: ``ln(t_k / t_j) = ln g(z_k) − ln g(z_j)``; the
median over all such samples and channels is the pair's estimate (robust to
motion and misalignment). Chained, the ratios give every frame's exposure up
to one common factor, fixed so that the median frame agrees with its
metadata (a single wrong frame cannot move it). A frame whose estimate is
more than ``threshold_stops`` (default 1/6 stop) off its metadata is
reported. A neighbouring pair with too few such samples (the darkest frames
of a long bracket) cuts the chain: the longest run of measured ratios is
verified and the frames outside it are reported as unverified.

This is the photometric consistency check of Debevec & Malik 1997 (their
eq. 2 holds only with the true exposures) turned around: with the curve
known, the frames measure their own exposures (cf. Mitsunaga & Nayar 1999,
who estimate the ratios jointly with the curve).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .noise import DEFAULT_NOISE, colocated_pairs, detect_white_levels, signal_of_codes, white_cutoff

#: Samples below this fraction of the white level are not "well exposed" (toe, quantisation).
LOW_SIGNAL = 0.02
DEFAULT_THRESHOLD_STOPS = 1.0 / 6.0


@dataclass(frozen=True)
class ExposureCheck:
    """Metadata against pixel-estimated exposures, frames in the order given.

    times_metadata, times_pixels : seconds.
    deviation_stops : log2(pixels / metadata) per frame.
    flagged : indices of frames off by more than ``threshold_stops``.
    pair_ratios : per neighbour pair (j, k) in exposure order: (j, k, metadata ratio, pixel ratio, samples).
    unverified : frames not tied to the verified ones by measured ratios (a neighbouring pair with too
        few co-located well-exposed samples, e.g. the darkest frames of a long bracket): their
        ``times_pixels`` are the metadata's and their ``deviation_stops`` NaN.
    unverified_reasons : per unverified frame, why the chain of ratios stops before it.
    white : the per-channel white levels the check cut the samples at (``merge_cl.noise.detect_white_levels``),
        for the checks that read the same frames after it (:func:`merge_cl.processing.check_processing`).
    """

    times_metadata: np.ndarray
    times_pixels: np.ndarray
    deviation_stops: np.ndarray
    flagged: list[int]
    threshold_stops: float
    pair_ratios: list[tuple[int, int, float, float, int]]
    unverified: list[int] = field(default_factory=list)
    unverified_reasons: dict[int, str] = field(default_factory=dict)
    white: np.ndarray | None = None

    def messages(self, names: Sequence[str] | None = None) -> list[str]:
        """One line per flagged frame."""
        out = []
        for i in self.flagged:
            name = names[i] if names is not None else f"frame {i}"
            out.append(
                f"{name}: exposure from the pixels {self.times_pixels[i]:.6g} s differs from the metadata "
                f"{self.times_metadata[i]:.6g} s by {self.deviation_stops[i]:+.2f} stop"
            )
        return out

    def unverified_messages(self, names: Sequence[str] | None = None) -> list[str]:
        """One line per frame the pixels could not verify (its metadata time is used as it is)."""
        return [
            f"{names[i] if names is not None else f'frame {i}'}: exposure not verified from the pixels "
            f"(metadata {self.times_metadata[i]:.6g} s kept): {self.unverified_reasons.get(i, 'no measured ratio')}"
            for i in self.unverified
        ]


def verify_exposures(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None = None,
    threshold_stops: float = DEFAULT_THRESHOLD_STOPS,
    min_samples: int = 500,
) -> ExposureCheck:
    """Estimate each frame's exposure from the pixels and compare with ``times_s``.

    Neighbouring frames that share fewer than ``min_samples`` well-exposed
    samples (a step too wide, a scene too flat, the darkest frames of a long
    bracket) give no ratio, which cuts the chain: the longest run of frames
    tied by measured ratios is verified (ties: the run with the median
    exposure), the frames outside it are listed in ``unverified`` with the
    reason. Raises ValueError naming the pair when no two neighbouring frames
    can be measured.
    """
    times = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if times.size != len(frames) or len(frames) < 2:
        raise ValueError(f"exposure check needs >= 2 frames with one time each ({len(frames)} frames, {times.size} times)")
    if not np.all(np.isfinite(times)) or np.any(times <= 0):
        raise ValueError(f"exposure times must be positive and finite, got {times.tolist()}")
    inv = np.asarray(inverse_response, dtype=np.float64)
    white = detect_white_levels(frames)
    cutoff = white_cutoff(white, DEFAULT_NOISE, None if frames[0].dtype == np.uint16 else inv)
    n = len(frames)
    log_t = np.zeros(n)
    pairs = []
    order = [int(i) for i in np.argsort(times, kind="stable")]
    measured: dict[int, tuple[int, float, int]] = {}  # k -> (j, log ratio, samples) for pair (j, k)
    problems: dict[int, str] = {}  # k -> why the pair (j, k) gave no ratio
    yielded = set()
    for j, k, a, b in colocated_pairs(frames, times, offsets):
        yielded.add(k)
        diffs = []
        for c in range(3):
            za, zb = a[..., c].ravel(), b[..., c].ravel()
            sa = signal_of_codes(za, inv[c], int(white[c]))
            sb = signal_of_codes(zb, inv[c], int(white[c]))
            ok = (za < cutoff[c]) & (zb < cutoff[c]) & (sa >= LOW_SIGNAL) & (sb >= LOW_SIGNAL) & (za > 0)
            diffs.append(np.log(sb[ok]) - np.log(sa[ok]))
        d = np.concatenate(diffs)
        if d.size < min_samples:
            problems[k] = (f"frames {j} and {k}: only {d.size} co-located well-exposed samples "
                           f"(need {min_samples}); cannot verify their exposure ratio")
            continue
        measured[k] = (j, float(np.median(d)), int(d.size))
    for j, k in zip(order[:-1], order[1:]):
        if k not in yielded:  # neighbours that share no area (offsets beyond the frame, 1-pixel-wide frames)
            problems[k] = (f"frame(s) {j}, {k}: no area shared between these neighbouring exposures "
                           "(alignment offsets leave no overlap); cannot verify their exposure ratio")
    # Runs of frames tied by measured ratios, in exposure order; the longest is verified (ties: the
    # one holding the median exposure), the others cannot be tied to it and keep their metadata.
    runs: list[list[int]] = [[order[0]]]
    for k in order[1:]:
        if k in measured:
            j, r, size = measured[k]
            log_t[k] = log_t[j] + r
            pairs.append((j, k, float(times[k] / times[j]), float(np.exp(r)), size))
            runs[-1].append(k)
        else:
            runs.append([k])
    middle = order[(n - 1) // 2]
    main = max(runs, key=lambda run: (len(run), middle in run))
    if len(main) < 2:
        first = min(problems, key=order.index)
        raise ValueError(problems[first] if len(problems) == 1 or n == 2 else
                         f"{problems[first]} (and no other neighbouring pair could be measured)")
    idx = np.asarray(main)
    scale = float(np.median(np.log(times[idx]) - log_t[idx]))
    t_pix = times.copy()
    t_pix[idx] = np.exp(log_t[idx] + scale)
    dev = np.full(n, np.nan)
    dev[idx] = np.log2(t_pix[idx] / times[idx])
    flagged = [int(i) for i in np.flatnonzero(np.abs(np.nan_to_num(dev)) > threshold_stops)]
    unverified = sorted(set(range(n)) - set(main))
    lo, hi = order.index(main[0]), order.index(main[-1])
    reasons = {i: problems[main[0]] if order.index(i) < lo else problems[order[hi + 1]] for i in unverified}
    return ExposureCheck(times, t_pix, dev, flagged, float(threshold_stops), pairs, unverified, reasons, white)
