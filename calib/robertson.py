"""Camera response recovery by maximum likelihood, Robertson, Borman & Stevenson 2003.

Robertson, Borman & Stevenson 2003, "Estimation-theoretic approach to dynamic
range enhancement using multiple exposures", Journal of Electronic Imaging
12(2), sec. 3: with codes ``z_ij`` of pixel ``i`` in frame ``j``, exposure
times ``t_j`` and the inverse response ``I(z)`` (relative exposure per code),
minimise

    sum_ij w(z_ij) (I(z_ij) - t_j E_i)^2

by alternating the two closed-form steps (eqs. 8 and 10 of the paper)

    E_i  = sum_j w(z_ij) t_j I(z_ij) / sum_j w(z_ij) t_j^2
    I(m) = mean of t_j E_i over all (i, j) with z_ij = m

and renormalising ``I`` after every round (the paper fixes ``I(128) = 1``,
as does :mod:`calib.curve`).  Choices where the paper is silent or where this
implementation differs, all deliberate:

* **Data = histogram tuples, weighted by pixel share.**  Instead of visiting
  every pixel of every frame (OpenCV's ``CalibrateRobertson`` does, and takes
  over a minute on 12 MP), the solver runs on every informative code tuple of
  the bracket's histograms (Grossberg & Nayar 2003, see
  :func:`calib.sampling.quantile_tuples`), each weighted by the share of
  pixels it stands for.  For an aligned static scene whose brightness transfer
  between exposures is monotone that is the same data, at most
  ``P * 255 + 1`` rows per channel whatever the image size, it needs no pixel
  correspondence (shake and misregistration do not corrupt it) and it is
  deterministic.
* **Weights**: the paper's Gaussian-like ``w(z) = exp(-4 (z - 127.5)^2 /
  127.5^2)``; codes outside ``lo..hi`` (default 3..238) get weight 0 and
  never enter the ``I(m)`` update (censored, as clipped codes are in
  :mod:`calib.debevec`); the curve there is extrapolated.  Why a margin and
  not just 0 and 255: ``E_i`` weights frame ``j`` by ``w t_j^2``, so the
  longest unclipped exposure — the one whose code is nearest clipping —
  dominates every estimate.  On JPEG frames the codes next to a clipped area
  (ringing, 4:2:0 chroma bleeding from saturated neighbours) are not the
  scene's: with only 0/255 censored the ML rounds *follow* that data far
  off the true curve; censoring 239..254 and 1..2 brings the objective back
  to the level of lossless frames (blue stays as far off as Debevec's,
  4:2:0 chroma).  On lossless frames the margin changes nothing measurable.
* **Start**: the Debevec–Malik curve of the same bracket (``init="debevec"``,
  default) or the paper's linear ``I(z) = z / 128`` (``init="linear"``).
  Brackets 2 stops apart split the codes into chains ``m, 4m, 16m …`` that
  the ML objective couples only through sub-code overlaps, so the plain
  iteration's leading eigenvalue gap is tiny: from a linear start thousands
  of rounds leave it visibly off the truth, and so is its exact fixed point.  A good start plus the prior below makes the rounds refinements.
* **Smoothness prior** (a deviation from the paper, like Debevec's lambda):
  after each ``I(m)`` update, ``ln I`` is replaced by the minimiser of
  ``sum_m c_m (g_m - ln I_m)^2 + smoothness^2 sum (second differences of g)^2``
  with ``c_m`` the per-code data mass times ``w(m)`` (mean 1), a banded
  sparse solve; ``smoothness=0`` gives the paper's plain iteration.
* **Stop**: when a round lowers the normalised ML objective
  ``sum n w (I(z) - t E)^2 / sum n w I(z)^2`` by less than the share ``tol``
  of its value (default ``1e-3``; an increase — possible through the
  smoothness prior — also stops), or after ``max_iter`` rounds (default 100);
  the rounds and whether the threshold was reached are reported in
  ``params``.  A criterion on the change of ``ln I`` (the previous one) never
  fired: the iteration has modes that contract very slowly, so ``ln I``
  creeps for thousands of rounds while the objective has stopped improving
  and the curve's error does not change.  A capped run still returns its current estimate.
* **Overlap**: a tuple with a single code in ``lo..hi`` is reproduced
  exactly by its own ``E_i`` whatever ``I`` is (``t_j E_i = I(z_ij)``), so it
  carries no information and, kept in the ``I(m)`` update, only pulls ``I(m)``
  towards its previous value.  Only tuples with two or more codes in
  ``lo..hi`` enter the update and make a code constrained; a channel whose
  such tuples give fewer than 255 code differences (frames that do not overlap
  in brightness: the iteration would return a flat curve with residual ~0)
  is refused with ``ValueError`` (:func:`calib.debevec.overlap_rows`).
* **Unconstrained codes**: codes no such tuple hit get ``ln I``
  interpolated linearly between the neighbouring constrained codes; below the
  first / above the last constrained code ``ln I`` is extrapolated linearly
  (shared with :mod:`calib.debevec`); all are flagged in
  ``ResponseCurve.unconstrained``.
* **Monotonicity**: weighted isotonic regression of ``ln I`` as in
  :mod:`calib.debevec`, then strictly increasing by ``1e-9 z``.
* **Residual**: RMS over the data of ``ln I(z_ij) - ln(t_j E_i)``, weighted by
  ``w(z_ij)`` and the pixel share (natural-log units, comparable with the
  Debevec solver's residual).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.linalg import spsolve

from .curve import N_CODES, NORM_CODE, ResponseCurve, bound_extrapolation
from .debevec import (_channel_label, _checked_histograms, _extrapolate_ends, _monotone, _validate_times,
                      calibrate_debevec, calibrate_debevec_histograms, counted_pairs, overlap_rows)
from .sampling import (as_frame_list, bracket_cdfs, pair_histograms, pair_quantile_tuples, pair_weighted_rows,
                       quantile_tuples, tuples_from_cdfs)

__all__ = ["calibrate_robertson", "calibrate_robertson_histograms", "robertson_weights", "solve_robertson_channel"]

METHOD = "robertson-2003/grossberg-nayar-2003-histogram-tuples"


def robertson_weights(lo: int = 1, hi: int = 254) -> NDArray[np.float64]:
    """Robertson et al. 2003 weights ``exp(-4 (z - 127.5)^2 / 127.5^2)``, 0 outside ``lo..hi`` (censored)."""
    z = np.arange(N_CODES, dtype=np.float64)
    w = np.exp(-4.0 * (z - 127.5) ** 2 / 127.5**2)
    w[:lo] = 0.0
    w[hi + 1 :] = 0.0
    return w


def solve_robertson_channel(
    codes: NDArray[np.uint8],
    counts: NDArray[np.float64],
    times_s: NDArray[np.float64],
    weights: NDArray[np.float64],
    tol: float = 1e-3,
    max_iter: int = 100,
    smoothness: float = 1.0,
    init: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], int, bool]:
    """Robertson's alternating ML iteration for one channel.

    ``codes`` ``(T, P)`` uint8 (row ``i`` = one scene point in the ``P``
    frames), ``counts`` ``(T,)`` the number (or share) of pixels behind each
    row, ``times_s`` ``(P,)`` seconds, ``weights`` ``(256,)`` with 0 at the
    censored codes.  Returns ``(I, constrained, iterations, converged)``:
    ``I`` ``(256,)`` with ``I[128] == 1`` (values at unconstrained codes are
    not meaningful yet), ``constrained`` the codes with positive weight that
    occur in a row with at least two such codes (only those rows enter the
    update; a row with one weighted code is fitted exactly by its own
    ``E_i``).  Stops when a round lowers the normalised objective
    ``sum n w (I(z) - t E)^2 / sum n w I(z)^2`` by less than the share ``tol``
    of its value (or raises it), or after ``max_iter`` rounds.
    """
    z = codes.astype(np.intp)
    w = weights[z]  # (T, P)
    t = times_s[None, :]
    n = np.broadcast_to(counts[:, None], z.shape)
    use = (w > 0) & ((w > 0).sum(axis=1) >= 2)[:, None]
    zu, nu = z[use], n[use]
    mass = np.bincount(zu, weights=nu, minlength=N_CODES)
    constrained = mass > 0
    if not constrained[NORM_CODE] and smoothness <= 0:  # with smoothness the curve spans the gap to it
        raise ValueError(
            f"code {NORM_CODE} never occurs unclipped in the bracket; the curve cannot be normalised there "
            "without smoothness"
        )
    conf = mass * weights
    conf = conf / conf[constrained].mean()
    if init is None:
        inv = np.arange(N_CODES, dtype=np.float64) / NORM_CODE
        inv[0] = 0.5 / NORM_CODE
    else:
        inv = np.asarray(init, dtype=np.float64) / float(init[NORM_CODE])
    wt = w * t
    den_e = (wt * t).sum(axis=1)
    ok_rows = den_e > 0
    converged = False
    it = 0
    wn = w[use] * nu
    obj_prev = np.inf
    while it < max_iter:
        it += 1
        e = np.zeros(z.shape[0])
        e[ok_rows] = (wt * inv[z]).sum(axis=1)[ok_rows] / den_e[ok_rows]
        x = (e[:, None] * t)[use]
        iz = inv[zu]
        obj = float((wn * (iz - x) ** 2).sum() / (wn * iz**2).sum())
        if np.isfinite(obj_prev) and obj_prev - obj <= tol * obj_prev:
            converged = True
            break
        obj_prev = obj
        num = np.bincount(zu, weights=nu * x, minlength=N_CODES)
        mean = num[constrained] / mass[constrained]
        if (mean <= 0).any():
            raise ValueError("Robertson iteration produced a non-positive exposure; the bracket is degenerate")
        if smoothness > 0:
            g = _smooth_log(np.log(mean), conf[constrained], constrained, smoothness)
        else:
            g = np.full(N_CODES, 0.0)
            g[constrained] = np.log(mean)
        inv = np.exp(g - g[NORM_CODE])
    return inv, constrained, it, converged


def _smooth_log(
    log_mean: NDArray[np.float64], conf: NDArray[np.float64], constrained: NDArray[np.bool_], smoothness: float
) -> NDArray[np.float64]:
    """``argmin_g sum_m conf_m (g_m - log_mean_m)^2 + smoothness^2 sum_z (g_{z-1} - 2 g_z + g_{z+1})^2``.

    Data terms only at the constrained codes; the second differences span all
    256 codes (interpolating the gaps).  A banded symmetric solve.
    """
    a = np.zeros(N_CODES)
    b = np.zeros(N_CODES)
    a[constrained] = conf
    b[constrained] = conf * log_mean
    d2 = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(N_CODES - 2, N_CODES))
    lhs = (sp.diags(a) + smoothness**2 * (d2.T @ d2)).tocsc()
    return spsolve(lhs, b)


def _fill_log(g: NDArray[np.float64], constrained: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Linear interpolation of ``g`` across interior codes that are not constrained."""
    idx = np.flatnonzero(constrained)
    out = g.copy()
    inner = np.arange(idx[0], idx[-1] + 1)
    out[inner] = np.interp(inner, idx, g[idx])
    return out


