"""The merge plan: per-frame tables of a bracket's radiance merge (Debevec & Malik 1997, eq. (6)).

Everything :mod:`merge_cl.merge`'s kernels need besides the pixels — the log (8-bit) or linear (16-bit)
radiance of each code in each frame, the weights, the noise constants of the predicted-signal pass and
the anti-saturation guard levels — computed once per bracket in float64 and laid out per kernel
(:func:`merge8_tables`, :func:`merge16_tables`).

Weightings
----------
``"noise"`` (default)
    Inverse variance of ``ln E`` from the noise model (shot + read +
    quantisation, :mod:`merge_cl.noise`): ``w = s² / var(s)`` with ``s`` the
    signal as a fraction of the white level (Granados et al. 2010, Hasinoff
    et al. 2010, Hanji et al. 2020). For 8-bit data the quantisation step is
    propagated through the slope of the inverse response. The model is given
    (``noise=``) or fitted to the bracket (:func:`merge_cl.noise.fit_noise`). A
    fitted model that does not describe its bracket (median misfit of the
    measured variances over ×1.3, :data:`merge_cl.noise.MAX_NOISE_MISFIT`:
    JPEG and film-scan brackets, whose processing is not shot + read +
    quantisation noise; the simulated camera's PNG frames fit within ×1.23)
    is not used for weights: that merge falls back to ``"hat_dt"`` and says
    so in ``MergeResult.weighting``: on such brackets hat × Δt is closer to
    the truth than weights from a model that does not hold (simulated JPEG
    brackets, and the real brackets' split halves, ``bench/split_halves.py``).
``"hat"``
    The paper's triangle ``w(z) = z`` for ``z <= 127``, ``255 - z`` above;
    zero at both clip ends. Kept to compare with the peers (OpenCV, Luminance HDR).
``"hat_dt"``
    The hat times ``dt_k`` (the foundation's default; Robertson et al. 2003).

Saturation
----------
Per-channel white levels are detected from the data
(:func:`merge_cl.noise.detect_white_levels`) and codes from the white level
less a noise margin up get no weight (:func:`merge_cl.noise.white_cutoff`);
for 16-bit frames the hat spans 0 … white, so 12/14-bit raw in uint16 works.
A guard lowers a frame's weight (×1e-4, all channels) where the next darker
frame predicts that it reaches the cut-off in some channel (Luminance HDR's
anti-saturation, PR #263), so no highlight is tinted by a clipping channel.

References
----------
P. E. Debevec and J. Malik, "Recovering High Dynamic Range Radiance Maps from
Photographs", SIGGRAPH 1997, eq. (6).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .coverage import check_measured
from .noise import (
    DEFAULT_NOISE,
    NoiseModel,
    detect_white_levels,
    fit_noise,
    noise_weight_tables,
    quantisation_variance,
    white_cutoff,
)

#: Most frames one merge takes (the kernels' frame-pointer table; checked before any frame is read).
MAX_FRAMES = 32

WEIGHTINGS = ("noise", "hat", "hat_dt")
DEFAULT_WEIGHTING = "noise"


def hat_weights(n_codes: int = 256) -> np.ndarray:
    """Debevec & Malik's hat: ``z - Zmin`` below the middle, ``Zmax - z`` above; 0 at the ends."""
    z = np.arange(n_codes, dtype=np.float64)
    zmax = n_codes - 1
    return np.where(z <= zmax / 2.0, z, zmax - z)


def hat_scale(times_s: np.ndarray, weighting: str) -> np.ndarray:
    """Per-frame factor of the hat: 1 (``"hat"``) or ``dt_k / dt_max`` (``"hat_dt"``)."""
    if weighting == "hat":
        return np.ones_like(times_s)
    return times_s / times_s.max()


def check_weighting(weighting: str) -> None:
    """Refuse an unknown weighting, naming the known ones."""
    if weighting not in WEIGHTINGS:
        raise ValueError(f"unknown weighting '{weighting}' (choose from {', '.join(WEIGHTINGS)})")


@dataclass(frozen=True)
class MergePlan:
    """Everything the kernel needs besides the pixels (float64; the launcher casts to float32).

    tab : n×3×256, 8-bit ``ln g - ln dt``; 16-bit ``g / dt``.
    wtab : 8-bit n×3×256 weights; 16-bit n×3×8 weight parameters (see merge.cl).
    ntab : 8-bit ``"noise"``: n×3×258, per code read² + quantisation variance,
        then ``dt_k / g(white)`` and the gain (for the predicted-signal passes).
    guard : n×3 radiance (8-bit: log) at which frame k reaches the cut-off.
    """

    tab: np.ndarray
    wtab: np.ndarray
    ntab: np.ndarray
    guard: np.ndarray
    order: np.ndarray
    white: np.ndarray
    cutoff: np.ndarray
    noise: tuple[NoiseModel, ...]
    weighting: str
    is16: bool
    noise_misfit: float | None = None


