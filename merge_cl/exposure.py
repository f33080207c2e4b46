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
reported.

This is the photometric consistency check of Debevec & Malik 1997 (their
eq. 2 holds only with the true exposures) turned around: with the curve
known, the frames measure their own exposures (cf. Mitsunaga & Nayar 1999,
who estimate the ratios jointly with the curve).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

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
    """

    times_metadata: np.ndarray
    times_pixels: np.ndarray
    deviation_stops: np.ndarray
    flagged: list[int]
    threshold_stops: float
    pair_ratios: list[tuple[int, int, float, float, int]]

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


def verify_exposures(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None = None,
    threshold_stops: float = DEFAULT_THRESHOLD_STOPS,
    min_samples: int = 500,
) -> ExposureCheck:
    """Estimate each frame's exposure from the pixels and compare with ``times_s``.

    Raises ValueError naming the pair when two neighbouring frames share fewer
    than ``min_samples`` well-exposed samples (the bracket's steps are too wide
    or the scene too flat to measure the ratio).
    """
    times = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if times.size != len(frames) or len(frames) < 2:
        raise ValueError(f"exposure check needs >= 2 frames with one time each ({len(frames)} frames, {times.size} times)")
    if not np.all(np.isfinite(times)) or np.any(times <= 0):
        raise ValueError(f"exposure times must be positive and finite, got {times.tolist()}")
    inv = np.asarray(inverse_response, dtype=np.float64)
    white = detect_white_levels(frames)
    cutoff = white_cutoff(white, DEFAULT_NOISE, None if frames[0].dtype == np.uint16 else inv)
    log_t = np.zeros(len(frames))
    pairs = []
    order = np.argsort(times, kind="stable")
    done = {int(order[0])}
    for j, k, a, b in colocated_pairs(frames, times, offsets):
        diffs = []
        for c in range(3):
            za, zb = a[..., c].ravel(), b[..., c].ravel()
            sa = signal_of_codes(za, inv[c], int(white[c]))
            sb = signal_of_codes(zb, inv[c], int(white[c]))
            ok = (za < cutoff[c]) & (zb < cutoff[c]) & (sa >= LOW_SIGNAL) & (sb >= LOW_SIGNAL) & (za > 0)
            diffs.append(np.log(sb[ok]) - np.log(sa[ok]))
        d = np.concatenate(diffs)
        if d.size < min_samples:
            raise ValueError(
                f"frames {j} and {k}: only {d.size} co-located well-exposed samples (need {min_samples}); "
                "cannot verify their exposure ratio"
            )
        r = float(np.median(d))
        log_t[k] = log_t[j] + r
        done.add(k)
        pairs.append((j, k, float(times[k] / times[j]), float(np.exp(r)), int(d.size)))
    missing = sorted(set(range(len(frames))) - done)
    if missing:  # frames whose neighbours share no area (offsets beyond the frame, 1-pixel-wide frames)
        raise ValueError(
            f"frame(s) {', '.join(map(str, missing))}: no area shared with the neighbouring exposure "
            "(alignment offsets leave no overlap); cannot verify their exposure ratio"
        )
    scale = float(np.median(np.log(times) - log_t))
    t_pix = np.exp(log_t + scale)
    dev = np.log2(t_pix / times)
    flagged = [int(i) for i in np.flatnonzero(np.abs(dev) > threshold_stops)]
    return ExposureCheck(times, t_pix, dev, flagged, float(threshold_stops), pairs)