def _tuples(
    flist: list[NDArray[np.uint8]],
    times: NDArray[np.float64],
    sampling: str,
    mask: NDArray[np.bool_] | None,
    offsets: Sequence[tuple[int, int]] | None,
    clip_radius: int,
) -> tuple[list[tuple[NDArray[np.uint8], NDArray[np.float64]]], dict]:
    """Per channel ``(codes (T, P), widths (T,))`` of ``sampling``, and the Debevec start's sampling options
    (which reuse the histograms read here). ``"both"``: the whole bracket's tuples and the pairs' in one set,
    each set's widths summing to at most 1 per pair or bracket."""
    if sampling not in ("bracket", "pairs", "both"):
        raise ValueError(f"sampling must be 'bracket', 'pairs' or 'both', got {sampling!r}")
    parts, start_kw = [], {}
    if sampling in ("bracket", "both"):
        cdfs = bracket_cdfs(flist, mask)  # once: the Debevec start reads the same histograms
        parts.append(quantile_tuples(flist, mask, cdfs))
        start_kw = {"cdfs": cdfs}
    if sampling in ("pairs", "both"):
        pairs = pair_histograms(flist, times, mask, offsets, clip_radius)  # once: the Debevec start reads them too
        parts.append(pair_quantile_tuples(flist, times, pairs=pairs))
        start_kw = {"sampling": sampling, "offsets": offsets, "clip_radius": clip_radius, "pairs": pairs}
    if len(parts) == 1:
        return parts[0], start_kw
    return [(np.concatenate((a[0], b[0])), np.concatenate((a[1], b[1]))) for a, b in zip(*parts)], start_kw


