"""Camera response recovery by weighted least squares, Debevec & Malik 1997.

Debevec & Malik 1997, "Recovering High Dynamic Range Radiance Maps from
Photographs", SIGGRAPH, sec. 2.1: for samples ``i`` seen in frames ``j`` with
codes ``Z_ij`` and exposure times ``dt_j``, find ``g = ln f^{-1}`` (256 values)
and the log irradiances ``ln E_i`` minimising

    sum_ij [w(Z_ij) (g(Z_ij) - ln E_i - ln dt_j)]^2
      + lambda^2 sum_{z=1}^{254} [w(z) ((1 - h_z) g(z-1) - 2 g(z) + (1 + h_z) g(z+1))]^2

(``h_z = 1/2z`` below code 128, 0 from there: the prior in log code, below)

with ``g(128) = 0``.  Differences from the paper's Matlab listing, all
deliberate:

* **Prior in log code**: below the middle code the smoothness rows are the
  second derivative of ``g`` against ``ln z`` (over ``z²``), not against ``z``
  (:func:`loglog_stencil`): near black a response is close to a power law,
  which is straight in ``ln z`` and which the paper's second difference
  flattens.
* **Samples** come from histogram inversion (Grossberg & Nayar 2003, see
  :mod:`calib.sampling`) instead of hand-picked pixels, so the fit needs no
  pixel correspondence and does not change with image size.
* **Weights** are the paper's hat ``min(z, 255 - z)`` plus a floor (default
  1), used for the data rows and the smoothness rows, so that the near-clipped
  codes 1 and 254 and the prior next to the ends keep a non-negligible weight
  instead of being left to the neighbouring codes.
* **Censoring**: a clipped code (0 or 255) only says the exposure was below /
  above some threshold, so its data rows get weight 0.  (Keeping them, even at
  floor weight, drags ``g(0)``/``g(255)`` outwards and, through the
  smoothness prior, biased codes 250..254 by 0.3..2.4 stops on the synthetic
  bracket of ``tests/synthetic_response.py``.)  Sample rows clipped in every frame
  are already dropped by the sampler.
* **lambda scaling**: ``smoothness`` is multiplied by ``sqrt(N * P / 256)``
  (``N`` samples, ``P`` frames), the mean number of data rows per code, so the
  balance between data and smoothness does not depend on ``n_samples`` or on
  the number of frames.
* **Solve**: the constraint ``g(128) = 0`` is imposed by eliminating that
  unknown.  In the normal equations of the ``(N P + 254) x (256 + N)`` system
  the ``ln E_i`` block is diagonal (each ``ln E_i`` appears in its own rows
  only), so it is eliminated exactly (Schur complement) and the remaining
  255-unknown system for ``g`` (sparse: codes couple only where one scene
  point hits both) is solved with ``scipy.sparse.linalg.spsolve``;
  ``ln E_i`` is then the weighted mean of ``g(Z_ij) - ln dt_j``.  The same
  solution as a sparse solve of the full normal equations, at a cost that does
  not grow with ``N``.
* **Overlap**: only a scene point unclipped (code in 1..254) in at least two
  frames says anything about ``g``: a row with one unclipped code is fitted
  exactly by its own ``ln E_i`` whatever ``g`` is.  A bracket whose frames do
  not overlap in brightness (e.g. two frames 10 stops apart) therefore leaves
  ``g`` to the smoothness prior alone, and the solve returns a flat curve with
  residual ~0.  So the guards count only such rows: a channel needs
  ``sum_i (k_i - 1) >= 255`` independent code differences, ``k_i >= 2`` the
  unclipped codes of row ``i`` (the rule ``N (P - 1) >= 255`` of a bracket
  whose rows are all unclipped), else ``ValueError`` naming the channel; and
  a code counts as constrained only if it occurs unclipped in such a row.
* **Censored ends and extrapolation**: clipped codes 0 and 255 only bound the
  exposure, so they never count as constrained.  Codes below the first / above
  the last constrained code are replaced by a linear
  extrapolation of ``g`` (i.e. a power law in exposure) whose slope is the
  least-squares slope of the ``extrapolation_span`` nearest constrained codes
  (at least ``min_slope``).  Interior codes that no sample hit keep the
  smoothness-term interpolation.  All of these are flagged in
  ``ResponseCurve.unconstrained``.
* **Monotonicity**: ``g`` is projected onto non-decreasing sequences by
  weighted isotonic regression (``scipy.optimize.isotonic_regression``, weights
  ``1 + hits per code``) and then ``1e-9 * z`` is added, making it strictly
  increasing while changing no value by more than ``3e-7`` ln units.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
import scipy.sparse as sp
from scipy.optimize import isotonic_regression
from scipy.sparse.linalg import spsolve

from .curve import N_CODES, NORM_CODE, ResponseCurve, bound_extrapolation
from .sampling import as_frame_list, pair_from_counts, pair_rows, sample_grossberg, sample_pairs, samples_from_cdfs

__all__ = ["SMOOTHNESS", "calibrate_debevec", "calibrate_debevec_histograms", "counted_pairs", "hat_weights", "loglog_stencil", "overlap_rows",
           "solve_debevec_channel", "TOE_PRIOR"]

METHOD = "debevec-malik-1997/grossberg-nayar-2003-sampling"
#: Default ``smoothness`` per sampling (:func:`calibrate_debevec`).
SMOOTHNESS = {"bracket": 4.0, "pairs": 16.0, "both": 16.0}
#: Weight of the smoothness rows below the middle code, in log code (:func:`loglog_stencil`), relative to the
#: rows above: chosen on half A of the robustness family (docs/accuracy.md); a stronger prior everywhere
#: would bias shoulders, which are no power law.
TOE_PRIOR = 2.0
_STRICT_EPS = 1e-9


def hat_weights(floor: float = 1.0) -> NDArray[np.float64]:
    """Debevec & Malik hat ``w(z) = min(z, 255 - z) + floor`` for ``z = 0..255``."""
    z = np.arange(N_CODES, dtype=np.float64)
    return np.minimum(z, 255.0 - z) + float(floor)


def loglog_stencil() -> NDArray[np.float64]:
    """The smoothness rows' coefficients at ``(z-1, z, z+1)`` for ``z = 1..254``: below the middle code
    ``g'' + g'/z``, the second derivative of ``g = ln f^-1`` against ``ln z`` divided by ``z²``
    (``d²g/d(ln z)² = z² g'' + z g'``); from the middle up the paper's ``g''``.

    A response is close to a power law near black (gamma, sRGB above its linear segment, a BT.709 toe), so
    ``g`` is close to linear in ``ln z`` there but bends as ``-γ/z²`` in ``z``: the plain second difference
    penalises that bend and lifts the toe, while the log-code rows leave a power law free. Near white a
    response is no power law in ``z`` (a shoulder or knee), and there the ``g'/z`` term, which asks a
    steep ``g`` to bend down, biases the shoulder: above the middle code the rows stay ``g''`` (``1/2z``
    is small at code 128, so the switch is no step). The toe's rows weigh :data:`TOE_PRIOR`
    times the rest: a power law costs them nothing, and the toe's data are the noisiest (read noise, a
    black offset, JPEG's coarse shadows).
    """
    z = np.arange(1, N_CODES - 1, dtype=np.float64)
    h = np.where(z < NORM_CODE, 0.5 / z, 0.0)
    f = np.where(z < NORM_CODE, TOE_PRIOR, 1.0)[:, None]
    return f * np.stack([1.0 - h, np.full_like(h, -2.0), 1.0 + h], axis=1)


def _validate_times(times_s: Sequence[float] | NDArray[np.floating], n_frames: int) -> NDArray[np.float64]:
    try:
        t = np.asarray(times_s, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"exposure times must be numbers, got {times_s!r}") from None
    if t.ndim != 1:
        raise ValueError(f"exposure times must be a 1-D sequence, got shape {t.shape}")
    if t.size != n_frames:
        raise ValueError(f"got {n_frames} frames but {t.size} exposure times")
    if not np.isfinite(t).all():
        raise ValueError(f"exposure times must be finite, got {t.tolist()}")
    if (t <= 0).any():
        raise ValueError(f"exposure times must be > 0 s, got {t.tolist()}")
    if np.unique(t).size != t.size:
        raise ValueError(f"exposure times must be distinct, got {t.tolist()}")
    return t


#: Row-pair entries of the normal equations' outer products summed at a time (:func:`solve_debevec_channel`).
_OUTER_ENTRIES = 1 << 18


def solve_debevec_channel(
    codes: NDArray[np.uint8],
    log_times: NDArray[np.float64],
    smoothness: float,
    weights: NDArray[np.float64],
    row_weights: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Solve the Debevec–Malik system for one channel.

    ``codes`` is ``(N, P)``, ``log_times`` ``(P,)`` (natural log of seconds),
    ``weights`` ``(256,)`` (data rows of clipped codes 0 and 255 get weight
    0, they are censored; the smoothness rows use ``weights`` as is).
    Returns ``(g, ln_E)`` with ``g`` of shape ``(256,)``, ``g[128] == 0``, and
    ``ln_E`` of shape ``(N,)``.  ``row_weights`` ``(N,)`` (mean about 1) scale each sample row's data terms:
    the pixels a histogram tuple stands for (:func:`calib.sampling.pair_rows`).  The ``ln E``
    unknowns are eliminated from the normal equations in closed form (their block is diagonal), leaving a sparse
    255-unknown system for ``g`` whatever ``N`` is: the same solution as the
    ``(256 + N)``-unknown one, several times faster.  Every sample row needs a
    code in 1..254.
    """
    n, p = codes.shape
    if not ((codes > 0) & (codes < N_CODES - 1)).any(axis=1).all():
        raise ValueError("every sample row needs at least one unclipped code (1..254)")
    z = codes.astype(np.intp)
    w2 = weights[z] ** 2
    w2[(z == 0) | (z == N_CODES - 1)] = 0.0  # censored: clipped codes only bound E
    if row_weights is not None:
        w2 *= np.asarray(row_weights, np.float64)[:, None]
    # Normal equations [[G, B], [B^T, D]] [g; ln E] = [r_g; r_E] of the data rows
    # w_ij (g(z_ij) - ln E_i) = w_ij ln dt_j and the smoothness rows. D is diagonal
    # (each ln E_i sits in its own rows only), so ln E is eliminated in closed form:
    # (G - B D^-1 B^T) g = r_g - B D^-1 r_E, a dense 256 x 256 system whatever N is.
    d = w2.sum(axis=1)
    # a row whose every weight is 0 (possible with caller-given weights) ties nothing: it adds
    # nothing to g's system, and its ln E is undetermined (NaN)
    empty = d <= 0
    d = np.where(empty, 1.0, d)
    wt = w2 * log_times[None, :]
    r_e = -wt.sum(axis=1)
    flat = z.ravel()
    r_g = np.bincount(flat, weights=wt.ravel(), minlength=N_CODES)
    # - B D^-1 r_E: B[z_ij, i] = -w_ij^2
    rhs = r_g + np.bincount(flat, weights=(w2 * (r_e / d)[:, None]).ravel(), minlength=N_CODES)
    # The matrix as one weighted count over (row code, column code) pairs: G's data diagonal,
    # minus B D^-1 B^T (per row the outer product of w_ij^2 at z_ij, over D_ii), plus the
    # smoothness rows' L^T L (row z: lam w(z) (1 - h_z, -2, 1 + h_z) at z-1, z, z+1: loglog_stencil).
    lam = float(smoothness) * np.sqrt(n * p / N_CODES)
    zc = np.arange(1, N_CODES - 1)
    band = zc[:, None] + np.array([-1, 0, 1])[None, :]
    stencil = loglog_stencil()
    pair = np.concatenate((flat * (N_CODES + 1), (band[:, :, None] * N_CODES + band[:, None, :]).ravel()))
    value = np.concatenate((
        w2.ravel(),
        ((lam * weights[zc])[:, None, None] ** 2 * (stencil[:, :, None] * stencil[:, None, :])).ravel(),
    ))
    schur = np.bincount(pair, weights=value, minlength=N_CODES * N_CODES)
    # The outer products, a P x P block per row, in chunks of rows: all at once they would take
    # N P^2 entries, and N grows with P (a pair's rows), so memory would grow as P^3.
    chunk = max(1, _OUTER_ENTRIES // (p * p))
    for s in range(0, n, chunk):
        zs, ws, ds = z[s:s + chunk], w2[s:s + chunk], d[s:s + chunk]
        schur -= np.bincount((zs[:, :, None] * N_CODES + zs[:, None, :]).ravel(),
                             weights=(ws[:, :, None] * ws[:, None, :] / ds[:, None, None]).ravel(),
                             minlength=N_CODES * N_CODES)
    schur = schur.reshape(N_CODES, N_CODES)
    keep = np.r_[0:NORM_CODE, NORM_CODE + 1 : N_CODES]  # g(128) = 0: drop its row and column
    # Solved as a sparse system (codes couple only where one scene point hits both) without
    # LAPACK: a threaded BLAS solve leaves its threads spinning after it returns, which slows the
    # OpenCL kernels that run next on the same cores.
    g = np.zeros(N_CODES)
    g[keep] = spsolve(sp.csc_matrix(schur[np.ix_(keep, keep)]), rhs[keep])
    ln_e = (w2 * (g[z] - log_times[None, :])).sum(axis=1) / d
    ln_e[empty] = np.nan
    return g, ln_e


def _channel_label(c: int, n_channels: int) -> str:
    """``"channel 1 (green)"`` for RGB, ``"channel 0"`` for grey."""
    return f"channel {c} ({('red', 'green', 'blue')[c]})" if n_channels == 3 else f"channel {c}"


def overlap_rows(
    codes: NDArray[np.uint8], uncensored: NDArray[np.bool_], channel: str, code_range: str
) -> NDArray[np.bool_]:
    """The sample rows that tie codes together: those with ``>= 2`` uncensored codes.

    ``codes`` ``(N, P)``, ``uncensored`` ``(256,)`` (True where a code's data
    row has weight > 0).  A row with a single uncensored code is matched
    exactly by its own exposure unknown, whatever the curve (Debevec & Malik
    1997, eq. 3, has one ``ln E_i`` per row), so only rows with ``k_i >= 2``
    constrain it, with ``k_i - 1`` independent code differences each.  Raises
    ``ValueError`` naming ``channel`` when there is no such row, or when their
    differences are fewer than the 255 free values of ``g`` (the
    ``N (P - 1) >= 255`` rule of fully unclipped rows).
    """
    k = uncensored[codes].sum(axis=1)
    rows = k >= 2
    n_rows = int(rows.sum())
    n_diff = int((k[rows] - 1).sum())
    if n_rows == 0:
        raise ValueError(
            f"{channel}: no scene point is unclipped in two frames (no sample has codes in {code_range} in "
            "two or more frames), so nothing ties one frame's codes to another's and the bracket carries no "
            "response information; use exposures closer together, so that the frames overlap in brightness"
        )
    if n_diff < N_CODES - 1:
        raise ValueError(
            f"{channel}: under-determined response fit: too few scene points are unclipped in two frames "
            f"({n_rows} of {codes.shape[0]} samples have codes in {code_range} in two or more frames, giving "
            f"{n_diff} code differences < 255); use exposures closer together, more frames or a more varied scene"
        )
    return rows


def _extrapolate_ends(
    g: NDArray[np.float64], constrained: NDArray[np.bool_], span: int, min_slope: float
) -> NDArray[np.float64]:
    """Replace ``g`` outside the constrained code range by linear extrapolation."""
    out = g.copy()
    idx = np.flatnonzero(constrained)
    lo, hi = int(idx[0]), int(idx[-1])
    for end, sign in ((lo, 1), (hi, -1)):
        ref = idx[:span] if sign == 1 else idx[-span:]
        if ref.size >= 2:
            # least-squares slope in closed form (np.polyfit's LAPACK call wakes BLAS threads)
            x = ref.astype(np.float64) - ref.mean()
            slope = float(np.dot(x, g[ref] - g[ref].mean()) / np.dot(x, x))
        else:
            slope = min_slope
        slope = max(slope, min_slope)
        if sign == 1:
            zz = np.arange(0, lo)
            out[zz] = g[lo] - slope * (lo - zz)
        else:
            zz = np.arange(hi + 1, N_CODES)
            out[zz] = g[hi] + slope * (zz - hi)
    return out


def _monotone(g: NDArray[np.float64], weight: NDArray[np.float64]) -> NDArray[np.float64]:
    """Weighted isotonic projection, then strictly increasing via ``eps * z``."""
    iso = isotonic_regression(g, weights=weight, increasing=True).x
    strict = iso + _STRICT_EPS * np.arange(N_CODES)
    return strict - strict[NORM_CODE]


def _samples(
    flist: list[NDArray[np.uint8]],
    times: NDArray[np.float64],
    sampling: str,
    smoothness: float,
    n_samples: int,
    mask: NDArray[np.bool_] | None,
    cdfs: NDArray[np.float64] | None,
    offsets: Sequence[tuple[int, int]] | None,
    clip_radius: int,
    pairs: list | None,
) -> tuple[NDArray[np.uint8], int, float, NDArray[np.float64]]:
    """The ``(C, N, P)`` sample rows of ``sampling``, the code differences one row carries at least (the
    under-determination guard's unit), the smoothness the solve takes and the rows' weights ``(C, N)``
    (1 for the whole bracket's rows, which stand for equal shares of it; a pair's rows by the pixels they
    stand for, :func:`calib.sampling.pair_rows`).

    lambda is scaled by the mean number of data rows per code (module docstring), ``sqrt(N P / 256)`` for
    rows across the bracket; a pair's row has 2 data codes, not ``P``, so the pair rows count ``2 / P`` of a
    bracket row, and ``"both"`` (the bracket's rows and the pairs' rows in one system) their sum.
    """
    n_frames = len(flist)
    if sampling not in ("bracket", "pairs", "both"):
        raise ValueError(f"sampling must be 'bracket', 'pairs' or 'both', got {sampling!r}")
    if sampling != "bracket" and cdfs is not None:
        raise ValueError("cdfs are the whole bracket's histograms: they apply to sampling='bracket' only")
    parts = []
    if sampling in ("bracket", "both"):
        rows = sample_grossberg(flist, n_samples=n_samples, mask=mask, cdfs=cdfs)  # (C, N, P)
        parts.append((rows, np.ones(rows.shape[:2])))
    if sampling in ("pairs", "both"):
        parts.append(sample_pairs(flist, times, n_samples=n_samples, mask=mask, offsets=offsets,
                                  clip_radius=clip_radius, pairs=pairs, return_weights=True))
    return _combined(parts, sampling, n_frames, smoothness)


def _combined(parts: list[tuple[NDArray[np.uint8], NDArray[np.float64]]], sampling: str, n_frames: int,
              smoothness: float) -> tuple[NDArray[np.uint8], int, float, NDArray[np.float64]]:
    """The sample rows and row weights of ``sampling``'s parts (the bracket's, the pairs', or both) in one
    set, with :func:`_samples`'s code differences per row and smoothness."""
    samples = np.concatenate([p[0] for p in parts], axis=1) if len(parts) > 1 else parts[0][0]
    row_weights = np.concatenate([p[1] for p in parts], axis=1) if len(parts) > 1 else parts[0][1]
    if sampling == "bracket":
        return samples, n_frames - 1, smoothness, row_weights
    if sampling == "pairs":
        return samples, 1, smoothness * np.sqrt(2.0 / n_frames), row_weights
    n_b, n_p = parts[0][0].shape[1], parts[1][0].shape[1]
    rows = (n_b * n_frames + 2 * n_p) / max(n_b + n_p, 1)  # data codes per row, on average
    return samples, 1, smoothness * np.sqrt(rows / n_frames), row_weights


def _fit_channel(
    codes: NDArray[np.uint8],
    log_t: NDArray[np.float64],
    smoothness: float,
    weights: NDArray[np.float64],
    label: str,
    c: int,
    extrapolation_span: int,
    min_slope: float,
    row_weights: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], float, float]:
    """One channel's ``g`` (extrapolated, monotone), its unconstrained codes and the weighted squared
    residual of the returned curve with ``ln E_i`` re-fitted to it, and the weights' sum."""
    uncensored = np.ones(N_CODES, dtype=bool)
    uncensored[[0, N_CODES - 1]] = False
    tied = overlap_rows(codes, uncensored, label, "1..254")
    g, _ = solve_debevec_channel(codes, log_t, smoothness, weights, row_weights)
    # Only rows unclipped in two frames constrain a code (module docstring, "Overlap").
    hits = np.bincount(codes[tied].ravel(), minlength=N_CODES).astype(np.float64)
    constrained = hits > 0
    constrained[0] = constrained[255] = False
    if constrained.sum() < 2:
        raise ValueError(
            f"channel {c}: fewer than 2 unclipped codes in the samples; the "
            "bracket carries no usable response information"
        )
    g = _extrapolate_ends(g, constrained, extrapolation_span, min_slope)
    g = _monotone(g, 1.0 + hits)
    wz = weights[codes] ** 2
    wz[(codes == 0) | (codes == N_CODES - 1)] = 0.0
    if row_weights is not None:
        wz *= row_weights[:, None]
    target = g[codes] - log_t[None, :]
    ln_e = (wz * target).sum(axis=1) / np.maximum(wz.sum(axis=1), 1e-300)
    r = target - ln_e[:, None]
    return g, ~constrained, float((wz * r**2).sum()), float(wz.sum())


def calibrate_debevec(
    frames: Sequence[NDArray[np.uint8]],
    times_s: Sequence[float] | NDArray[np.floating],
    smoothness: float | None = None,
    n_samples: int = 512,
    *,
    weight_floor: float = 1.0,
    extrapolation_span: int = 8,
    min_slope: float = 1e-4,
    mask: NDArray[np.bool_] | None = None,
    cdfs: NDArray[np.float64] | None = None,
    sampling: str = "bracket",
    offsets: Sequence[tuple[int, int]] | None = None,
    clip_radius: int = 8,
    pairs: list | None = None,
) -> ResponseCurve:
    """Recover the inverse camera response of a bracket (Debevec & Malik 1997).

    Parameters
    ----------
    frames:
        ``P >= 2`` uint8 frames of one static scene, equal shapes, ``H x W x 3``
        RGB or ``H x W`` grey (grey gives three identical rows).
    times_s:
        Exposure time of each frame in seconds: finite, ``> 0``, distinct.
    smoothness:
        ``lambda`` of the second-difference prior, relative to the per-code
        data density (see module docstring).  Larger = smoother.  ``None``:
        :data:`SMOOTHNESS` of the sampling (chosen on the robustness family,
        docs/accuracy.md: a pair's row ties two codes only, and its histogram
        tuples are noisier than the whole bracket's, so pair rows need more).
    n_samples:
        Maximum samples per channel from :func:`calib.sampling.sample_grossberg`.
    weight_floor:
        Added to the hat weight, ``> 0``.
    extrapolation_span, min_slope:
        Extrapolation of unconstrained end codes (module docstring).
    mask:
        Optional H×W bool of the pixels to use (see :func:`calib.sampling.sample_grossberg`).
    cdfs:
        Optional :func:`calib.sampling.bracket_cdfs` of these frames and mask, to reuse them.
    sampling:
        ``"bracket"``: tuples across all frames from the whole bracket's
        histograms (:func:`calib.sampling.sample_grossberg`; correspondence-free,
        for hand-held or shaken frames). ``"pairs"``: tuples per pair of
        neighbouring exposures without the longer frame's clipped surroundings
        (:func:`calib.sampling.sample_pairs`; ``n_samples`` per pair): right at
        the top of the curve for JPEG frames, but the frames must be registered
        (a tripod, or ``offsets``).
    offsets, clip_radius:
        For ``"pairs"``: per-frame ``(dx, dy)`` from :func:`merge_cl.align.align_mtb`
        (``None``: registered) and the radius in pixels left out around clipped pixels.
    pairs:
        For ``"pairs"``: optional :func:`calib.sampling.pair_histograms` of these frames and
        options, to reuse them.

    Returns
    -------
    :class:`calib.curve.ResponseCurve` with ``inverse = exp(g)``, strictly
    increasing, ``inverse[c, 128] == 1``.

    Raises
    ------
    ValueError
        Bad frames or times, or an under-determined system
        ``N * (P - 1) < 255`` (too few distinct samples for the 255 free
        values of ``g``), or a channel whose samples unclipped in two frames
        or more give fewer than 255 code differences (no overlap between the
        frames' brightness ranges; see :func:`overlap_rows`).
    """
    flist = as_frame_list(frames)
    times = _validate_times(times_s, len(flist))
    if smoothness is None:
        smoothness = SMOOTHNESS.get(sampling, SMOOTHNESS["bracket"])
    _check_params(smoothness, weight_floor, extrapolation_span, min_slope)
    samples, ties, solve_smoothness, row_weights = _samples(flist, times, sampling, smoothness, n_samples, mask,
                                                            cdfs, offsets, clip_radius, pairs)
    return _fit_samples(samples, times, ties, sampling, solve_smoothness, smoothness, n_samples, weight_floor,
                        extrapolation_span, min_slope, flist[0].shape, clip_radius, row_weights)


def calibrate_debevec_histograms(
    histograms: NDArray[np.integer] | NDArray[np.floating],
    times_s: Sequence[float] | NDArray[np.floating],
    image_size: tuple[int, int],
    smoothness: float | None = None,
    n_samples: int = 512,
    *,
    weight_floor: float = 1.0,
    extrapolation_span: int = 8,
    min_slope: float = 1e-4,
    sampling: str = "bracket",
    pair_counts: tuple[NDArray[np.integer], NDArray[np.integer]] | None = None,
    clip_radius: int = 8,
) -> ResponseCurve:
    """:func:`calibrate_debevec` from per-frame code histograms ``(C, P, 256)`` and, for ``sampling``
    ``"pairs"`` or ``"both"``, the pairs' counts (:func:`calib.sampling.pair_counts`: pairs ``(K, 2)`` and
    counts ``(K, 2, C, 256)``, ``clip_radius`` the one they were counted with, recorded).

    Both samplers read nothing but these counts (Grossberg & Nayar 2003), so this is the same fit as from
    the frames; and the counts of many brackets of one exposure series, summed, fit one curve to all their
    scenes at once (:func:`calib.sampling.samples_from_cdfs`, :func:`calib.sampling.pair_from_counts`): a
    fleet's calibration reduced to a few kB per bracket. ``image_size`` is recorded in the summary.
    """
    h = _checked_histograms(histograms)
    times = _validate_times(times_s, h.shape[1])
    if smoothness is None:
        smoothness = SMOOTHNESS.get(sampling, SMOOTHNESS["bracket"])
    _check_params(smoothness, weight_floor, extrapolation_span, min_slope)
    parts = []
    if sampling in ("bracket", "both"):
        rows = samples_from_cdfs(np.cumsum(h, axis=2) / h.sum(axis=2, keepdims=True), n_samples)
        parts.append((rows, np.ones(rows.shape[:2])))
    if sampling in ("pairs", "both"):
        parts.append(pair_rows(counted_pairs(pair_counts, h.shape), h.shape[1], h.shape[0], n_samples))
    elif sampling != "bracket":
        raise ValueError(f"sampling must be 'bracket', 'pairs' or 'both', got {sampling!r}")
    samples, ties, solve_smoothness, row_weights = _combined(parts, sampling, h.shape[1], smoothness)
    shape = (int(image_size[0]), int(image_size[1])) + (() if h.shape[0] == 1 else (3,))
    return _fit_samples(samples, times, ties, sampling, solve_smoothness, smoothness, n_samples,
                        weight_floor, extrapolation_span, min_slope, shape, clip_radius, row_weights)


def _checked_histograms(histograms: NDArray[np.integer] | NDArray[np.floating]) -> NDArray[np.float64]:
    h = np.asarray(histograms, dtype=np.float64)
    if h.ndim != 3 or h.shape[2] != N_CODES or h.shape[0] not in (1, 3) or h.shape[1] < 2:
        raise ValueError(f"histograms must be (C, P, 256) with C 1 or 3 and P >= 2 frames, got {h.shape}")
    if not np.isfinite(h).all() or (h < 0).any() or (h.sum(axis=2) <= 0).any():
        raise ValueError("histograms must be finite counts >= 0, every frame with some pixels")
    return h


def counted_pairs(pair_counts: tuple[NDArray[np.integer], NDArray[np.integer]] | None,
                  shape: tuple[int, ...]) -> list:
    """The pairs' tuples (:func:`calib.sampling.pair_from_counts`) of ``pair_counts`` for histograms of
    ``shape`` ``(C, P, 256)``; ValueError when they are missing or do not fit."""
    if pair_counts is None:
        raise ValueError("pair sampling needs the pairs' counts (calib.sampling.pair_counts)")
    pairs, counts = (np.asarray(a) for a in pair_counts)
    n_ch, n_frames = shape[0], shape[1]
    if pairs.ndim != 2 or pairs.shape[1:] != (2,) or counts.shape != (pairs.shape[0], 2, n_ch, N_CODES) \
            or pairs.min(initial=0) < 0 or pairs.max(initial=0) >= n_frames or (counts < 0).any():
        raise ValueError(f"pair counts must be (K, 2) frame pairs of {n_frames} frames and (K, 2, {n_ch}, 256) "
                         f"counts >= 0, got {pairs.shape} and {counts.shape}")
    out = [pair_from_counts(int(a), int(b), c) for (a, b), c in zip(pairs, counts)]
    return [p for p in out if p is not None]


def _check_params(smoothness: float, weight_floor: float, extrapolation_span: int, min_slope: float) -> None:
    if not (np.isfinite(smoothness) and smoothness > 0):
        raise ValueError(f"smoothness must be finite and > 0, got {smoothness}")
    if not (np.isfinite(weight_floor) and weight_floor > 0):
        raise ValueError(f"weight_floor must be finite and > 0, got {weight_floor}")
    if isinstance(extrapolation_span, bool) or int(extrapolation_span) < 2:
        raise ValueError(f"extrapolation_span must be >= 2, got {extrapolation_span}")
    if not (np.isfinite(min_slope) and min_slope > 0):
        raise ValueError(f"min_slope must be finite and > 0, got {min_slope}")


def _fit_samples(
    samples: NDArray[np.uint8], times: NDArray[np.float64], ties: int, sampling: str, solve_smoothness: float,
    smoothness: float, n_samples: int, weight_floor: float, extrapolation_span: int, min_slope: float,
    shape: tuple[int, ...], clip_radius: int = 8, row_weights: NDArray[np.float64] | None = None,
) -> ResponseCurve:
    """The solve of :func:`calibrate_debevec` on its samples ``(C, N, P)`` (``ties`` code differences per row,
    ``row_weights`` ``(C, N)`` or None: all 1)."""
    n_frames = len(times)
    n = samples.shape[1]
    if n * ties < N_CODES - 1:
        raise ValueError(
            f"under-determined response fit: N={n} samples x "
            + (f"(P-1)={ties}" if sampling == "bracket" else "1 (one pair per row)")
            + f" = {n * ties} < 255 (requested n_samples={n_samples}, "
            f"P={n_frames} frames); use more samples, more frames or a more "
            "varied scene"
        )
    log_t = np.log(times)
    weights = hat_weights(weight_floor)
    n_ch = samples.shape[0]
    g_all = np.empty((n_ch, N_CODES))
    unconstrained = np.empty((n_ch, N_CODES), dtype=bool)
    sq_res = sq_w = 0.0
    for c in range(n_ch):
        g_all[c], unconstrained[c], res, wsum = _fit_channel(
            samples[c], log_t, solve_smoothness, weights, _channel_label(c, n_ch), c,
            int(extrapolation_span), float(min_slope), None if row_weights is None else row_weights[c])
        sq_res += res
        sq_w += wsum

    if n_ch == 1:
        g_all = np.repeat(g_all, 3, axis=0)
        unconstrained = np.repeat(unconstrained, 3, axis=0)
    return bound_extrapolation(ResponseCurve(
        inverse=np.exp(g_all),
        method=METHOD,
        residual=float(np.sqrt(sq_res / sq_w)),
        unconstrained=unconstrained,
        summary={
            "n_frames": n_frames,
            "times_s": times.tolist(),
            "n_samples": n,
            "image_size": (int(shape[0]), int(shape[1])),
            "channels": 1 if len(shape) == 2 else 3,
        },
        params={
            "smoothness": float(smoothness),
            "n_samples_requested": int(n_samples),
            "weight_floor": float(weight_floor),
            "extrapolation_span": int(extrapolation_span),
            "min_slope": float(min_slope),
            "sampling": {"bracket": "grossberg-nayar-2003-histogram",
                         "pairs": f"grossberg-nayar-2003-histogram-pairs/clip-radius-{int(clip_radius)}",
                         "both": f"grossberg-nayar-2003-histogram+pairs/clip-radius-{int(clip_radius)}"}[sampling],
            "solver": "normal equations, ln E eliminated (Schur complement), scipy.sparse.linalg.spsolve",
        },
    ))
