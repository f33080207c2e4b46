"""Does a bracket follow one global response and fixed exposure ratios? (Phones process every frame.)

A phone (and any camera with per-frame "smart" processing) applies to each frame its own gain, noise
reduction and local tone mapping, so that neither the metadata's exposure ratios nor one global response
curve describes the bracket. Two measurements say how far a bracket is from the model of Debevec & Malik
1997 (eq. 2: ``Z = f(E·Δt)`` with one ``f`` for every pixel of every frame) and where:

* **per-frame exposure**: each frame's exposure measured from the pixels through the curve
  (:func:`merge_cl.exposure.verify_exposures`) against its metadata; the largest deviation, and which frame;
* **local gain**: for each pair of neighbouring exposures, the exposure ratio of each well-exposed
  co-located sample less the mean ratio of the samples at its code (so that what a wrong curve does,
  which depends on the code, cancels), its median per tile of a :data:`TILES` × :data:`TILES` grid
  about the median over the frame: one global response gives the same ratio in every tile, a local tone
  mapping (a gain that follows each frame's own low-frequency brightness) does not. The RMS over the
  tiles, the worst pair and its worst tile.

The bracket is reported when either exceeds its threshold (:data:`EXPOSURE_STOPS`,
:data:`LOCAL_GAIN_STOPS`). Frames that the alignment did not register break both measures as well (their
co-located samples are not the same scene points), so a report means "per-frame processing or
misregistration", and says how far and where.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .exposure import LOW_SIGNAL, ExposureCheck
from .noise import DEFAULT_NOISE, colocated_pairs, detect_white_levels, signal_of_codes, white_cutoff

__all__ = ["ProcessingCheck", "check_processing", "TILES", "EXPOSURE_STOPS", "LOCAL_GAIN_STOPS"]

#: Tiles per side of the local-gain grid.
TILES = 4
#: Fewest well-exposed samples a tile needs for its ratio to count.
MIN_TILE_SAMPLES = 100
#: A frame whose exposure from the pixels is this far (stops) from its metadata breaks fixed ratios.
EXPOSURE_STOPS = 0.5
#: RMS over the tiles of the tile ratios about the pair's (stops) beyond which the response is not global.
LOCAL_GAIN_STOPS = 0.1

_ROWS = ("top", "upper middle", "lower middle", "bottom")
_COLS = ("left", "centre left", "centre right", "right")


@dataclass(frozen=True)
class ProcessingCheck:
    """How far a bracket is from one global response and fixed exposure ratios.

    exposure_stops : largest |log2(exposure from the pixels / metadata)| over the verified frames
        (NaN when none could be verified); exposure_frame : that frame's index (None when NaN).
    local_gain_stops : largest over neighbouring pairs of the RMS over tiles of the tile's log2 ratio
        about the pair's (NaN when no pair had enough tiles); local_gain_pair : that pair (j, k);
        local_gain_tile : its worst tile (row, column) in the :data:`TILES` grid.
    """

    exposure_stops: float
    exposure_frame: int | None
    local_gain_stops: float
    local_gain_pair: tuple[int, int] | None
    local_gain_tile: tuple[int, int] | None

    @property
    def detected(self) -> bool:
        """True when the bracket does not follow one global response and fixed exposure ratios."""
        return bool(self.exposure_stops > EXPOSURE_STOPS or self.local_gain_stops > LOCAL_GAIN_STOPS)

    def describe(self, names: Sequence[str] | None = None) -> str:
        """One line: both measurements, with where (frame names from ``names``)."""
        def name(i: int) -> str:
            return names[i] if names is not None else f"frame {i}"

        parts = []
        if self.exposure_frame is not None:
            parts.append(f"exposure off its metadata by up to {self.exposure_stops:.2f} stop "
                         f"({name(self.exposure_frame)})")
        if self.local_gain_pair is not None and self.local_gain_tile is not None:
            j, k = self.local_gain_pair
            r, c = self.local_gain_tile
            parts.append(f"exposure ratio varies across the frame by {self.local_gain_stops:.2f} stop RMS "
                         f"({name(j)} to {name(k)}, most at the {_ROWS[r]} {_COLS[c]})")
        return "; ".join(parts) if parts else "not measurable (too few well-exposed samples)"

    def attribute(self) -> str:
        """The file attribute's value: the two figures and where, without frame names."""
        ex = "nan" if self.exposure_frame is None else f"{self.exposure_stops:.3f} frame {self.exposure_frame}"
        if self.local_gain_pair is None or self.local_gain_tile is None:
            loc = "nan"
        else:
            loc = (f"{self.local_gain_stops:.3f} frames {self.local_gain_pair[0]}-{self.local_gain_pair[1]} "
                   f"tile {self.local_gain_tile[0]},{self.local_gain_tile[1]} of {TILES}x{TILES}")
        return f"exposure_stops={ex}; local_gain_stops={loc}"