def _fit_channel(codes, widths, tied, times, weights, c, tol, max_iter, smoothness, start, span, min_slope):
    """One channel: Robertson's iteration, the filled, extrapolated, monotone ``ln I``, its unconstrained
    codes, the iteration count, convergence, and the weighted squared residual with E re-estimated."""
    inv, constrained, it, conv = solve_robertson_channel(codes, widths, times, weights, tol, max_iter, smoothness,
                                                         start)
    if constrained.sum() < 2:
        raise ValueError(
            f"channel {c}: fewer than 2 unclipped codes in the bracket; it carries no usable "
            "response information"
        )
    g = _fill_log(np.log(np.where(constrained, inv, 1.0)), constrained)
    g = _extrapolate_ends(g, constrained, span, min_slope)
    hits = np.bincount(codes[tied].ravel(), minlength=N_CODES).astype(np.float64)
    g = _monotone(g, 1.0 + hits)
    w = weights[codes]
    x = np.exp(g)[codes]
    den = (w * times**2).sum(axis=1)
    ok = den > 0
    e = (w * times * x).sum(axis=1)[ok] / den[ok]
    r = np.log(x[ok]) - np.log(np.maximum(e[:, None] * times, 1e-300))
    ww = w[ok] * widths[ok, None]
    return g, ~constrained, it, conv, float((ww * r**2).sum()), float(ww.sum())