def _g_at(inv: np.ndarray, codes: np.ndarray, is16: bool) -> np.ndarray:
    """Inverse response per channel at per-channel codes (16-bit: values, read at v/257 interpolated)."""
    if not is16:
        return inv[np.arange(3), codes]
    grid = np.arange(256.0)
    return np.array([np.interp(codes[c] / 257.0, grid, inv[c]) for c in range(3)])


def _noise_models(frames: Sequence[np.ndarray], times: np.ndarray, inv: np.ndarray, offsets: np.ndarray | None,
                  weighting: str, noise: NoiseModel | Sequence[NoiseModel] | None, white: np.ndarray,
                  curve_for_cut: np.ndarray | None) -> tuple[tuple[NoiseModel, ...] | None, float | None]:
    """One noise model per frame — given, or fitted to the bracket for ``"noise"`` weighting — and the
    fit's misfit (None when nothing was fitted). Models None: the fitted model does not describe the
    bracket (:attr:`merge_cl.noise.NoiseFit.describes_data`)."""
    n = len(frames)
    misfit = None
    if noise is None:
        pre_cut = white_cutoff(white, DEFAULT_NOISE, curve_for_cut)
        models: tuple[NoiseModel, ...] = (DEFAULT_NOISE,) * n
        if weighting == "noise":
            fit = fit_noise(frames, times, inv, white, pre_cut, offsets)
            models = (fit.model,) * n
            misfit = fit.misfit
            if not fit.describes_data:
                return None, misfit
    elif isinstance(noise, NoiseModel):
        models = (noise,) * n
    else:
        models = tuple(noise)
        if len(models) != n or not all(isinstance(m, NoiseModel) for m in models):
            raise ValueError(f"noise: one NoiseModel per frame expected ({n} frames, got {len(models)})")
    return models, misfit


