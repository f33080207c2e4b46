"""Sub-pixel, rotation and perspective refinement of an MTB alignment (hand-held brackets).

Ward's median threshold bitmaps (:mod:`merge_cl.align`) find integer
translations. A hand-held bracket also rotates by a fraction of a degree and
shifts by fractions of a pixel between frames, and both put every edge of the
merged map out of register; the split halves of a real hand-held bracket
(odd vs even frames merged separately, ``bench/split_halves.py``) agree much
better after a Euclidean refinement or a homography than after MTB alone.

Method: the enhanced correlation coefficient (ECC) maximisation of
G. D. Evangelidis & E. Z. Psarakis, "Parametric Image Alignment Using
Enhanced Correlation Coefficient Maximization", IEEE TPAMI 30(10), 2008, as
OpenCV's ``findTransformECC`` implements it, started from the MTB offsets.
ECC is invariant to a gain and offset of the intensities, but frames of a
bracket differ by the response curve as well, so each frame is first turned
into log relative radiance, ``ln(mean_c g_c(z) / dt)``, through the inverse
response, and both are clamped to the radiance range the two frames measure
(their codes 12..240): then they differ only by noise, and what one of them
clipped is flat at the same level in both (a mask cut along the clipped
regions instead removed the edges that carry the registration: 0.65 px off
on a synthetic warp that the clamped fit recovers within 0.01-0.1 px). The
outer 2 % band is left out (a rotated frame shows what lies beyond the
reference's edge there). The fit runs on frames reduced to at most
``max_side`` pixels (box-averaged codes) and the warp is scaled back.

Convention: ``warps[k]`` is a 3×3 matrix mapping a reference pixel (x, y, 1)
to frame k's pixel coordinates (OpenCV's ``WARP_INVERSE_MAP`` sense); the
reference's is the identity. :func:`warp_frames` resamples every frame onto
the reference grid (bilinear on the codes; outside the frame code 0), so the
merge then needs no offsets, and :func:`warp_coverage` says where each frame
has a sample: the merge's ``coverage`` (:mod:`merge_cl.coverage`), which gives a
frame no vote where it does not cover the pixel and flags a pixel that no
frame measures. 8-bit frames only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["MODELS", "Registration", "refine_registration", "warp_coverage", "warp_frames"]

#: Motion models: OpenCV's ECC motion types.
MODELS = {"translation": cv2.MOTION_TRANSLATION, "euclidean": cv2.MOTION_EUCLIDEAN,
          "affine": cv2.MOTION_AFFINE, "homography": cv2.MOTION_HOMOGRAPHY}
_LO, _HI = 12, 240  # reference codes trusted for the fit


@dataclass(frozen=True)
class Registration:
    """Per-frame 3×3 warps (reference pixel → frame pixel) and each fit's correlation (NaN: not refined)."""

    model: str
    reference: int
    warps: tuple[np.ndarray, ...]
    correlation: tuple[float, ...]
    refined: tuple[bool, ...]


def _log_radiance(frame: np.ndarray, inv: np.ndarray, dt: float, scale: float) -> np.ndarray:
    """Box-reduced log relative radiance ``ln(mean_c g_c(z) / dt)`` (float32)."""
    h, w = frame.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    small = cv2.resize(frame, size, interpolation=cv2.INTER_AREA) if scale < 1.0 else frame
    lin = np.zeros(small.shape[:2], np.float64)
    for c in range(3):
        lin += inv[c][small[..., c]]
    return np.log(np.maximum(lin / 3.0, 1e-30) / dt).astype(np.float32)


def _trusted_range(inv: np.ndarray, dt: float) -> tuple[float, float]:
    """Log radiance of codes _LO and _HI in a frame of exposure ``dt`` (the range it measures)."""
    g = inv.mean(axis=0)
    return float(np.log(g[_LO] / dt)), float(np.log(g[_HI] / dt))


