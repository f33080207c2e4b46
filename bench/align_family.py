"""MTB registration on the robustness family: each frame's offset against the true shift.

Offsets only (no curve, no merge), so it runs in minutes where ``bench/family.py`` takes an hour. Per case
and frame it prints the error of hdrcap's alignment (``capture.pipeline.align_frames``, the OpenCL path)
against the family's ground truth (``FamilyCase.shifts``, made relative to the reference), and the
frame's clip fractions and median grey on the alignment's statistics sample (every k-th row of pyramid
level 1, ``merge_cl.align_rules``), then the number of cases per half with any frame more than 1 px off.

``--variants`` also runs plain-numpy variants of the rule (``tests/reference_mtb.py``'s bitmaps and
scores) on the same frames, to compare registration strategies before touching the kernels:
``direct`` (the shipped rule), ``chain`` (neighbour-to-neighbour offsets composed), ``coarse64``
(an exhaustive search over the whole offset range at the coarsest pyramid level with sides >= 64 px,
then Ward's +-1 per finer level) and ``chain-coarse64``.

Usage: ``python bench/align_family.py [--variants] [CASE ...]`` (default: all cases).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.family_cases import N_CASES, make_case  # noqa: E402
from capture.pipeline import align_frames, frames_for_alignment  # noqa: E402
from tests import reference_mtb as ref_mtb  # noqa: E402

Offsets = list[tuple[int, int]]


def errors(offsets: Offsets, truth: Offsets) -> list[int]:
    """Chebyshev error (px) of each frame's offset."""
    return [max(abs(a[0] - b[0]), abs(a[1] - b[1])) for a, b in zip(offsets, truth)]


def _pair_coarse(ga: np.ndarray, gb: np.ndarray, side: int, max_bits: int = 6, excl: int = 4) -> tuple[int, int]:
    """Offset of grey frame gb onto ga: exhaustive at the coarsest level with sides >= ``side``."""
    pa, pb = ref_mtb.pyramid(ga, max_bits), ref_mtb.pyramid(gb, max_bits)
    s = ref_mtb.stat_level(pa)
    sa, sb = ref_mtb.stat_sample(pa), ref_mtb.stat_sample(pb)
    p = ref_mtb.percentile(sa, sb)
    top = len(pa) - 1
    while top > 0 and min(pa[top].shape) < side:
        top -= 1
    reach = (2**max_bits - 1) >> top
    dx = dy = 0
    for level in range(top, -1, -1):
        la, lb = pa[level], pb[level]
        ta = ref_mtb.threshold(sa if level <= s else la, p)
        tb = ref_mtb.threshold(sb if level <= s else lb, p)
        r = reach if level == top else 1
        cands = [(dx + i, dy + j) + ref_mtb.counts(la, ta, lb, tb, dx + i, dy + j, excl)
                 for j in range(-r, r + 1) for i in range(-r, r + 1)]
        vmax = max(c[3] for c in cands)
        ok = [(c[2] / c[3], abs(c[0]) + abs(c[1]), k, c[0], c[1])
              for k, c in enumerate(cands) if c[3] > 0 and 2 * c[3] >= vmax]
        if ok:
            dx, dy = min(ok)[3:]
        if level:
            dx, dy = 2 * dx, 2 * dy
    return dx, dy


def variant_offsets(grey: list[np.ndarray], ref: int, name: str) -> Offsets:
    """Offsets of one numpy variant (see the module doc), frames in exposure order."""
    pair = ((lambda a, b: _pair_coarse(a, b, 64)) if "coarse64" in name
            else (lambda a, b: ref_mtb.align_pair(a, b)))
    n = len(grey)
    off: Offsets = [(0, 0)] * n
    if not name.startswith("chain"):
        return [(0, 0) if j == ref else pair(grey[ref], grey[j]) for j in range(n)]
    for step in (-1, 1):
        j = ref + step
        while 0 <= j < n:
            d = pair(grey[j - step], grey[j])
            off[j] = (off[j - step][0] + d[0], off[j - step][1] + d[1])
            j += step
    return off


VARIANTS = ("direct", "chain", "coarse64", "chain-coarse64")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", type=int)
    ap.add_argument("--variants", action="store_true", help="also run the numpy variants")
    args = ap.parse_args(argv)
    idx = args.cases or list(range(N_CASES))
    names = ("hdrcap",) + (VARIANTS if args.variants else ())
    bad = {nm: {"A": 0, "B": 0} for nm in names}
    for i in idx:
        case = make_case(i)
        _, offsets, ref = align_frames(case.frames, case.times_s)
        rx, ry = case.shifts[ref]
        truth = [(dx - rx, dy - ry) for dx, dy in case.shifts]
        grey = [ref_mtb.grey(f) for f in frames_for_alignment(case.frames)]
        stats = []
        for g in grey:
            s = ref_mtb.stat_sample(ref_mtb.pyramid(g, 6))
            stats.append(f"lo {np.mean(s <= ref_mtb.CLIP_LO):.2f} hi {np.mean(s >= ref_mtb.CLIP_HI):.2f} "
                         f"med {int(np.median(s))}")
        results = {"hdrcap": errors(offsets, truth)}
        for nm in names[1:]:
            results[nm] = errors(variant_offsets(grey, ref, nm), truth)
        print(f"case {i} ({case.half}) ref {ref}: {case.label}")
        for k, st in enumerate(stats):
            print(f"  frame {k}: {st}  err " + " ".join(f"{nm} {results[nm][k]}" for nm in names))
        for nm in names:
            bad[nm][case.half] += max(results[nm]) > 1
        sys.stdout.flush()
    for nm in names:
        print(f"{nm}: cases with a frame > 1 px off: A {bad[nm]['A']}, B {bad[nm]['B']} (of {len(idx)} cases)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
