"""Timing helpers for the MTB bracket alignment (Ward 2003, "Fast, Robust Image
Registration for Compositing High Dynamic Range Photographs from Hand-Held
Exposures", J. Graphics Tools 8(2)).

``time_align(frames)`` times, on the same input and in the same run:

* ``ours``: :func:`merge_cl.align.align_mtb` (first call, which compiles the
  program and allocates buffers, reported separately as ``ours_first_s``);
* ``opencv``: ``cv2.cvtColor`` of every frame + ``AlignMTB.calculateShift`` of
  every other frame against the same reference (what ``AlignMTB.process``
  does), with OpenCV's default threading;
* ``reference`` (optional, slow): ``tests/reference_mtb.py``.

Ours and OpenCV are run interleaved, best of ``repeats`` each.
``kernel_profile(frames)`` gives the OpenCL profiling-event time per kernel of
one ``align_mtb`` call (sum over launches, and the launch count).

``synthetic_bracket(h, w)`` makes a textured, exposure-bracketed, shifted test
input; ``python bench/bench_align.py`` prints a 12-megapixel 5-frame result.
"""

from __future__ import annotations

import json
import time
from typing import Sequence

import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from merge_cl.align import align_mtb  # noqa: E402
from timing import best_of  # noqa: E402


def time_align(frames: Sequence[np.ndarray], repeats: int = 3, with_reference: bool = False) -> dict:
    """Seconds (best of ``repeats``) for ours vs OpenCV (vs reference) and their offsets."""
    frames = [np.ascontiguousarray(f) for f in frames]
    t0 = time.perf_counter()
    first = align_mtb(frames)
    ours_first = time.perf_counter() - t0
    ref = first.reference
    mtb = cv2.createAlignMTB()

    def run_cv() -> list[tuple[int, int]]:
        g = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) if f.ndim == 3 else f for f in frames]
        return [(0, 0) if i == ref else tuple(int(v) for v in mtb.calculateShift(g[ref], gi))
                for i, gi in enumerate(g)]

    # interleaved (ours, OpenCV, ours, ...) so that load from other jobs hits both alike
    ours_s = cv_s = float("inf")
    for _ in range(repeats):
        t, res = best_of(lambda: align_mtb(frames, reference=ref), 1)
        ours_s = min(ours_s, t)
        t, cv_off = best_of(run_cv, 1)
        cv_s = min(cv_s, t)
    out = {
        "shape": list(frames[0].shape),
        "frames": len(frames),
        "reference": ref,
        "ours_s": ours_s,
        "ours_first_s": ours_first,
        "opencv_s": cv_s,
        "speedup_vs_opencv": cv_s / ours_s,
        "ours_offsets": [list(o) for o in res.offsets],
        "opencv_offsets": [list(o) for o in cv_off],
        "ours_confidence": res.confidence,
    }
    if with_reference:
        from tests import reference_mtb

        rs, roff = best_of(lambda: reference_mtb.align_mtb(frames, reference=ref), 1)
        out["reference_s"] = rs
        out["reference_offsets"] = [list(o) for o in roff]
    return out


def synthetic_bracket(h: int, w: int, n: int = 5, stops: float = 1.0, max_shift: int = 12,
                      seed: int = 0) -> tuple[list[np.ndarray], list[tuple[int, int]]]:
    """RGB frames cut from one log-textured radiance field at random shifts.

    Returns the frames and the true (dx, dy) of each frame onto frame n // 2.
    """
    rng = np.random.default_rng(seed)
    m = max_shift
    hh, ww = h + 2 * m, w + 2 * m
    small = rng.standard_normal((hh // 4 + 2, ww // 4 + 2)).astype(np.float32)
    coarse = cv2.resize(cv2.GaussianBlur(small, (0, 0), 3), (ww, hh), interpolation=cv2.INTER_LINEAR)
    fine = cv2.GaussianBlur(rng.standard_normal((hh, ww)).astype(np.float32), (0, 0), 1.5)
    logE = 1.2 * coarse / coarse.std() + 0.6 * fine / fine.std()
    shifts = [(int(a), int(b)) for a, b in rng.integers(-m, m + 1, size=(n, 2))]
    frames = []
    for i, (sx, sy) in enumerate(shifts):
        crop = logE[m + sy: m + sy + h, m + sx: m + sx + w]
        v = np.exp(crop + np.log(2.0) * stops * (i - n // 2)) * 0.18
        y = 255.0 * np.clip(v, 0.0, 1.0) ** (1 / 2.2)
        frames.append(np.repeat(np.rint(y).astype(np.uint8)[..., None], 3, axis=2))
    r = shifts[n // 2]
    return frames, [(sx - r[0], sy - r[1]) for sx, sy in shifts]


def kernel_profile(frames: Sequence[np.ndarray], repeats: int = 3, **kw) -> dict:
    """Per-kernel device seconds of one ``align_mtb(frames, **kw)`` (best of ``repeats`` by total).

    Wraps the module's kernel objects so every launch's profiling event is kept;
    the queue is created with profiling enabled (``merge_cl.context``).
    """
    import collections
    import sys

    mod = sys.modules["merge_cl.align"]
    align_mtb(frames, **kw)  # build, buffers
    kern = mod._kernels
    events: dict[str, list] = collections.defaultdict(list)
    saved = dict(vars(kern))

    def wrap(name, k):
        def call(*a, **k2):
            e = k(*a, **k2)
            events[name].append(e)
            return e
        return call

    best: dict | None = None
    try:
        for name, k in saved.items():
            if isinstance(k, dict):  # a family of builds (stat_hist_for, grey_pyr_pack): one name per build
                setattr(kern, name, {key: wrap(f"{name}{key}", kk) for key, kk in k.items()})
            else:
                setattr(kern, name, wrap(name, k))
        for _ in range(repeats):
            events.clear()
            t0 = time.perf_counter()
            align_mtb(frames, **kw)
            wall = time.perf_counter() - t0
            prof = {n: {"s": sum(e.profile.end - e.profile.start for e in ev) * 1e-9, "launches": len(ev)}
                    for n, ev in events.items()}
            total = sum(v["s"] for v in prof.values())
            if best is None or total < best["kernels_s"]:
                best = {"wall_s": wall, "kernels_s": total, "per_kernel": prof}
    finally:
        for name, k in saved.items():
            setattr(kern, name, k)
    return best


if __name__ == "__main__":
    fr, truth = synthetic_bracket(3000, 4000)
    result = time_align(fr, repeats=5)
    result["true_offsets"] = [list(t) for t in truth]
    result["kernel_profile"] = kernel_profile(fr, reference=result["reference"])
    print(json.dumps(result, indent=1))


def compare_chain(brackets: Sequence[tuple[Sequence[np.ndarray], Sequence[float], Sequence[tuple[int, int]]]]) -> dict:
    """Exact-recovery counts of direct-to-reference vs chained alignment.

    ``brackets``: (frames, times, true offsets onto the default reference) each.
    """
    out = {"offsets": 0, "direct_exact": 0, "chain_exact": 0}
    for frames, times, truth in brackets:
        d = align_mtb(frames, times=times)
        c = align_mtb(frames, times=times, chain=True)
        out["offsets"] += len(frames) - 1
        out["direct_exact"] += sum(o == tuple(t) for i, (o, t) in enumerate(zip(d.offsets, truth)) if i != d.reference)
        out["chain_exact"] += sum(o == tuple(t) for i, (o, t) in enumerate(zip(c.offsets, truth)) if i != c.reference)
    return out