def _warp_mask(mask: np.ndarray, est: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Frame k's mask on the template grid, through the reference → frame warp ``est`` (nearest)."""
    size = (shape[1], shape[0])
    flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    if np.allclose(est[2], (0.0, 0.0, 1.0)):
        return cv2.warpAffine(mask, est[:2], size, flags=flags, borderValue=0)
    return cv2.warpPerspective(mask, est, size, flags=flags, borderValue=0)


def refine_registration(
    frames: Sequence[np.ndarray],
    times_s: Sequence[float] | np.ndarray,
    inverse_response: np.ndarray,
    offsets: Sequence[tuple[int, int]] | None,
    reference: int,
    model: str = "euclidean",
    max_side: int = 1024,
    iterations: int = 100,
    eps: float = 1e-6,
) -> Registration:
    """Refine integer MTB ``offsets`` (OpenCV's shiftMat convention, relative to ``reference``) into warps.

    A frame whose fit fails (too little overlap of well-exposed pixels, or
    ECC does not converge) keeps its integer offset, ``refined[k] = False``.
    """
    if model not in MODELS:
        raise ValueError(f"registration model must be one of {', '.join(MODELS)}, got {model!r}")
    n = len(frames)
    if not 0 <= reference < n:
        raise ValueError(f"reference {reference} out of range for {n} frames")
    if any(f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3 for f in frames):
        raise ValueError("registration refinement needs 8-bit H×W×3 frames")
    times = np.asarray(times_s, dtype=np.float64)
    inv = np.asarray(inverse_response, dtype=np.float64)
    offs = [(0, 0)] * n if offsets is None else [tuple(int(v) for v in o) for o in offsets]
    h, w = frames[0].shape[:2]
    scale = min(1.0, float(max_side) / max(h, w))
    s_mat = np.diag([scale, scale, 1.0])
    tmpl = _log_radiance(frames[reference], inv, float(times[reference]), scale)
    t_lo, t_hi = _trusted_range(inv, float(times[reference]))
    mask = np.ones(tmpl.shape, np.uint8)  # not the outer band, where a rotated frame shows what lies beyond
    band = max(2, int(round(0.02 * max(mask.shape))))
    mask[:band] = mask[-band:] = 0
    mask[:, :band] = mask[:, -band:] = 0
    warps, corr, refined = [], [], []
    for k in range(n):
        dx, dy = offs[k][0] - offs[reference][0], offs[k][1] - offs[reference][1]
        start = np.array([[1.0, 0.0, -dx], [0.0, 1.0, -dy], [0.0, 0.0, 1.0]])
        if k == reference:
            warps.append(np.eye(3))
            corr.append(1.0)
            refined.append(True)
            continue
        # Both frames clamped to the radiance range both measure: what one of them clipped is flat at
        # the same level in both, so clipping neither biases the fit nor has to be masked (a mask cut
        # along clipped regions removes the very edges that carry the registration).
        k_lo, k_hi = _trusted_range(inv, float(times[k]))
        lo, hi = max(t_lo, k_lo), min(t_hi, k_hi)
        ok = hi - lo > np.log(2.0)  # at least a stop in common
        if ok:
            a = np.clip(tmpl, lo, hi)
            b = np.clip(_log_radiance(frames[k], inv, float(times[k]), scale), lo, hi)
            small = s_mat @ start @ np.linalg.inv(s_mat)
            init = small.astype(np.float32) if model == "homography" else small[:2].astype(np.float32)
            try:
                cc, init = cv2.findTransformECC(a, b, init, MODELS[model],
                                                (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, eps),
                                                mask, 5)
            except cv2.error:
                ok = False
        if not ok:
            warps.append(start)
            corr.append(float("nan"))
            refined.append(False)
            continue
        full = np.eye(3)
        full[: init.shape[0]] = init
        warps.append(np.linalg.inv(s_mat) @ full @ s_mat)
        corr.append(float(cc))
        refined.append(True)
    return Registration(model, int(reference), tuple(warps), tuple(corr), tuple(refined))


def _warp(img: np.ndarray, m: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    if np.allclose(m[2], (0.0, 0.0, 1.0)):
        return cv2.warpAffine(img, m[:2], size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.warpPerspective(img, m, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def warp_coverage(shape: tuple[int, int], registration: Registration) -> list[np.ndarray]:
    """Per frame, H×W bool: True where the bilinear sample of the warped frame lies wholly inside the frame.

    Every interpolation tap of a covered pixel is a pixel of the frame; an
    uncovered one would have mixed in the border (the reference covers all).
    """
    size = (shape[1], shape[0])
    ones = np.full(shape, 255, np.uint8)
    return [np.ones(shape, bool) if k == registration.reference else _warp(ones, m, size) == 255
            for k, m in enumerate(registration.warps)]


def warp_frames(frames: Sequence[np.ndarray], registration: Registration, clip_code: int = 250) -> list[np.ndarray]:
    """Every frame resampled onto the reference grid (bilinear on the codes).

    Pixels that took anything from outside the frame (not in :func:`warp_coverage`)
    become code 0 and pixels that took anything from a code >= ``clip_code``
    become 255 in that channel: an interpolated value there would be a
    plausible-looking but wrong code, and 0 / 255 are what the merge gives no
    weight. Pass the coverage to the merge as well, so that its rule for pixels
    clipped in every frame looks only at the frames that cover them.
    """
    if len(frames) != len(registration.warps):
        raise ValueError(f"{len(frames)} frames but {len(registration.warps)} warps")
    cover = warp_coverage(frames[0].shape[:2], registration)
    out = []
    for k, (f, m) in enumerate(zip(frames, registration.warps)):
        if k == registration.reference:
            out.append(f)
            continue
        size = (f.shape[1], f.shape[0])
        g = _warp(f, m, size)
        inside = cover[k]
        g[_warp((f >= clip_code).astype(np.uint8) * 255, m, size) > 0] = 255  # per channel, one warp
        g[~inside] = 0
        out.append(g)
    return out