def _code_means(z: np.ndarray, d: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Per sample, the mean of ``d`` over the samples with its code ``z`` (``ok`` ones; 8-bit codes, or
    16-bit values in 256 bins): removing it leaves what the code alone does not explain (a curve's
    error depends on the code, a local tone mapping on the place)."""
    idx = (z.astype(np.int64) >> 8) if z.dtype == np.uint16 else z.astype(np.int64)
    cnt = np.bincount(idx[ok], minlength=256)
    tot = np.bincount(idx[ok], weights=d[ok], minlength=256)
    return (tot / np.maximum(cnt, 1))[idx]


def _tile_deviations(d: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Per tile of the ``TILES``×``TILES`` grid over the sample arrays (H×W×3 log ratios ``d``, mask
    ``ok``): the tile's median log ratio about the median over all, and the (row, column) of each tile;
    None with fewer than half the tiles measured."""
    h, w = d.shape[:2]
    if not ok.any():
        return None
    overall = float(np.median(d[ok]))
    ys = np.linspace(0, h, TILES + 1).astype(int)
    xs = np.linspace(0, w, TILES + 1).astype(int)
    devs, where = [], []
    for r in range(TILES):
        for c in range(TILES):
            m = ok[ys[r] : ys[r + 1], xs[c] : xs[c + 1]]
            if np.count_nonzero(m) < MIN_TILE_SAMPLES:
                continue
            devs.append(float(np.median(d[ys[r] : ys[r + 1], xs[c] : xs[c + 1]][m])) - overall)
            where.append((r, c))
    if len(devs) < TILES * TILES // 2:
        return None
    return np.asarray(devs), np.asarray(where)


def check_processing(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None,
    exposure: ExposureCheck | None,
) -> ProcessingCheck:
    """Measure a bracket's per-frame exposure deviation (from ``exposure``, the pixels' check of the
    metadata; None: not measured) and its local gain (tile ratios of neighbouring frames, registered by
    ``offsets``, through ``inverse_response``)."""
    times = np.asarray(times_s, dtype=np.float64)
    inv = np.asarray(inverse_response, dtype=np.float64)
    ex_stops, ex_frame = float("nan"), None
    if exposure is not None and np.isfinite(exposure.deviation_stops).any():
        dev = np.abs(np.nan_to_num(exposure.deviation_stops, nan=0.0))
        ex_frame = int(np.argmax(dev))
        ex_stops = float(dev[ex_frame])
    white = exposure.white if exposure is not None and exposure.white is not None else detect_white_levels(frames)
    cutoff = white_cutoff(white, DEFAULT_NOISE, None if frames[0].dtype == np.uint16 else inv)
    best: tuple[float, tuple[int, int], tuple[int, int]] | None = None
    for j, k, a, b in colocated_pairs(frames, times, offsets):
        d = np.empty(a.shape, np.float64)
        ok = np.empty(a.shape, bool)
        for c in range(3):
            sa = signal_of_codes(a[..., c], inv[c], int(white[c]))
            sb = signal_of_codes(b[..., c], inv[c], int(white[c]))
            ok[..., c] = (a[..., c] < cutoff[c]) & (b[..., c] < cutoff[c]) & (sa >= LOW_SIGNAL) & (sb >= LOW_SIGNAL)
            d[..., c] = np.log2(np.maximum(sb, 1e-30)) - np.log2(np.maximum(sa, 1e-30))
            d[..., c] -= _code_means(a[..., c], d[..., c], ok[..., c])
        tiles = _tile_deviations(d, ok)
        if tiles is None:
            continue
        devs, where = tiles
        rms = float(np.sqrt(np.mean(devs**2)))
        if best is None or rms > best[0]:
            worst = where[int(np.argmax(np.abs(devs)))]
            best = (rms, (j, k), (int(worst[0]), int(worst[1])))
    if best is None:
        return ProcessingCheck(ex_stops, ex_frame, float("nan"), None, None)
    return ProcessingCheck(ex_stops, ex_frame, best[0], best[1], best[2])
