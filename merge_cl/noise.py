"""Sensor noise model, white levels and noise-optimal merge weights.

Signal convention: ``s`` is the linear signal of a channel as a fraction of its
white level (``s = g(z) / g(white)``; 1 = clipping), the normalised exposure X
of the EMVA 1288 linear camera model. Its variance is

    var(s) = gain * s + read**2 + q(z)

with ``gain`` the inverse of the electrons collected at the white level (shot
noise, Poisson), ``read`` the read noise as a fraction of the white level, and
``q`` the quantisation variance of the code (Δs² / 12, Δs the step of ``s``
between neighbouring codes: for 8-bit data the slope of the inverse response).

Merged domain: the merge averages ``ln E``; one sample's variance there is
``var(s) / s²``, so its inverse-variance (Fisher information) weight is

    w(z) = s² / (gain * s + read**2 + q(z))

as in Granados et al., "Optimal HDR reconstruction with linear digital
cameras", CVPR 2010; Hasinoff et al., "Noise-optimal capture for high dynamic
range photography", CVPR 2010; Hanji et al., "Noise-aware merging of high
dynamic range image stacks without camera calibration", ECCV W 2020. The
weight depends on the frame only through its gain (ISO): for the same scene
radiance a longer exposure has the larger ``s`` and so the larger weight.

:class:`NoiseModel` is a plain dataclass of floats so that a per-camera
calibration can be stored; :func:`fit_noise` fits it to a bracket
(photon-transfer style: variance of co-located pixels of neighbouring frames
against level).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = [
    "NoiseModel",
    "DEFAULT_NOISE",
    "detect_white_levels",
    "white_cutoff",
    "quantisation_variance",
    "noise_weight_tables",
    "fit_noise",
    "NoiseFit",
    "MAX_NOISE_MISFIT",
]


@dataclass(frozen=True)
class NoiseModel:
    """``var(s) = gain·s + read²`` with ``s`` the signal as a fraction of the white level.

    gain : 1 / (electrons at the white level); shot noise.
    read : read noise rms as a fraction of the white level.
    """

    gain: float
    read: float

    def __post_init__(self) -> None:
        for name in ("gain", "read"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"noise model: {name} must be finite and >= 0, got {v!r}")
        if self.gain == 0 and self.read == 0:
            raise ValueError("noise model: gain and read noise cannot both be 0")

    @classmethod
    def from_electrons(cls, clip_electrons: float, read_electrons: float) -> "NoiseModel":
        """From the photon-transfer parameters: electrons at clipping and read noise (e⁻ rms)."""
        if not clip_electrons > 0:
            raise ValueError(f"noise model: electrons at clipping must be > 0, got {clip_electrons!r}")
        return cls(gain=1.0 / float(clip_electrons), read=float(read_electrons) / float(clip_electrons))

    def variance(self, s: np.ndarray | float) -> np.ndarray:
        """Variance of the normalised signal ``s`` (without quantisation)."""
        return self.gain * np.maximum(np.asarray(s, dtype=np.float64), 0.0) + self.read**2

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


#: Used when a bracket is too small or too uniform to fit a model: a typical
#: sensor (20 000 e⁻ at clipping, 3 e⁻ read noise — also the simulator's default).
DEFAULT_NOISE = NoiseModel.from_electrons(20000.0, 3.0)


def subsample(frame: np.ndarray, step: int) -> np.ndarray:
    """``frame[::step, ::step]`` as a contiguous array, by OpenCV's nearest-neighbour resize.

    The whole-step block goes through ``cv2.resize`` at exactly 1/step (several
    times faster than numpy's strided copy, which reads every cache line of the
    sampled rows in one thread); a last partial row or column is appended from
    the frame itself. tests/merge_cl/test_noise.py checks equality with the slice.
    """
    if step <= 1:
        return np.ascontiguousarray(frame)
    h, w = frame.shape[:2]
    nh, nw = h // step, w // step
    if nh == 0 or nw == 0:
        return np.ascontiguousarray(frame[::step, ::step])
    sub = cv2.resize(frame[: nh * step, : nw * step], (nw, nh), interpolation=cv2.INTER_NEAREST)
    if sub.ndim < frame.ndim:  # OpenCV drops a single channel axis
        sub = sub.reshape(nh, nw, *frame.shape[2:])
    if w > nw * step:
        sub = np.concatenate([sub, frame[: nh * step : step, nw * step : nw * step + 1]], axis=1)
    if h > nh * step:
        sub = np.concatenate([sub, frame[nh * step : nh * step + 1, ::step]], axis=0)
    return sub


def detect_white_levels(frames: Sequence[np.ndarray], min_share: float = 1e-3) -> np.ndarray:
    """Per-channel white level (the code where the sensor or encoder clips), from the data.

    The largest value of a channel over all frames is the white level when at
    least ``min_share`` of the pixels of some frame sit at it and that count is
    at least 4× the mean count of the 8 values below (a clipping pile-up, not
    the tail of a distribution); otherwise nothing clipped and the nominal full scale is used
    (255 for 8-bit, the smallest ``2^b − 1`` ≥ the maximum for 16-bit, so
    12- and 14-bit raw stored in uint16 get 4095 and 16383).
    """
    is16 = frames[0].dtype == np.uint16
    white = np.empty(3, dtype=np.int64)
    step = max(1, int(np.sqrt(frames[0].shape[0] * frames[0].shape[1] / 250_000)))
    # per frame and channel (its top value, the count at it, the mean count of the 8 values
    # below, pixels), from a subsample (a pile-up shows in one just as well), one frame's
    # subsample alive at a time; 8-bit: from cv2.calcHist, 16-bit: the top values counted directly
    tops = []
    for f in frames:
        sub = subsample(f, step)
        per = []
        for c in range(3):
            if is16:
                ch = sub[..., c]
                top = int(ch.max())
                at = float(np.count_nonzero(ch == top))
                below = np.count_nonzero((ch >= top - 8) & (ch < top)) / 8.0
                size = float(ch.size)
            else:
                h = cv2.calcHist([sub], [c], None, [256], [0, 256]).ravel()
                top = int(np.flatnonzero(h)[-1])
                at = float(h[top])
                below = float(h[max(top - 8, 0):top].sum()) / 8.0
                size = float(h.sum())
            per.append((top, at, below, size))
        tops.append(per)
        del sub
    for c in range(3):
        vmax = max(t[c][0] for t in tops)
        pile = 0.0
        for t in tops:
            top, at, below, size = t[c]
            # a frame whose top is below vmax has none at vmax: no pile-up there
            if top == vmax and at >= 4.0 * below:  # a peak at the top, not the tail of a distribution
                pile = max(pile, at / size)
        if pile >= min_share and vmax >= 2:  # a pile-up at code 1 is a dark frame, not clipping
            white[c] = vmax
        elif is16:
            white[c] = (1 << max(2, int(vmax).bit_length())) - 1  # >= 3: an all-dark channel still merges
        else:
            white[c] = 255
    return white


def white_cutoff(
    white: np.ndarray,
    noise: NoiseModel,
    inverse_response: np.ndarray | None = None,
    k_sigma: float = 3.0,
) -> np.ndarray:
    """First code per channel that is no longer trusted: the white level less a margin.

    Margin: ``k_sigma`` standard deviations of the noise at the white level
    (a sample that close to the white level may have been clipped, which
    biases it low). For 16-bit (linear) data the noise is in DN of the white
    level; for 8-bit data (``inverse_response`` given) it is converted to codes
    through the slope of the inverse response just below the white level,
    and the margin is at least 2 codes (JPEG ringing next to clipped areas).
    16-bit margins are at least 1 DN.
    """
    white = np.asarray(white, dtype=np.int64)
    sigma = float(np.sqrt(noise.gain + noise.read**2))
    if inverse_response is None:
        margin = np.maximum(np.ceil(k_sigma * sigma * white.astype(np.float64)), 1.0)
    else:
        g = np.asarray(inverse_response, dtype=np.float64)
        ch = np.arange(3)
        gw = g[ch, white]
        step = (gw - g[ch, np.maximum(white - 1, 0)]) / gw
        margin = np.maximum(np.ceil(k_sigma * sigma / np.maximum(step, 1e-12)), 2.0)
        margin = np.minimum(margin, 32.0)
    return np.maximum(white - margin.astype(np.int64), 1)


def quantisation_variance(inverse_response: np.ndarray, white: np.ndarray) -> np.ndarray:
    """Quantisation variance of ``s`` per channel and 8-bit code (3×256): (Δs)² / 12.

    Δs is the central difference of the inverse response (one-sided at the
    ends), normalised by its value at the white level.
    """
    g = np.asarray(inverse_response, dtype=np.float64)
    gw = g[np.arange(3), np.asarray(white, dtype=np.intp)][:, None]
    step = np.gradient(g, axis=1) / gw
    return step**2 / 12.0


def noise_weight_tables(
    inverse_response: np.ndarray,
    white: np.ndarray,
    cutoff: np.ndarray,
    noise: Sequence[NoiseModel],
) -> np.ndarray:
    """Inverse-variance weights of ``ln E`` per frame, channel and 8-bit code (n×3×256).

    ``noise[k]`` is frame k's model (frames differ only by ISO gain, if at all).
    Zero at code 0 and from ``cutoff[c]`` up.
    """
    g = np.asarray(inverse_response, dtype=np.float64)
    gw = g[np.arange(3), np.asarray(white, dtype=np.intp)][:, None]
    s = g / gw
    q = quantisation_variance(g, white)
    codes = np.arange(256)[None, :]
    valid = (codes > 0) & (codes < np.asarray(cutoff)[:, None])
    out = np.empty((len(noise), 3, 256))
    for k, nm in enumerate(noise):
        out[k] = np.where(valid, s**2 / (nm.variance(s) + q), 0.0)
    return out


def signal_of_codes(z: np.ndarray, g_c: np.ndarray, white_c: int) -> np.ndarray:
    """Normalised linear signal ``g(z) / g(white)`` of one channel's codes (float64).

    8-bit codes index ``g_c``; 16-bit values are read on the same 0..255 scale
    (v / 257) with linear interpolation, as the merge kernel does.
    """
    if z.dtype == np.uint8:
        return g_c[z] / g_c[white_c]
    codes = np.arange(256.0)
    return np.interp(z / 257.0, codes, g_c) / np.interp(white_c / 257.0, codes, g_c)


def _overlap(a: np.ndarray, b: np.ndarray, oa: tuple[int, int], ob: tuple[int, int], step: int):
    """Co-located samples of two frames with alignment offsets (output coords x: a[x − oa], b[x − ob]),
    every ``step``-th row and column of their overlap, as contiguous arrays."""
    h, w = a.shape[:2]
    dx0, dy0 = max(oa[0], ob[0], 0), max(oa[1], ob[1], 0)
    dx1, dy1 = min(w + oa[0], w + ob[0], w), min(h + oa[1], h + ob[1], h)
    if dx1 - dx0 < 2 or dy1 - dy0 < 2:
        return None
    # equal to a[y0:y1:step, x0:x1:step], contiguous: the callers' per-channel reads are then cheap
    sa = subsample(a[dy0 - oa[1] : dy1 - oa[1], dx0 - oa[0] : dx1 - oa[0]], step)
    sb = subsample(b[dy0 - ob[1] : dy1 - ob[1], dx0 - ob[0] : dx1 - ob[0]], step)
    return sa, sb


def colocated_pairs(
    frames: Sequence[np.ndarray],
    times_s: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None,
    max_samples: int = 60_000,
):
    """Yield ``(j, k, a, b)`` for neighbours in exposure order (j shorter): co-located, subsampled samples."""
    n = len(frames)
    offs = [(0, 0)] * n if offsets is None else [tuple(int(v) for v in o) for o in offsets]
    h, w = frames[0].shape[:2]
    step = max(1, int(np.sqrt(h * w / max_samples)))
    order = np.argsort(times_s, kind="stable")
    for j, k in zip(order[:-1], order[1:]):
        pair = _overlap(frames[j], frames[k], offs[j], offs[k], step)
        if pair is not None:
            yield int(j), int(k), pair[0], pair[1]


def _unit_key(v: np.ndarray) -> np.ndarray:
    """``v`` mapped monotonically into [0, 0.5]: added to an integer bin index it sorts by (bin, v)."""
    lo, hi = float(v.min()), float(v.max())
    return (v - lo) * (0.5 / (hi - lo)) if hi > lo else np.zeros_like(v)


def _sorted_medians(v: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Median of each run ``v[s:s+n]`` of a sequence sorted within runs (np.median's value)."""
    lo = v[starts + (counts - 1) // 2]
    hi = v[starts + counts // 2]
    return (lo + hi) / 2.0


def _level_stats(
    d: np.ndarray, idx: np.ndarray, xg: np.ndarray, qv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per level bin of the differences ``d`` (bin ``idx`` per sample): the bins present, their
    sample counts, the MAD of ``d`` about the bin median, and the bin means of ``xg`` and ``qv``.

    Vectorised over the bins: one sort groups the samples by bin and orders each
    bin by d (np.median's value is read at the middle index), a second orders
    |d − median| within the bins.
    """
    counts_all = np.bincount(idx)
    bins = np.flatnonzero(counts_all)
    counts = counts_all[bins]
    starts = np.cumsum(counts) - counts
    by = np.argsort(idx + _unit_key(d))
    ds = d[by]
    med = _sorted_medians(ds, starts, counts)
    dev = np.abs(ds - np.repeat(med, counts))
    mad = _sorted_medians(dev[np.argsort(idx[by] + _unit_key(dev))], starts, counts)
    xg_mean = np.bincount(idx, weights=xg)[bins] / counts
    qv_mean = np.bincount(idx, weights=qv)[bins] / counts
    return bins, counts, mad, xg_mean, qv_mean


def _weighted_sorted_medians(v: np.ndarray, w: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Median of each run of ``v`` (sorted within runs, ``w`` copies of each value; run
    ``i`` spans entries ``starts[i]`` .. and holds ``counts[i]`` copies in all):
    the value ``np.median`` gives for the expanded samples."""
    cw = np.cumsum(w)
    base = np.concatenate([[0], cw])[starts]  # copies before each run
    lo = v[np.searchsorted(cw, base + (counts - 1) // 2, side="right")]
    hi = v[np.searchsorted(cw, base + counts // 2, side="right")]
    return (lo + hi) / 2.0


def joint_code_histogram(a: np.ndarray, b: np.ndarray, channel: int, cutoff: int) -> np.ndarray:
    """Counts of the code pairs ``(a[..., channel], b[..., channel])`` of two 8-bit RGB sample
    arrays (same shape) whose codes both lie in ``1 .. cutoff − 1``: a 256 × 256 int64 array, row
    ``za``, column ``zb``, float32 counts (exact: a pair has far fewer than 2^24 samples).

    One ``cv2.calcHist`` over the two images (its channel list runs on from the first image's
    channels into the second's), then the rows and columns outside the code range set to 0 — the
    same counts as ``np.bincount`` of the masked samples (tests/merge_cl/test_noise.py checks it).
    """
    hist = cv2.calcHist([a, b], [channel, a.shape[2] + channel], None, [256, 256], [0, 256, 0, 256])
    hist[0, :] = 0
    hist[:, 0] = 0
    hist[cutoff:, :] = 0
    hist[:, cutoff:] = 0
    return hist


def _level_stats_8bit(
    za: np.ndarray, zb: np.ndarray, r: float, s_of_code: np.ndarray, q_of_code: np.ndarray,
    bin_of_code: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_level_stats` of the 8-bit samples ``za``, ``zb`` from their joint code histogram
    (:func:`_level_stats_of_histogram`)."""
    hist = np.bincount(za.astype(np.intp) * 256 + zb, minlength=65536)
    return _level_stats_of_histogram(hist, r, s_of_code, q_of_code, bin_of_code)


def _bin_major_order(idx: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``np.lexsort((v, idx))``: by bin, then by value — as two stable argsorts (lexsort is ~10×
    slower on the few thousand cells of a pair)."""
    by = np.argsort(v, kind="stable")
    return by[np.argsort(idx[by], kind="stable")]


def _level_stats_of_histogram(
    hist: np.ndarray, r: float, s_of_code: np.ndarray, q_of_code: np.ndarray, bin_of_code: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_level_stats` of an 8-bit pair from its joint code histogram (65536 counts, za·256 + zb).

    Every sample's ``d = s(zb) − r·s(za)``, level bin and regressors are functions
    of the code pair, so the statistics are those of the (za, zb) cells weighted by
    their counts: the medians and MADs are exactly the per-sample ones; the means
    differ only by summation order. Sorting the occupied cells (a few thousand)
    instead of the samples (tens of thousands) is what makes it faster.
    """
    hist = hist.ravel()
    cells = np.flatnonzero(hist > 0)  # through a bool mask: several times faster than on the counts
    w = hist[cells].astype(np.int64)
    ca, cb = cells >> 8, cells & 255
    sa, sb = s_of_code[ca], s_of_code[cb]
    d = sb - r * sa
    idx = bin_of_code[cb]
    counts_all = np.bincount(idx, weights=w).astype(np.int64)
    bins = np.flatnonzero(counts_all)
    counts = counts_all[bins]
    cells_per_bin = np.bincount(idx)[bins]
    starts = np.cumsum(cells_per_bin) - cells_per_bin  # each bin's first cell in (bin, value) order
    by = _bin_major_order(idx, d)
    med = _weighted_sorted_medians(d[by], w[by], starts, counts)
    dev = np.abs(d - med[np.searchsorted(bins, idx)])
    by2 = _bin_major_order(idx, dev)
    mad = _weighted_sorted_medians(dev[by2], w[by2], starts, counts)
    xg_mean = np.bincount(idx, weights=w * (sb + r * r * sa))[bins] / counts
    qv_mean = np.bincount(idx, weights=w * (q_of_code[cb] + r * r * q_of_code[ca]))[bins] / counts
    return bins, counts, mad, xg_mean, qv_mean


#: Largest median misfit (|ln(measured / predicted variance)| over the level bins the fit kept) at which
#: a fitted model still describes a bracket: ×1.3. It lies above what simulated sensor brackets reach with
#: or without a moving object, and below what JPEG-compressed frames and film scans give, where hat × Δt
#: beats the fitted model's weights (docs/design.md, "Design choices").
MAX_NOISE_MISFIT = float(np.log(1.3))
#: Fewer level bins than this are too little evidence to judge a fit.
MIN_MISFIT_BINS = 6


@dataclass(frozen=True)
class NoiseFit:
    """A fitted model and how well it describes the bracket it came from.

    misfit : median over the level bins of |ln(measured / predicted variance)|
        (NaN when the fallback was returned: too few bins).
    bins : number of level bins (pair × channel × level) the fit saw.
    """

    model: NoiseModel
    misfit: float
    bins: int

    @property
    def describes_data(self) -> bool:
        """False when the bracket's variances follow the model too poorly for inverse-variance weights."""
        return not (self.bins >= MIN_MISFIT_BINS and self.misfit > MAX_NOISE_MISFIT)


def nnls_two(a: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``argmin ||a x - y||`` over ``x >= 0`` for an N×2 ``a``: the non-negative least squares of
    Lawson & Hanson ("Solving Least Squares Problems", 1974, ch. 23) for two unknowns, solved exactly.

    The problem is convex, so its optimum is the unconstrained least-squares solution when that is
    non-negative, else the better of the two solutions on the faces ``x0 = 0`` and ``x1 = 0`` (each a
    one-unknown fit clipped at 0). :func:`scipy.optimize.nnls` gives the same solution, but importing
    ``scipy.optimize`` costs a command-line merge about half a second of CPU, more than the whole fit.
    """
    a = np.asarray(a, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or y.shape != (a.shape[0],):
        raise ValueError(f"nnls_two: a must be N×2 and y of length N, got {a.shape} and {y.shape}")
    x = np.linalg.lstsq(a, y, rcond=None)[0]
    if np.all(x >= 0):
        return x
    best, best_r = np.zeros(2), float(y @ y)
    for i in range(2):
        col = a[:, i]
        den = float(col @ col)
        if den <= 0:
            continue
        cand = np.zeros(2)
        cand[i] = max(0.0, float(col @ y) / den)
        r = float(np.sum((a @ cand - y) ** 2))
        if r < best_r:
            best, best_r = cand, r
    return best


def _level_bins(frames: Sequence[np.ndarray], times: np.ndarray, g: np.ndarray, white: np.ndarray,
                cutoff: np.ndarray, offsets: Sequence[tuple[int, int]] | None,
                fallback: NoiseModel) -> tuple[list, list, list, list, list]:
    """The level bins of :func:`fit_noise`'s photon-transfer fit, over neighbouring pairs and channels.

    Returns per bin with enough samples: the design row ``[signal, 1 + r²]`` and the robust variance
    less quantisation, both divided by the ``fallback`` model's prediction (so the fit is on the
    relative residual); the bin's group ``channel * 100 + level``; that scale; its quantisation variance.
    8-bit frames are binned through their joint code histogram, raw frames sample by sample."""
    is8 = frames[0].dtype == np.uint8
    q_tab = quantisation_variance(g, white) if is8 else None
    rows, ys, groups, scales, qvs = [], [], [], [], []
    edges = np.geomspace(1e-3, 1.0, 25)
    if is8:
        s_of_code = [signal_of_codes(np.arange(256, dtype=np.uint8), g[c], int(white[c])) for c in range(3)]
        bin_of_code = [np.digitize(s_of_code[c], edges) for c in range(3)]
    for j, k, a, b in colocated_pairs(frames, times, offsets):
        r = times[k] / times[j]
        for c in range(3):
            if is8:
                hist = joint_code_histogram(a, b, c, int(cutoff[c]))
                if int(hist.sum()) < 200:
                    continue
                bins, counts, mad, xg_all, qv_all = _level_stats_of_histogram(
                    hist, r, s_of_code[c], q_tab[c], bin_of_code[c])
            else:
                za, zb = a[..., c].ravel(), b[..., c].ravel()
                ok = (za > 0) & (zb > 0) & (za < cutoff[c]) & (zb < cutoff[c])
                if np.count_nonzero(ok) < 200:
                    continue
                za, zb = za[ok], zb[ok]
                sa = signal_of_codes(za, g[c], int(white[c]))
                sb = signal_of_codes(zb, g[c], int(white[c]))
                qv = 1.0 / (12.0 * float(white[c]) ** 2)
                bins, counts, mad, xg_all, qv_all = _level_stats(
                    sb - r * sa, np.digitize(sb, edges), sb + r * r * sa, np.full(sa.shape, qv + r * r * qv))
            xr = 1.0 + r * r
            for bi, cnt, mv, xg, qv in zip(bins, counts, mad, xg_all, qv_all):
                if cnt < 100:
                    continue
                var = float((1.4826 * mv) ** 2)
                scale = float(xg) * fallback.gain + xr * fallback.read**2 + float(qv)
                rows.append([float(xg) / scale, xr / scale])
                ys.append((var - float(qv)) / scale)
                groups.append(c * 100 + int(bi))
                scales.append(scale)
                qvs.append(float(qv))
    return rows, ys, groups, scales, qvs


def fit_noise(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    white: np.ndarray,
    cutoff: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None = None,
    fallback: NoiseModel = DEFAULT_NOISE,
) -> NoiseFit:
    """Fit ``gain`` and ``read`` to a bracket (photon transfer across frames), with the fit's misfit.

    For neighbouring frames j, k (t_k > t_j, ratio r) and co-located samples
    unclipped in both, ``d = s_k − r·s_j`` has variance
    ``gain·(s_k + r²·s_j) + read²·(1 + r²) + q_k + r²·q_j``. The samples are
    binned by level; each bin's variance is taken robustly (1.4826 · MAD about
    the bin median, so motion, misalignment and a slightly wrong ratio do
    not inflate it) and ``gain``, ``read²`` solved by non-negative least squares
    on the relative residual (:func:`nnls_two`). Robustness to moving objects: a moving object
    fills the level bins of its own radiance in one pair of frames only, so
    per channel and level a pair whose variance exceeds twice the median over
    the pairs is dropped; then bins more than 1.5× (or 3 median residuals)
    off the fit are dropped and the fit repeated. Returns ``fallback`` when fewer than 3 bins hold
    enough samples. The misfit (:class:`NoiseFit`) is the median over all bins of the final fit's
    |ln(measured / predicted)|: a camera whose processing (JPEG, film scanning) does not follow the
    shot + read + quantisation model shows it there (:data:`MAX_NOISE_MISFIT`).
    """
    times = np.asarray(times_s, dtype=np.float64)
    g = np.asarray(inverse_response, dtype=np.float64)
    rows, ys, groups, scales, qvs = _level_bins(frames, times, g, white, cutoff, offsets, fallback)
    if len(rows) < 3:
        return NoiseFit(fallback, float("nan"), len(rows))
    a, y = np.asarray(rows), np.asarray(ys)
    # A moving object (or misregistration) only adds variance, in the pairs it
    # moved in: per channel and level, the noise is the lower envelope over the
    # pairs -- drop pairs whose variance is over twice the smallest positive one.
    # (Twice the median failed when the object moved in half the pairs: a
    # 5-frame bracket's fit came out with 28× the true shot noise.)
    grp = np.asarray(groups)
    keep = np.ones(len(y), bool)
    for gv in np.unique(grp):
        m = grp == gv
        if m.sum() >= 3:
            pos = y[m][y[m] > 0]
            keep[m] = y[m] <= 2.0 * (np.min(pos) if pos.size else np.median(y[m]))
    for _ in range(4):  # drop bins a moving object or a bad ratio inflated, refit
        sol = nnls_two(a[keep], y[keep])
        pred = a @ sol
        resid = np.abs(np.log(np.maximum(y, 1e-12) / np.maximum(pred, 1e-12)))
        new_keep = resid < max(np.log(1.5), np.median(resid[keep]) * 3.0)
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    gain, read2 = float(sol[0]), float(sol[1])
    if not (np.isfinite(gain) and np.isfinite(read2)) or gain + read2 <= 0:
        return NoiseFit(fallback, float("nan"), len(y))
    pred = a @ sol
    # misfit on the whole variance (quantisation included, so bins it dominates do not blow up the ratio),
    # over the bins the fit kept (a moving object's bins are what the filters above are for)
    sc, qq = np.asarray(scales), np.asarray(qvs)
    measured, predicted = y * sc + qq, pred * sc + qq
    ok = keep & (measured > 0) & (predicted > 0)
    misfit = float(np.median(np.abs(np.log(measured[ok] / predicted[ok])))) if ok.any() else float("nan")
    return NoiseFit(NoiseModel(gain=gain, read=float(np.sqrt(read2))), misfit, len(y))
