"""Polynomial response with exposure-ratio re-estimation, Mitsunaga & Nayar 1999.

Mitsunaga & Nayar 1999, "Radiometric self calibration", CVPR, sec. 3: the
inverse response is a polynomial of the normalised code ``M = z / 255``,

    I(M) = sum_{n=0}^{N} c_n M^n,   I(1) = 1  (i.e. sum c_n = 1),

and for a scene point ``p`` seen in consecutive frames ``q, q+1`` with exposure
ratio ``R_q = t_q / t_{q+1}``, ``I(M_{p,q}) = R_q I(M_{p,q+1})``.  Minimising

    eps = sum_q sum_p [I(M_{p,q}) - R_q I(M_{p,q+1})]^2

over ``c`` (linear, with ``c_N`` eliminated by the constraint) for fixed
``R``, then updating ``R_q = mean_p I(M_{p,q}) / I(M_{p,q+1})`` (eq. 9 of the
paper), and repeating from the nominal ratios until the ratios stop changing,
recovers the response *and* the true exposure ratios — the point of the method
when the marked shutter speeds (1/15, 1/60 …) are not the real ones (1/16,
1/64 …).

Choices where the paper is silent:

* **Samples**: ``sampling="bracket"`` (the default here) every informative histogram tuple of the whole
  bracket (Grossberg & Nayar 2003, :func:`calib.sampling.quantile_tuples`), no pixel correspondence
  needed; ``"pairs"`` the tuples of each pair of neighbouring exposures over the pixels both frames see
  away from the longer frame's clipped surroundings, on the frames as ``offsets`` register them
  (:func:`calib.sampling.pair_quantile_tuples`, what Debevec's and Robertson's solvers take by default in
  ``hdrcap calibrate``; docs/accuracy.md). Each tuple is weighted by its pixel share; a pair enters only
  when both codes lie in ``[lo, hi]`` (default 5..250: away from clipping). With pairs, a neighbouring pair
  that keeps no tuple (the longest frames of a long bracket, nearly all clipped) keeps its nominal ratio
  (``params["ratios_nominal_kept"]``) instead of refusing the bracket.
* **Channels**: one polynomial per channel, **one set of ratios** for all
  channels (the exposure is physical), **one order** for all channels.
* **Order**: for ``N = 1 .. max_order`` (default 10) the full iteration is
  run; the error is the weighted RMS of ``I(M_q) - R_q I(M_{q+1})`` relative
  to ``I(M_q)``, summed over channels.  Among the orders whose curve is
  positive and non-decreasing over the constrained codes of every channel
  (within ``1e-6``), the smallest whose error is within ``order_tolerance``
  (default 5 %) of the best is chosen.
* **Ratio update**: weighted mean of ``I(M_q) / I(M_{q+1})`` over the pairs
  where both codes lie in ``[ratio_lo, hi]`` (default 20..250), so that the
  polynomial's weakest part (the toe, where relative errors explode) does not
  pull the ratios.  Stop when the largest change of ``ln R`` is below ``tol``
  (default ``1e-7``) or after ``max_iter`` rounds (default 100).
* **Exponential ambiguity** (Grossberg & Nayar 2003): the data determine
  curve and ratios only up to ``I -> I^gamma, R -> R^gamma``; left free, the
  iteration drifts along it, far from the true ratios.  After every update the estimated ratios are
  rescaled so that their geometric mean equals the nominal ratios' one (ratios no tuple measures stay nominal),
  and each is then held within :data:`RATIO_SPAN_STOPS` of its nominal ratio: marks are off by
  fractions of a stop, and an unstable fit (few or noisy tuples) otherwise runs away along the ambiguity,
  one ratio to a fraction of its mark and its neighbour far above. So the *relative* ratios
  are estimated, and the total span of the bracket is taken from the nominal
  times (a camera's rounded marks are off by a fraction of a per cent per ratio).
* **Times**: ``summary["times_s_estimated"]`` are the estimated ratios chained
  from the shortest frame, scaled so that their geometric mean equals the
  nominal one (only ratios are knowable).  ``summary["ratios_nominal"]`` and
  ``summary["ratios_estimated"]`` list ``t_{q+1} / t_q`` (> 1) per pair in
  increasing-exposure order.
* **Where the paper's fit fails, a monotone fallback.** The fit minimises *absolute* errors of ``I`` in
  linear exposure, so codes whose exposure is a small fraction of ``I(1)`` (film's toe spans several stops
  below code 50, a black offset or a lifted-shadow response do the same) weigh almost nothing, and an
  order-<=10 polynomial fitted to the bright codes dips below zero or turns down there: on film scans
  (Debevec's memorial) and on most of the robustness family (``bench/family.py``) no order 1..10 is positive
  and increasing over the constrained codes. Then every order is fitted again with two changes: the
  polynomial in the Bernstein basis with non-decreasing, non-negative coefficients (non-negative least
  squares on their differences, ``scipy.optimize.nnls``; positive and non-decreasing on 0..1 by
  construction: Farouki 2012, "The Bernstein polynomial basis: a centennial retrospective", CAGD 29(6)), and each row divided by the current curve at the shorter frame's code
  (at least :data:`REL_FLOOR`), i.e. relative errors, which to first order is the objective in ``ln I``, so
  the toe counts. The order is chosen among those as above; ``params["fit"]`` says which fit the curve is.
  A curve is refused only where every pair's rows are degenerate.
* **Curve**: ``I(z / 255)`` at the constrained codes, continued outwards with
  the polynomial itself while it stays positive and strictly increasing (the
  paper's model spans ``M`` in 0..1; a log-linear extrapolation from codes
  5..12 instead puts a linear camera's lowest codes far off, and doubles the
  merged radiance's error);
  beyond that, and at codes no sample constrains, filled / extrapolated in
  ``ln I`` as in :mod:`calib.debevec`, then made strictly increasing
  (isotonic regression); normalised so that code 128 is 1.  Codes outside the
  constrained range stay flagged ``unconstrained``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import nnls
from scipy.special import comb

from .curve import N_CODES, NORM_CODE, ResponseCurve, bound_extrapolation
from .debevec import _channel_label, _extrapolate_ends, _monotone, _validate_times
from .robertson import _fill_log
from .sampling import as_frame_list, pair_quantile_tuples, quantile_tuples

__all__ = ["calibrate_mitsunaga_nayar"]

METHOD = "mitsunaga-nayar-1999/grossberg-nayar-2003-histogram-tuples"


def _pairs(codes: NDArray[np.uint8], widths: NDArray[np.float64], q: int, lo: int, hi: int):
    a = codes[:, q].astype(np.intp)
    b = codes[:, q + 1].astype(np.intp)
    keep = (a >= lo) & (a <= hi) & (b >= lo) & (b <= hi)
    return a[keep], b[keep], widths[keep]


_M = np.arange(N_CODES) / 255.0
_POWERS = _M[:, None] ** np.arange(11)[None, :]
#: Smallest inverse response a pair's row is divided by (relative errors, :func:`_fit_table`): a code whose
#: current estimate is below it counts as if it stood for this share of code 255's exposure.
REL_FLOOR = 1e-2
#: Farthest (stops) an estimated exposure ratio may lie from its nominal one (:func:`_solve`).
RATIO_SPAN_STOPS = 1.0
_SUM_ROW = 1e3  # weight of the row sum(d) = 1 in the monotone NNLS fit (I(1) = 1)


def _monotone_basis(order: int) -> NDArray[np.float64]:
    """``S_j(M) = sum_{k >= j} B_k^N(M)`` (256 × N+1), ``B_k^N`` the Bernstein basis of degree ``N``.

    ``I = sum_j d_j S_j`` has Bernstein coefficients ``b_k = sum_{j <= k} d_j``: with every ``d_j >= 0`` they are
    non-decreasing and non-negative, so ``I`` is a non-decreasing, non-negative polynomial of degree ``N`` on
    0..1 (a sufficient condition, Farouki 2012), and ``I(1) = sum d``.
    """
    k = np.arange(order + 1)
    bern = comb(order, k)[None, :] * _M[:, None] ** k[None, :] * (1.0 - _M[:, None]) ** (order - k)[None, :]
    return np.cumsum(bern[:, ::-1], axis=1)[:, ::-1]


def _fit_table(pairs, ratios: NDArray[np.float64], order: int, scale: NDArray[np.float64],
               monotone: bool) -> NDArray[np.float64]:
    """One channel's polynomial ``I`` of degree ``order`` with ``I(1) = 1``, tabulated at the 256 codes.

    Each pair's row ``I(M_q) - R_q I(M_{q+1})`` is weighted by the square root of its pixel share and divided
    by ``scale[z_q]`` (the current estimate of ``I`` at the shorter frame's code): the fit minimises relative
    errors, so the toe, whose exposures are a small fraction of ``I(1)``, counts as much as the bright codes
    (to first order the paper's objective in ``ln I``). ``monotone``: the fit in the cone of
    :func:`_monotone_basis` (non-negative least squares), a non-decreasing positive curve whatever the data;
    otherwise the paper's unconstrained least squares with ``c_N`` eliminated by ``sum c = 1``.
    """
    basis = _monotone_basis(order) if monotone else _POWERS[:, : order + 1]
    rows = []
    for (a, b, w), r in zip(pairs, ratios):
        if a.size:
            rows.append((np.sqrt(w) / scale[a])[:, None] * (basis[a] - r * basis[b]))
    d = np.concatenate(rows)
    if monotone:
        a_mat = np.vstack((d, np.full((1, order + 1), _SUM_ROW)))
        rhs = np.zeros(a_mat.shape[0])
        rhs[-1] = _SUM_ROW
        coef = nnls(a_mat, rhs, maxiter=50 * (order + 1))[0]
        if coef.sum() <= 0:
            coef = np.full(order + 1, 1.0 / (order + 1))
        return basis @ (coef / coef.sum())
    c_free = np.linalg.lstsq(d[:, :-1] - d[:, -1:], -d[:, -1], rcond=None)[0]
    return basis @ np.concatenate((c_free, [1.0 - c_free.sum()]))


def _row_scale(table: NDArray[np.float64] | None, relative: bool) -> NDArray[np.float64]:
    """What each row is divided by: 1 (absolute errors), or for relative errors the current ``I`` (at least
    :data:`REL_FLOOR`), a linear camera's ``I(M) = M`` before the first fit."""
    if not relative:
        return np.ones(N_CODES)
    base = _M if table is None else table
    return np.maximum(base, REL_FLOOR)


def _polynomial_continuation(tab: NDArray[np.float64], valid: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Codes where the polynomial itself is used: the constrained ones, continued outwards while it stays
    positive and strictly increasing (the model of the paper spans 0..1; where the polynomial turns, the
    ends are extrapolated in ``ln I`` instead)."""
    use = valid.copy()
    idx = np.flatnonzero(valid)
    z = int(idx[0])
    while z > 1 and 0 < tab[z - 1] < tab[z]:
        z -= 1
        use[z] = True
    z = int(idx[-1])
    while z < N_CODES - 1 and tab[z + 1] > tab[z]:
        z += 1
        use[z] = True
    return use


def _solve(all_pairs, ratio_pairs, ratios0, order, tol, max_iter, monotone=False):
    """Alternate polynomial fit and ratio update; returns (tables, ratios, iterations, error).

    ``monotone``: the fallback fit (:func:`_fit_table`), its rows in relative errors that follow the fit (each
    round divides by the previous round's curve); otherwise the paper's fit in absolute errors."""
    ratios = ratios0.copy()
    n_ch = len(all_pairs)
    measured = np.array([any(ratio_pairs[c][q][0].size for c in range(n_ch)) for q in range(ratios.size)])
    it = 0
    tables: list = [None] * n_ch
    for it in range(1, max_iter + 1):
        tables = [_fit_table(all_pairs[c], ratios, order, _row_scale(tables[c], monotone), monotone) for c in range(n_ch)]
        new = np.empty_like(ratios)
        for q in range(ratios.size):
            num = den = 0.0
            for c in range(n_ch):
                a, b, w = ratio_pairs[c][q]
                ia, ib = tables[c][a], tables[c][b]
                ok = (ia > 0) & (ib > 0)
                num += float((w[ok] * ia[ok] / ib[ok]).sum())
                den += float(w[ok].sum())
            new[q] = num / den if den > 0 else ratios[q]
        if (new > 0).all() and measured.any():  # exponential ambiguity: the measured ratios' geometric mean
            # held at their nominal one; a ratio no tuple measures stays nominal
            new[measured] *= np.exp(np.mean(np.log(ratios0[measured])) - np.mean(np.log(new[measured])))
        # the marks are off by fractions of a stop, not stops: a ratio is held within RATIO_SPAN_STOPS of its
        # nominal one, where an unstable fit would run away along the exponential ambiguity
        new = np.clip(new, ratios0 * 2.0 ** -RATIO_SPAN_STOPS, ratios0 * 2.0 ** RATIO_SPAN_STOPS)
        step = float(np.max(np.abs(np.log(new) - np.log(ratios)))) if (new > 0).all() else np.inf
        if not np.isfinite(step):
            break
        ratios = new
        if step < tol:
            break
    tables = [_fit_table(all_pairs[c], ratios, order, _row_scale(tables[c], monotone), monotone) for c in range(n_ch)]
    sq = sw = 0.0
    for c in range(n_ch):
        for (a, b, w), r in zip(all_pairs[c], ratios):
            ia, ib = tables[c][a], tables[c][b]
            scale = np.maximum(np.abs(ia), 1e-12)
            sq += float((w * ((ia - r * ib) / scale) ** 2).sum())
            sw += float(w.sum())
    return tables, ratios, it, float(np.sqrt(sq / sw))


def _check_options(max_order: int, lo: int, ratio_lo: int, hi: int, sampling: str) -> None:
    if isinstance(max_order, bool) or not 1 <= int(max_order) <= 10:
        raise ValueError(f"max_order must be between 1 and 10, got {max_order}")
    if not 0 < lo < ratio_lo < hi < N_CODES - 1:
        raise ValueError(f"need 0 < lo < ratio_lo < hi < 255, got lo={lo} ratio_lo={ratio_lo} hi={hi}")
    if sampling not in ("bracket", "pairs"):
        raise ValueError(f"sampling must be 'bracket' or 'pairs', got {sampling!r}")


def _frame_pairs(tuples: list, order_idx: NDArray[np.intp], lo: int, hi: int, ratio_lo: int
                 ) -> tuple[list, list, NDArray[np.bool_]]:
    """Per channel and pair of consecutive frames (in exposure order) the tuples' code pairs within
    ``lo..hi`` (the fit's) and ``ratio_lo..hi`` (the ratio update's), and the codes the fit's pairs constrain
    (C × 256)."""
    n_pairs = len(order_idx) - 1
    all_pairs, ratio_pairs = [], []
    for codes, widths in tuples:
        cs = codes[:, order_idx]
        all_pairs.append([_pairs(cs, widths, q, lo, hi) for q in range(n_pairs)])
        ratio_pairs.append([_pairs(cs, widths, q, ratio_lo, hi) for q in range(n_pairs)])
    constrained = np.zeros((len(tuples), N_CODES), dtype=bool)
    for c, pairs in enumerate(all_pairs):
        for a, b, _ in pairs:
            constrained[c, a] = constrained[c, b] = True
    return all_pairs, ratio_pairs, constrained


def _check_pairs(all_pairs: list, order_idx: NDArray[np.intp], ts: NDArray[np.float64], lo: int, hi: int,
                 every_pair: bool = True) -> None:
    """Refuse a bracket whose neighbouring frames (``every_pair``; else all of them), or one of whose channels,
    share no codes in ``lo..hi``.

    The message names the two frames (by index and time) or the channel: their ratio, or the channel's
    polynomial, has nothing to be estimated from."""
    n_pairs = len(order_idx) - 1
    empty = [q for q in range(n_pairs) if sum(p[q][0].size for p in all_pairs) == 0]
    if empty and (every_pair or len(empty) == n_pairs):
        q = empty[0]
        raise ValueError(
            f"frames {order_idx[q]} and {order_idx[q + 1]} (t={ts[q]:g} s, {ts[q + 1]:g} s) share no "
            f"pixels with codes in {lo}..{hi} in any channel; their ratio cannot be estimated"
        )
    for c, pairs in enumerate(all_pairs):
        if sum(a.size for a, _, _ in pairs) == 0:
            raise ValueError(
                f"{_channel_label(c, len(all_pairs))}: no scene point has codes in {lo}..{hi} in two consecutive "
                "frames, so its polynomial cannot be fitted (every pixel clipped or near-clipped in all but one "
                "frame); use exposures closer together"
            )


def _choose_order(all_pairs: list, ratio_pairs: list, ratios0: NDArray[np.float64], constrained: NDArray[np.bool_],
                  max_order: int, order_tolerance: float, tol: float, max_iter: int) -> tuple[int, dict, tuple]:
    """The lowest polynomial order within ``order_tolerance`` of the best error among the orders whose
    curve is positive and increasing over the constrained codes (Mitsunaga & Nayar 1999, section 4).

    The paper's least-squares fits first; where no order gives such a curve (a strong toe: the absolute errors
    leave the low codes to an order-<=10 polynomial that dips or turns there), every order is fitted again in
    the monotone cone with relative errors (:func:`_fit_table`), which is positive and increasing by
    construction, and the order chosen among those.

    Returns ``(order, error of every order tried, (tables, ratios, iterations, monotone) of the chosen one)``."""
    for monotone in (False, True):
        errors: dict[int, float] = {}
        fits = {}
        for order in range(1, int(max_order) + 1):
            tables, ratios, it, err = _solve(all_pairs, ratio_pairs, ratios0, order, tol, int(max_iter), monotone)
            ok = all(
                (tab[con] > 0).all() and (np.diff(tab[con]) >= -1e-6).all()
                for tab, con in zip(tables, constrained)
            )
            errors[order] = err
            if ok and np.isfinite(err):
                fits[order] = (tables, ratios, it, monotone)
        if fits:
            best = min(errors[o] for o in fits)
            order = min(o for o in fits if errors[o] <= (1.0 + order_tolerance) * best)
            return order, errors, fits[order]
    raise ValueError(  # only where every pair's rows are degenerate: the monotone fit is positive by construction
        "Mitsunaga-Nayar: no polynomial order up to "
        f"{max_order} gives a positive, increasing curve over the constrained codes"
    )


def _log_inverse(tables: list, constrained: NDArray[np.bool_], tuples: list) -> tuple[NDArray[np.float64],
                                                                                 NDArray[np.bool_]]:
    """``ln I`` per channel from the fitted polynomial tables, normalised to code 128 and monotone, and the codes
    the fit did not constrain; a grey bracket's one channel repeated to three."""
    g_all = np.empty((len(tuples), N_CODES))
    unconstrained = np.empty((len(tuples), N_CODES), dtype=bool)
    for c, tab in enumerate(tables):
        valid = constrained[c] & (tab > 0)
        model = _polynomial_continuation(tab, valid)
        g = _fill_log(np.log(np.where(model, tab, 1.0)), model)
        g = _extrapolate_ends(g, model, 8, 1e-4)
        hits = np.bincount(tuples[c][0].ravel(), minlength=N_CODES).astype(np.float64)
        g_all[c] = _monotone(g - g[NORM_CODE], 1.0 + hits)
        unconstrained[c] = ~valid
    if len(tuples) == 1:
        g_all = np.repeat(g_all, 3, axis=0)
        unconstrained = np.repeat(unconstrained, 3, axis=0)
    return g_all, unconstrained


def _estimated_times(ratios: NDArray[np.float64], ts: NDArray[np.float64],
                     order_idx: NDArray[np.intp]) -> NDArray[np.float64]:
    """Exposure times from the estimated ratios, in the frames' given order, scaled to the nominal times'
    geometric mean (only the ratios are observable)."""
    t_sorted = np.concatenate(([1.0], np.cumprod(1.0 / ratios)))
    t_sorted *= np.exp(np.mean(np.log(ts)) - np.mean(np.log(t_sorted)))
    t_est = np.empty_like(t_sorted)
    t_est[order_idx] = t_sorted
    return t_est


def calibrate_mitsunaga_nayar(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    *,
    max_order: int = 10,
    order_tolerance: float = 0.05,
    tol: float = 1e-7,
    max_iter: int = 100,
    lo: int = 5,
    hi: int = 250,
    ratio_lo: int = 20,
    mask: NDArray[np.bool_] | None = None,
    sampling: str = "bracket",
    offsets: Sequence[tuple[int, int]] | None = None,
    clip_radius: int = 8,
) -> ResponseCurve:
    """Recover a polynomial inverse response and the true exposure ratios (Mitsunaga & Nayar 1999).

    ``times_s`` are the *nominal* exposure times (only their ratios are used,
    as the starting point).  Returns a :class:`calib.curve.ResponseCurve`
    whose ``summary`` adds ``ratios_nominal``, ``ratios_estimated`` and
    ``times_s_estimated`` (in the frames' given order) and whose ``params``
    hold the chosen ``order``, the coefficients per channel and the error of
    every order tried.  ``sampling``, ``offsets``, ``clip_radius``: the samples (module docstring;
    ``offsets`` and ``clip_radius`` as :func:`calib.sampling.sample_pairs` takes them, for ``"pairs"``).
    Raises ``ValueError`` for bad input, a bracket with
    no usable pair of frames, or a channel with no pair of codes in ``lo..hi``
    in any two consecutive frames (naming the channel).
    """
    flist = as_frame_list(frames)
    times = _validate_times(times_s, len(flist))
    _check_options(max_order, lo, ratio_lo, hi, sampling)
    order_idx = np.argsort(times)
    ts = times[order_idx]
    tuples = quantile_tuples(flist, mask) if sampling == "bracket" else \
        pair_quantile_tuples(flist, times, mask, offsets, clip_radius)
    all_pairs, ratio_pairs, constrained = _frame_pairs(tuples, order_idx, lo, hi, ratio_lo)
    _check_pairs(all_pairs, order_idx, ts, lo, hi, every_pair=sampling == "bracket")
    ratios0 = ts[:-1] / ts[1:]
    kept = [q for q in range(len(ratios0)) if not any(rp[q][0].size for rp in ratio_pairs)]

    order, errors, (tables, ratios, iterations, monotone) = _choose_order(
        all_pairs, ratio_pairs, ratios0, constrained, max_order, order_tolerance, tol, max_iter)
    g_all, unconstrained = _log_inverse(tables, constrained, tuples)
    t_est = _estimated_times(ratios, ts, order_idx)
    shape = flist[0].shape
    return bound_extrapolation(ResponseCurve(
        inverse=np.exp(g_all),
        method=METHOD,
        residual=errors[order],
        unconstrained=unconstrained,
        summary={
            "n_frames": len(flist),
            "times_s": times.tolist(),
            "times_s_estimated": t_est.tolist(),
            "ratios_nominal": (1.0 / ratios0).tolist(),
            "ratios_estimated": (1.0 / ratios).tolist(),
            "n_samples": int(min(t[0].shape[0] for t in tuples)),
            "image_size": (int(shape[0]), int(shape[1])),
            "channels": 1 if len(shape) == 2 else 3,
        },
        params={
            "order": int(order),
            "errors_by_order": {int(k): float(v) for k, v in errors.items()},
            "iterations": int(iterations),
            "fit": "monotone-bernstein-nnls" if monotone else "least-squares",
            "weights": f"relative (rows divided by the current curve, floor {REL_FLOOR:g})",
            "max_order": int(max_order),
            "order_tolerance": float(order_tolerance),
            "lo": int(lo),
            "hi": int(hi),
            "ratio_lo": int(ratio_lo),
            "sampling": "grossberg-nayar-2003-histogram" if sampling == "bracket" else
                        f"grossberg-nayar-2003-histogram-pairs/clip-radius-{int(clip_radius)}",
            "ratios_nominal_kept": kept,
        },
    ))