def _overlap_ties(tuples: list, weights: NDArray[np.float64], lo: int, hi: int) -> list:
    """Each channel's rows tied by a shared uncensored code (:func:`calib.debevec.overlap_rows`).

    Raises ``ValueError`` naming the channel when every pixel is clipped or the frames do not overlap."""
    n_ch = len(tuples)
    ties = []
    for c, (codes, _) in enumerate(tuples):
        if codes.shape[0] == 0:
            raise ValueError(f"channel {c}: every pixel is clipped in every frame; no response information")
        ties.append(overlap_rows(codes, weights > 0, _channel_label(c, n_ch), f"{lo}..{hi}"))
    return ties


def _fit_channels(tuples, ties, times, weights, start, tol, max_iter, smoothness, span, min_slope):
    """Fit every channel (:func:`_fit_channel`); a grey bracket's one channel repeated to three.

    Returns ``(ln I (3, 256), unconstrained (3, 256), iterations, converged, residual)``, the residual the
    weighted RMS over all channels."""
    n_ch = len(tuples)
    g_all = np.empty((n_ch, N_CODES))
    unconstrained = np.empty((n_ch, N_CODES), dtype=bool)
    iterations: list[int] = []
    converged: list[bool] = []
    sq_res = sq_w = 0.0
    for c, ((codes, widths), tied) in enumerate(zip(tuples, ties)):
        g_all[c], unconstrained[c], it, conv, res, wsum = _fit_channel(
            codes, widths, tied, times, weights, c, tol, max_iter, smoothness,
            None if start is None else start[min(c, start.shape[0] - 1)], span, min_slope)
        iterations.append(it)
        converged.append(conv)
        sq_res += res
        sq_w += wsum

    if n_ch == 1:
        g_all = np.repeat(g_all, 3, axis=0)
        unconstrained = np.repeat(unconstrained, 3, axis=0)
        iterations, converged = iterations * 3, converged * 3
    residual = float(np.sqrt(sq_res / sq_w)) if sq_w > 0 else float("nan")
    return g_all, unconstrained, iterations, converged, residual


def _check_params(tol: float, max_iter: int, smoothness: float, init: str, lo: int, hi: int,
                  extrapolation_span: int, min_slope: float) -> None:
    """Refuse a bad solver parameter with a message naming it, before any work is done."""
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be finite and > 0, got {tol}")
    if init not in ("debevec", "linear"):
        raise ValueError(f"init must be 'debevec' or 'linear', got {init!r}")
    if not (np.isfinite(smoothness) and smoothness >= 0):
        raise ValueError(f"smoothness must be finite and >= 0, got {smoothness}")
    if isinstance(max_iter, bool) or int(max_iter) < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    if not 0 < int(lo) < NORM_CODE < int(hi) < N_CODES - 1:
        raise ValueError(f"need 0 < lo < 128 < hi < 255, got lo={lo} hi={hi}")
    if isinstance(extrapolation_span, bool) or int(extrapolation_span) < 2:
        raise ValueError(f"extrapolation_span must be >= 2, got {extrapolation_span}")
    if not (np.isfinite(min_slope) and min_slope > 0):
        raise ValueError(f"min_slope must be finite and > 0, got {min_slope}")