def _tables16(inv: np.ndarray, times: np.ndarray, models: tuple[NoiseModel, ...], white: np.ndarray,
              cutoff: np.ndarray, weighting: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """16-bit ``tab`` (``g / dt``), ``wtab`` (the W16_* weight parameters of merge.cl) and an empty ``ntab``."""
    n = len(models)
    ntab = np.zeros(1)
    tab = inv[None, :, :] / times[:, None, None]
    g_white = _g_at(inv, white, True)
    wtab = np.zeros((n, 3, 8))
    hs = hat_scale(times, weighting)
    for k, m in enumerate(models):
        wtab[k, :, 0] = times[k] / g_white
        wtab[k, :, 1] = m.gain
        wtab[k, :, 2] = m.read**2 + 1.0 / (12.0 * white.astype(np.float64) ** 2)
        wtab[k, :, 3] = hs[k]
        wtab[k, :, 4] = 255.0 / white
        wtab[k, :, 5] = cutoff
    return tab, wtab, ntab


def _tables8(inv: np.ndarray, times: np.ndarray, models: tuple[NoiseModel, ...], white: np.ndarray,
             cutoff: np.ndarray, weighting: str,
             rng: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """8-bit ``tab`` (``ln g - ln dt``), per-code weights ``wtab`` and, for ``"noise"``, ``ntab``."""
    n = len(models)
    ntab = np.zeros(1)
    tab = np.log(inv)[None, :, :] - np.log(times)[:, None, None]
    if weighting == "noise":
        wtab = noise_weight_tables(inv, white, cutoff, models)
        q = quantisation_variance(inv, white)
        g_white = inv[np.arange(3), white]
        ntab = np.zeros((n, 3, 258))
        for k, m in enumerate(models):
            ntab[k, :, :256] = m.read**2 + q
            ntab[k, :, 256] = times[k] / g_white
            ntab[k, :, 257] = m.gain
    else:
        codes = np.arange(256)[None, :]
        valid = (codes > 0) & (codes < cutoff[:, None])
        wtab = hat_scale(times, weighting)[:, None, None] * np.where(valid, hat_weights()[None, :], 0.0)[None]
    if rng is not None:  # below the measured range: no weight (not a cut-off: it guards nothing)
        wtab = wtab * (np.arange(256)[None, :] >= rng[:, :1])[None]
    return tab, wtab, ntab


def plan_merge(
    frames: Sequence[np.ndarray],
    times: np.ndarray,
    inv: np.ndarray,
    offsets: np.ndarray | None,
    weighting: str,
    noise: NoiseModel | Sequence[NoiseModel] | None,
    white: np.ndarray | None = None,
    measured: np.ndarray | None = None,
) -> MergePlan:
    """White levels, cut-offs, noise model and the per-frame tables of a bracket.

    ``measured`` (3×2 codes, :func:`merge_cl.coverage.check_measured`): codes above
    the curve's measured range are cut off like clipped ones, 8-bit codes below it
    get weight 0.
    """
    check_weighting(weighting)
    rng = None if measured is None else check_measured(measured)
    is16 = frames[0].dtype == np.uint16
    white = detect_white_levels(frames) if white is None else np.asarray(white, dtype=np.int64).reshape(3)
    top = 65535 if is16 else 255
    if np.any(white < 2) or np.any(white > top):
        raise ValueError(f"white levels must lie in 2..{top}, got {white.tolist()}")
    curve_for_cut = None if is16 else inv
    models, misfit = _noise_models(frames, times, inv, offsets, weighting, noise, white, curve_for_cut)
    if models is None:
        # the bracket's variances do not follow the model (JPEG or film processing):
        # inverse-variance weights from it would be arbitrary; the foundation's hat × Δt,
        # exactly as asked for (default margins), the misfit kept for the record
        plan = plan_merge(frames, times, inv, offsets, "hat_dt", None, white, measured)
        return dataclasses.replace(plan, noise_misfit=misfit)
    cutoff = white_cutoff(white, models[int(np.argmax(times))], curve_for_cut)
    if rng is not None:
        cutoff = np.minimum(cutoff, rng[:, 1] * 257 + 1 if is16 else rng[:, 1] + 1)
    g_cut = _g_at(inv, cutoff, is16)
    guard = g_cut[None, :] / times[:, None]
    if is16:
        tab, wtab, ntab = _tables16(inv, times, models, white, cutoff, weighting)
    else:
        tab, wtab, ntab = _tables8(inv, times, models, white, cutoff, weighting, rng)
        guard = np.log(guard)
    return MergePlan(tab, wtab, ntab, guard, np.argsort(times, kind="stable").astype(np.int32), white,
                     cutoff, models, weighting, is16, misfit)


def merge8_tables(plan: MergePlan) -> tuple[np.ndarray, np.ndarray]:
    """The per-sample table of ``merge8`` and its per-frame noise constants, in time order.

    ``tab4[k, c, z] = (w, ln g - ln dt, var0, bits)`` (float32, n×3×256×4; the
    last field holds int32 bits): the weight and log radiance of code ``z`` (as
    ``plan.wtab`` and ``plan.tab``), read² + quantisation variance (``plan.ntab``;
    0 without noise weighting); bit 1 of ``bits`` is ``z >= 128`` (the
    clipped-everywhere fallback's "clipped high"), bit 0 is set where this code,
    seen in frame k, guards frame k+1: the code is non-zero and
    either cut off (weight 0) or its log radiance reaches frame k+1's guard level
    (Luminance HDR's anti-saturation, as ``merge_debevec`` tests the previous frame,
    here in float32 on the kernel's own float32 values). ``nsmall[k, c]`` =
    (``dt_k / g_c(white)``, gain_k) for the predicted-signal noise pass.
    """
    order = plan.order
    n = order.size
    w = plan.wtab[order].astype(np.float32)
    lg = plan.tab[order].astype(np.float32)
    gd = plan.guard[order].astype(np.float32)
    tab4 = np.zeros((n, 3, 256, 4), dtype=np.float32)
    tab4[..., 0] = w
    tab4[..., 1] = lg
    nsmall = np.zeros((n, 3, 2), dtype=np.float32)
    if plan.weighting == "noise":
        nt = plan.ntab[order].astype(np.float32)
        tab4[..., 2] = nt[..., :256]
        nsmall[..., 0] = nt[..., 256]
        nsmall[..., 1] = nt[..., 257]
    nonzero = np.arange(256) > 0
    cut = nonzero & (w <= 0.0) & (np.arange(256) >= plan.cutoff[:, None])[None]
    reach = nonzero & (w[:-1] > 0.0) & (lg[:-1] >= gd[1:, :, None])
    bits = tab4.view(np.int32)[..., 3]
    bits[:-1] = (cut[:-1] | reach).astype(np.int32)
    bits |= (np.arange(256, dtype=np.int32) >= 128) << 1
    return tab4, nsmall


def is_linear_curve(g: np.ndarray, rtol: float = 1e-9) -> bool:
    """Whether every row of ``g`` (…×256 curve or table, e.g. a linear sensor's ``g(z)/dt``) is
    proportional to the code from code 1 up (node 0 is free): then ``merge16`` interpolates it in
    closed form (``-DLINEAR16``: two multiply-adds instead of a table gather per sample)."""
    rows = np.asarray(g, dtype=np.float64).reshape(-1, 256)
    line = rows[:, 1:2] * np.arange(1, 256, dtype=np.float64)[None, :]
    return bool(np.all(np.abs(rows[:, 1:] - line) <= rtol * np.abs(line)))


def merge16_tables(plan: MergePlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tables of ``merge16``, in time order: ``tab2[k, c, i] = (g(i)/dt_k, g(i+1)/dt_k)`` (the
    interpolation's two ends in one 8-byte entry; i = 255 repeats its own value), the W16_* weight
    parameters (``plan.wtab``) and the linear guard levels (``plan.guard``)."""
    tab = plan.tab[plan.order]
    tab2 = np.empty((*tab.shape, 2), dtype=np.float32)
    tab2[..., 0] = tab
    tab2[..., :255, 1] = tab[..., 1:]
    tab2[..., 255, 1] = tab[..., 255]
    return tab2, plan.wtab[plan.order], plan.guard[plan.order]
