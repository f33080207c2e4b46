"""Auto-bracketing: the next bracket's exposures from the last radiance map.

Goal (issue 4): the darkest and the brightest parts of the scene both well
exposed, with as few frames as possible, within the camera's limits.

With the camera's inverse response f⁻¹ (the one the last map was merged with,
on the same relative scale: E = f⁻¹(z)/Δt) a pixel of radiance E reaches code
z at Δt = f⁻¹(z)/E. So

* the shortest exposure puts the bright end — per channel the 99.9th
  percentile of E — at or below code ``Z_HIGH`` = 235 in every channel:
  Δt_min = min_c f⁻¹_c(235) / E_c,99.9;
* the longest exposure lifts the dark end — the 1st percentile of the
  per-pixel brightest channel (a pixel counts as seen when one channel is) —
  to code ``Z_LOW`` = 40: Δt_max = max_c f⁻¹_c(40) / E_max,1;
* between them frames are spaced evenly in log time, no more than
  ``auto_max_ev_step`` stops apart (Debevec's hat weights need overlap), so
  n = ⌈log2(Δt_max/Δt_min) / step⌉ + 1, clamped to
  [``auto_min_frames``, ``auto_max_frames``];
* where the last map was clipped high in every frame in more than 0.1 % of
  pixels its E is only a lower bound, so Δt_min is shortened by one more step
  (likewise Δt_max lengthened for pixels clipped low) — the plan walks out to
  the scene's range over successive brackets instead of guessing.

Times are then clamped to [min_exposure, max_exposure] ∩ the camera's range
and snapped to its marked speeds (:func:`capture.bracket.snap_to_supported`);
duplicates after snapping are dropped. A scene whose range about fits one
exposure can snap to fewer than ``max(min_frames, 2)`` speeds (a one-frame
"bracket" cannot be merged); the plan is then widened with neighbouring
supported speeds — alternately one longer and one shorter, each the allowed
speed nearest to ``auto_max_ev_step`` stops beyond the plan's end, the next
one beyond it at the limits — until it has enough (or the allowed speeds run
out). Percentiles use at most ~512×512 sampled pixels, so a 12 MP map costs a
few milliseconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from merge_cl.merge import CLIPPED_HIGH, CLIPPED_LOW

from ..bracket import snap_to_supported

__all__ = ["plan_auto_bracket", "Z_HIGH", "Z_LOW"]

Z_HIGH = 235
Z_LOW = 40
_CLIP_SHARE = 1e-3


def plan_auto_bracket(
    radiance: np.ndarray,
    inverse_response: np.ndarray,
    supported_s: Sequence[float],
    clipped: np.ndarray | None = None,
    max_ev_step: float = 2.0,
    min_frames: int = 2,
    max_frames: int = 9,
    min_exposure_s: float = 1 / 8000,
    max_exposure_s: float = 30.0,
    true_time=lambda t: t,
) -> list[float]:
    """Nominal exposure times (ascending) for the next bracket; see the module docstring.

    ``radiance`` H×W×3 relative radiance, ``inverse_response`` 3×256 (the one
    that merged it), ``clipped`` the merge's H×W flags. ``true_time`` maps a
    nominal (marked) time to the true one used in radiometry, so that the plan
    is computed in true times and snapped in marked ones.
    """
    rad = np.asarray(radiance)
    inv = np.asarray(inverse_response, dtype=np.float64)
    if rad.ndim != 3 or rad.shape[2] != 3 or inv.shape != (3, 256):
        raise ValueError(f"auto-bracket needs H×W×3 radiance and a 3×256 inverse response, got {rad.shape}, {inv.shape}")
    step = max(1, int(max(rad.shape[:2]) // 512))
    sub = rad[::step, ::step].reshape(-1, 3).astype(np.float64)
    sub = sub[np.all(np.isfinite(sub), axis=1)]
    if sub.size == 0:
        raise ValueError("auto-bracket: the last radiance map has no finite pixels")
    tiny = 1e-12
    hi = np.maximum(np.percentile(sub, 99.9, axis=0), tiny)
    lo = max(float(np.percentile(sub.max(axis=1), 1.0)), tiny)
    t_min = float(np.min(inv[:, Z_HIGH] / hi))
    t_max = float(np.max(inv[:, Z_LOW]) / lo)
    if clipped is not None and clipped.size:
        c = np.asarray(clipped)[::step, ::step]
        if np.count_nonzero(c & CLIPPED_HIGH) > _CLIP_SHARE * c.size:
            t_min /= 2.0 ** max_ev_step
        if np.count_nonzero(c & CLIPPED_LOW) > _CLIP_SHARE * c.size:
            t_max *= 2.0 ** max_ev_step
    sup = sorted(float(s) for s in supported_s)
    lo_lim = max(min_exposure_s, sup[0])
    hi_lim = min(max_exposure_s, sup[-1])
    true_lo, true_hi = true_time(snap_to_supported(lo_lim, sup)), true_time(snap_to_supported(hi_lim, sup))
    t_min = min(max(t_min, true_lo), true_hi)
    t_max = min(max(t_max, true_lo), true_hi)
    if t_max < t_min:
        t_min, t_max = t_max, t_min
    span = math.log2(t_max / t_min) if t_max > t_min else 0.0
    n = int(math.ceil(span / max_ev_step - 1e-9)) + 1
    n = min(max(n, min_frames), max_frames)
    if span == 0.0:  # a flat scene: min_frames around the one good exposure, max_ev_step apart
        centre = math.log2(t_min)
        logs = [centre + max_ev_step * (i - (n - 1) / 2) for i in range(n)]
    else:
        logs = [math.log2(t_min) + span * i / (n - 1) for i in range(n)]
    allowed = [s for s in sup if lo_lim * 0.99 <= s <= hi_lim * 1.01] or sup
    plan = sorted({snap_to_supported(2.0 ** v, allowed) for v in logs})
    return widen(plan, allowed, max(min_frames, 2), max_ev_step)


def widen(plan: Sequence[float], allowed: Sequence[float], need: int, max_ev_step: float) -> list[float]:
    """``plan`` plus neighbouring ``allowed`` speeds until it has ``need`` (see the module docstring)."""
    out = sorted(set(float(t) for t in plan))
    speeds = sorted(set(float(s) for s in allowed))
    longer = True
    stuck = 0
    while out and len(out) < need and stuck < 2:
        end = out[-1] if longer else out[0]
        beyond = [s for s in speeds if (s > end * 1.001 if longer else s < end / 1.001)]
        if beyond:
            target = math.log2(end) + (max_ev_step if longer else -max_ev_step)
            out = sorted(set(out) | {min(beyond, key=lambda s: abs(math.log2(s) - target))})
            stuck = 0
        else:
            stuck += 1  # this side is at the limit: the other side only
        longer = not longer
    return out