def _summary(shape: tuple[int, ...], times: NDArray[np.float64], tuples: list) -> dict:
    """The curve's description of the bracket (frames of ``shape``) it was recovered from."""
    return {
        "n_frames": len(times),
        "times_s": times.tolist(),
        "n_samples": int(min(t[0].shape[0] for t in tuples)),
        "image_size": (int(shape[0]), int(shape[1])),
        "channels": 1 if len(shape) == 2 else 3,
    }


def _params(tol: float, smoothness: float, init: str, max_iter: int, iterations: list[int],
            converged: list[bool], lo: int, hi: int, extrapolation_span: int, min_slope: float,
            sampling: str, clip_radius: int) -> dict:
    """The curve's record of the solver settings and of each channel's convergence."""
    return {
        "tol": float(tol),
        "smoothness": float(smoothness),
        "init": init,
        "max_iter": int(max_iter),
        "iterations": iterations,
        "converged": converged,
        "weights": f"robertson-2003-gaussian, codes outside {int(lo)}..{int(hi)} censored",
        "lo": int(lo),
        "hi": int(hi),
        "extrapolation_span": int(extrapolation_span),
        "min_slope": float(min_slope),
        "sampling": {"bracket": "grossberg-nayar-2003-histogram-tuples (all, pixel-share weighted)",
                     "pairs": "grossberg-nayar-2003-histogram-pairs (all, pixel-share weighted)/clip-radius-"
                              f"{int(clip_radius)}",
                     "both": "grossberg-nayar-2003-histogram-tuples+pairs (all, pixel-share weighted)/"
                             f"clip-radius-{int(clip_radius)}"}[sampling],
    }


def calibrate_robertson(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    *,
    tol: float = 1e-3,
    max_iter: int = 100,
    smoothness: float = 1.0,
    init: str = "debevec",
    lo: int = 3,
    hi: int = 238,
    extrapolation_span: int = 8,
    min_slope: float = 1e-4,
    mask: NDArray[np.bool_] | None = None,
    sampling: str = "bracket",
    offsets: Sequence[tuple[int, int]] | None = None,
    clip_radius: int = 8,
) -> ResponseCurve:
    """Recover the inverse camera response of a bracket (Robertson et al. 2003).

    Parameters
    ----------
    frames:
        ``P >= 2`` uint8 frames of one scene, equal shapes, ``H x W x 3`` RGB
        or ``H x W`` grey (grey gives three identical rows).  Alignment is not
        needed (histogram tuples, see the module docstring).
    times_s:
        Exposure time of each frame in seconds: finite, ``> 0``, distinct.
    tol, max_iter:
        Convergence threshold (relative decrease of the objective per round)
        and the iteration cap.
    lo, hi:
        Codes outside ``lo..hi`` are censored (weight 0, extrapolated).
    smoothness, init:
        Weight of the second-difference prior on ``ln I`` and the start
        (module docstring).
    extrapolation_span, min_slope:
        Linear extrapolation of ``ln I`` at unconstrained end codes.
    mask:
        Optional H×W bool of the pixels to use.
    sampling, offsets, clip_radius:
        ``"bracket"``: the whole bracket's histogram tuples (correspondence-free).
        ``"pairs"``: the tuples of each pair of neighbouring exposures without
        the longer frame's clipped surroundings, for JPEG frames; the frames
        must be registered (``offsets`` from :func:`merge_cl.align.align_mtb`,
        ``None`` for a tripod). ``"both"``: the two sets in one fit (the
        default for lossless frames, :func:`calib.sampling.default_sampling`).
        See :func:`calib.debevec.calibrate_debevec`.

    Returns
    -------
    :class:`calib.curve.ResponseCurve`, strictly increasing, ``inverse[c, 128] == 1``;
    ``params["iterations"]`` and ``params["converged"]`` per channel.

    Raises
    ------
    ValueError
        Bad frames, times or parameters, or a channel whose tuples with two or
        more codes in ``lo..hi`` give fewer than 255 code differences (no
        overlap between the frames' brightness ranges).
    """
    flist = as_frame_list(frames)
    times = _validate_times(times_s, len(flist))
    _check_params(tol, max_iter, smoothness, init, lo, hi, extrapolation_span, min_slope)

    tuples, start_kw = _tuples(flist, times, sampling, mask, offsets, clip_radius)
    return _solve(tuples, times, lambda: calibrate_debevec(flist, times, mask=mask, **start_kw).inverse,
                  flist[0].shape, tol=tol, max_iter=max_iter, smoothness=smoothness, init=init, lo=lo, hi=hi,
                  extrapolation_span=extrapolation_span, min_slope=min_slope, sampling=sampling,
                  clip_radius=clip_radius)


def calibrate_robertson_histograms(
    histograms: NDArray[np.integer] | NDArray[np.floating],
    times_s: Sequence[float] | NDArray[np.floating],
    image_size: tuple[int, int],
    *,
    tol: float = 1e-3,
    max_iter: int = 100,
    smoothness: float = 1.0,
    init: str = "debevec",
    lo: int = 3,
    hi: int = 238,
    extrapolation_span: int = 8,
    min_slope: float = 1e-4,
    sampling: str = "bracket",
    pair_counts: tuple[NDArray[np.integer], NDArray[np.integer]] | None = None,
    clip_radius: int = 8,
) -> ResponseCurve:
    """:func:`calibrate_robertson` from per-frame code histograms ``(C, P, 256)`` and the pairs' counts, as
    :func:`calib.debevec.calibrate_debevec_histograms` takes them: the tuples Robertson's iteration weights
    by pixel share are the histograms' (Grossberg & Nayar 2003), so the counts of many brackets of one
    exposure series, summed, fit one curve to all their scenes."""
    h = _checked_histograms(histograms)
    times = _validate_times(times_s, h.shape[1])
    _check_params(tol, max_iter, smoothness, init, lo, hi, extrapolation_span, min_slope)
    if sampling not in ("bracket", "pairs", "both"):
        raise ValueError(f"sampling must be 'bracket', 'pairs' or 'both', got {sampling!r}")
    parts = []
    if sampling in ("bracket", "both"):
        parts.append(tuples_from_cdfs(np.cumsum(h, axis=2) / h.sum(axis=2, keepdims=True)))
    if sampling in ("pairs", "both"):
        parts.append(pair_weighted_rows(counted_pairs(pair_counts, h.shape), h.shape[1], h.shape[0]))
    tuples = parts[0] if len(parts) == 1 else \
        [(np.concatenate((a[0], b[0])), np.concatenate((a[1], b[1]))) for a, b in zip(*parts)]
    shape = (int(image_size[0]), int(image_size[1])) + (() if h.shape[0] == 1 else (3,))
    return _solve(tuples, times, lambda: calibrate_debevec_histograms(
        h, times, image_size, sampling=sampling, pair_counts=pair_counts, clip_radius=clip_radius).inverse,
        shape, tol=tol, max_iter=max_iter, smoothness=smoothness, init=init, lo=lo, hi=hi,
        extrapolation_span=extrapolation_span, min_slope=min_slope, sampling=sampling, clip_radius=clip_radius)


def _solve(tuples: list, times: NDArray[np.float64], debevec_start, shape: tuple[int, ...], *, tol: float,
           max_iter: int, smoothness: float, init: str, lo: int, hi: int, extrapolation_span: int,
           min_slope: float, sampling: str, clip_radius: int) -> ResponseCurve:
    """Robertson's fit of ``tuples`` (per channel codes and widths) from the start ``init`` names
    (``debevec_start()`` gives Debevec's curve of the same samples)."""
    weights = robertson_weights(int(lo), int(hi))
    ties = _overlap_ties(tuples, weights, int(lo), int(hi))  # before the Debevec start: names this lo..hi
    start = debevec_start() if init == "debevec" else None
    g_all, unconstrained, iterations, converged, residual = _fit_channels(
        tuples, ties, times, weights, start, tol, int(max_iter), float(smoothness), int(extrapolation_span),
        float(min_slope))
    return bound_extrapolation(ResponseCurve(
        inverse=np.exp(g_all),
        method=METHOD,
        residual=residual,
        unconstrained=unconstrained,
        summary=_summary(shape, times, tuples),
        params=_params(tol, smoothness, init, max_iter, iterations, converged, lo, hi, extrapolation_span,
                       min_slope, sampling, clip_radius),
    ))
