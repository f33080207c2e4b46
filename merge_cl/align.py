"""Exposure-bracket registration: median threshold bitmaps (MTB) in OpenCL.

After G. Ward, "Fast, Robust Image Registration for Compositing High Dynamic
Range Photographs from Hand-Held Exposures", J. Graphics Tools 8(2), 2003.
Integer translations only (sub-pixel and rotation refinement:
:mod:`merge_cl.registration`). Two changes to Ward's algorithm: both frames of
a pair are thresholded at one shared percentile chosen where neither is
clipped (the median is meaningless for far exposures), and candidates are
scored per valid bit (a raw XOR count favours large shifts). Every frame is
aligned directly to the reference unless ``chain=True``.

Offsets follow OpenCV's shiftMat convention, ``shifted(x+dx, y+dy) =
frame(x, y)``; the reference gets (0, 0). ``tests/reference_mtb.py`` is a
plain-numpy implementation of exactly this algorithm, and the OpenCL path
must give identical offsets. The algorithm step by step, the reference-frame
rule, direct against chained alignment and the kernels' layout (``align.cl``)
are in docs/design.md, "Alignment: median threshold bitmaps"; its host-side
rules (pyramid levels, percentile, reference, candidate choice) in
:mod:`merge_cl.align_rules`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Sequence

import math

import numpy as np
import pyopencl as cl

from merge_cl.align_rules import (
    best_candidate,
    choose_reference,
    clip_fractions,
    exposure_order,
    pair_percentile,
    percentile_threshold,
    pyramid_dims,
    stat_row_step,
)
from merge_cl.context import program, runtime

log = logging.getLogger("hdrcap.align")

POOR_DISAGREEMENT = 0.25
"""Warn when the share of valid bits that disagree at the chosen offset exceeds this."""
MIN_VALID_FRACTION = 0.02
"""Warn when fewer than this share of level-0 pixels are valid at the chosen offset."""
MIN_SIDE = 8
"""Smallest accepted frame side."""

_HIST_CHUNK = 1 << 17  # pixels per histogram work-item
_LOCAL = 4  # work-group size of the one-item-per-row kernels
_FUSED_ROW_PAIRS = 8  # row pairs per grey_pyr_pack work-item, rows per stat_hist work-item (RP in align.cl)
_DS_LOCAL = 8  # work-group size of downsample along a row (faster than PoCL's own choice for a row of 63 items)


def _rows(h: int) -> tuple[int]:
    return (-(-h // _LOCAL) * _LOCAL,)


def _chunks(w: int) -> tuple[int]:
    """Global size along a row of ``downsample`` (16 outputs per item), rounded up to its local size."""
    return (-(-w // (16 * _DS_LOCAL)) * _DS_LOCAL,)


@dataclass(frozen=True)
class AlignResult:
    """Per-frame translations of a bracket, in input order."""

    offsets: list[tuple[int, int]]
    """(dx, dy) to apply to each frame (shifted(x+dx, y+dy) = frame(x, y)); reference (0, 0)."""
    confidence: list[float]
    """1 - disagreement; 1.0 for the reference."""
    disagreement: list[float]
    """Share of valid level-0 bits that disagree with the reference at the chosen offset."""
    reference: int
    """Index of the reference frame in the input list."""


# ----------------------------------------------------------------------------- host-side rules
def validate_frames(frames: Sequence[np.ndarray]) -> list[np.ndarray]:
    """C-contiguous uint8 copies/views of ``frames``; ValueError on bad input."""
    if isinstance(frames, np.ndarray) and frames.ndim in (3, 4) and frames.dtype == np.uint8:
        frames = list(frames)
    frames = list(frames)
    if len(frames) < 2:
        raise ValueError(f"align needs at least two frames, got {len(frames)}")
    out: list[np.ndarray] = []
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.dtype != np.uint8:
            raise ValueError(f"frame {i}: dtype {f.dtype}, expected uint8")
        if not (f.ndim == 2 or (f.ndim == 3 and f.shape[2] == 3)):
            raise ValueError(f"frame {i}: shape {f.shape}, expected H x W x 3 (RGB) or H x W (grey)")
        if min(f.shape[0], f.shape[1]) < MIN_SIDE:
            raise ValueError(f"frame {i}: {f.shape[1]} x {f.shape[0]} px, sides must be >= {MIN_SIDE}")
        out.append(np.ascontiguousarray(f))
    s0 = out[0].shape
    for i, f in enumerate(out[1:], 1):
        if f.shape != s0:
            raise ValueError(f"frame {i}: shape {f.shape} differs from frame 0's {s0}; "
                             "all frames of a bracket must have the same size and channels")
    return out


# ----------------------------------------------------------------------------- OpenCL state
_SLOT_ALIGN = 4096  # bytes between frame slots of a level buffer (sub-buffers need 128)


def _padded(nbytes: int) -> int:
    return -(-max(1, nbytes) // _SLOT_ALIGN) * _SLOT_ALIGN


class _Kernels:
    def __init__(self) -> None:
        prg = program("align.cl")
        # the same kernels with vector-pointer loads and stores, for rows that start 16-byte aligned
        aligned = program("align.cl", "-DALIGNED16")
        i32, u32, u64 = np.int32, np.uint32, np.uint64
        # stat_hist per (rows aligned, statistics on level 0: a one-level pyramid), each build made on
        # first use (a program load is costly even from PoCL's cache)
        self.stat_hist_for = _StatBuilds()
        self.grey_pyr_pack = {}
        for al, prog in ((False, prg), (True, aligned)):
            knl = cl.Kernel(prog, "grey_pyr_pack")
            knl.set_scalar_arg_dtypes([None, None, None, u64, None, i32, i32, i32, i32, i32, i32])
            self.grey_pyr_pack[al] = knl
        pack_types = [None, u64, None, u64, None, None, i32, i32, i32, i32]
        self.pack16 = cl.Kernel(aligned, "pack")
        self.pack16.set_scalar_arg_dtypes(pack_types)
        self.pack = cl.Kernel(prg, "pack")
        self.pack.set_scalar_arg_dtypes(pack_types)
        self.downsample = cl.Kernel(prg, "downsample")
        self.downsample.set_scalar_arg_dtypes([None, u64, None, u64, i32, i32, i32])
        self.histogram = cl.Kernel(prg, "histogram")
        self.histogram.set_scalar_arg_dtypes([None, u64, None, u32, u32])
        self.score9 = cl.Kernel(prg, "score9")
        self.score9.set_scalar_arg_dtypes([None, u64, None, None, i32, i32])


class _StatBuilds(dict):
    """``stat_hist`` kernels by (rows 16-byte aligned, statistics on level 0), built when first asked for."""

    def __missing__(self, key: tuple[bool, bool]) -> cl.Kernel:
        al, stat0 = key
        opts = " ".join(o for o, on in (("-DALIGNED16", al), ("-DSTAT0", stat0)) if on)
        knl = cl.Kernel(program("align.cl", opts), "stat_hist")
        knl.set_scalar_arg_dtypes([None, None, np.int32, np.int32, np.int32])
        self[key] = knl
        return knl


class _Workspace:
    """Device buffers for one frame size, reused across brackets.

    Each pyramid level from 1 up of the whole bracket lives in one buffer, frame
    slot ``i`` at byte ``i * pstride[l]`` (a sub-buffer per slot for the
    per-frame pass), so that the later levels, their histograms, the bitmaps and
    the scores take one launch per level for all frames and pairs.  Level 0 is
    never stored: RGB frames are packed straight into level-0 bitmaps, grey
    frames are their own level 0."""

    def __init__(self, dims: list[tuple[int, int]]) -> None:
        self.dims = dims
        self.ctx = runtime().context
        self.nchunk = [max(1, -(-(h * w) // _HIST_CHUNK)) for h, w in dims]
        self.nfused = max(1, -(-((dims[0][0] + 1) // 2) // _FUSED_ROW_PAIRS))
        s = 1 if len(dims) > 1 else 0
        self.stat_step = stat_row_step(dims[s][0])
        self.nstat = max(1, -(-(-(-dims[s][0] // self.stat_step)) // _FUSED_ROW_PAIRS))
        self.wpr = [-(-w // 32) for _, w in dims]
        self.pstride = [_padded(h * w) for h, w in dims]
        # words per bitmap (threshold words, then valid words), padded like the level slots
        self.bstride = [_padded(2 * h * wpr * 4) // 4 for (h, _), wpr in zip(dims, self.wpr)]
        self.slots = 0
        self.pyr: list[cl.Buffer | None] = []  # per level (none for level 0), all frame slots
        self.pyr_sub: list[list[cl.Buffer | None]] = []  # per frame slot: its level sub-buffers
        self.scratch1: cl.Buffer | None = None  # level-1 target of a one-level pyramid's pass (unused)
        self.hist_dev: list[cl.Buffer] = []  # per level: slots x nchunk x 256 partial counts
        self.hist_host: list[np.ndarray] = []
        self.stat_dev: list[cl.Buffer] = []  # per frame slot: nstat x 256 partial counts
        self.stat_host: list[np.ndarray] = []
        self.bm: list[cl.Buffer | None] = [None] * len(dims)  # per level, all bitmaps
        self.bm_cap = [0] * len(dims)
        self.score_dev: cl.Buffer | None = None
        self.score_host = np.empty(0, np.uint32)

    def ensure_slots(self, n: int) -> None:
        if n <= self.slots:
            return
        mf = cl.mem_flags
        self.slots = n
        self.pyr = [None] + [cl.Buffer(self.ctx, mf.READ_WRITE, n * st) for st in self.pstride[1:]]
        self.pyr_sub = [[None] + [buf.get_sub_region(i * st, h * w)
                                  for buf, st, (h, w) in zip(self.pyr[1:], self.pstride[1:], self.dims[1:])]
                        for i in range(n)]
        h, w = self.dims[0]
        self.scratch1 = cl.Buffer(self.ctx, mf.READ_WRITE, max(1, (h // 2) * (w // 2)))
        self.hist_dev = [cl.Buffer(self.ctx, mf.READ_WRITE, n * c * 256 * 4) for c in self.nchunk]
        self.hist_host = [np.empty((n, c, 256), np.uint32) for c in self.nchunk]
        while len(self.stat_dev) < n:
            self.stat_dev.append(cl.Buffer(self.ctx, mf.READ_WRITE, self.nstat * 256 * 4))
            self.stat_host.append(np.empty((self.nstat, 256), np.uint32))

    def bitmaps(self, level: int, count: int) -> cl.Buffer:
        """The level's bitmap buffer, room for at least ``count`` bitmaps (contents kept only while it fits)."""
        if count > self.bm_cap[level]:
            cap = max(count, 2 * self.bm_cap[level])
            self.bm[level] = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, cap * self.bstride[level] * 4)
            self.bm_cap[level] = cap
        return self.bm[level]  # type: ignore[return-value]

    def scores(self, npairs: int) -> tuple[cl.Buffer, np.ndarray]:
        need = npairs * self.dims[0][0] * 18
        if self.score_host.size < need:
            self.score_dev = cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, need * 4)
            self.score_host = np.empty(need, np.uint32)
        return self.score_dev, self.score_host  # type: ignore[return-value]


_lock = threading.Lock()
_kernels: _Kernels | None = None
_workspaces: dict[tuple[int, int, int], _Workspace] = {}
_MAX_WORKSPACES = 4


def _state(dims: list[tuple[int, int]]) -> tuple[_Kernels, _Workspace]:
    global _kernels
    if _kernels is None:
        _kernels = _Kernels()
    key = (dims[0][0], dims[0][1], len(dims))
    ws = _workspaces.get(key)
    if ws is None:
        if len(_workspaces) >= _MAX_WORKSPACES:
            _workspaces.pop(next(iter(_workspaces)))
        ws = _workspaces[key] = _Workspace(dims)
    return _kernels, ws


def prepare() -> None:
    """Start the OpenCL runtime and load the programs :func:`align_mtb` always uses, ahead of the first
    bracket: a command calls it on a thread while it decodes the frames (the build and PoCL's cache load
    release the GIL), so the first alignment does not wait for them."""
    global _kernels
    with _lock:
        if _kernels is None:
            _kernels = _Kernels()


def release_workspaces() -> None:
    """Drop the device buffers kept for the next bracket of the same size (pyramid levels, bitmaps,
    histograms and scores: about 3.5 bytes per pixel for five frames), for a process that aligns one
    bracket and then needs the memory for the merge; the next call allocates them again."""
    with _lock:
        _workspaces.clear()


class _Bracket:
    """One bracket on the device: statistics, grey pyramids, histograms, the bitmaps made so far.

    Made in two steps: the constructor reads the statistics rows of every frame
    (``hist[i][stat_level]``, enough for every pair's level-0 and level-1
    thresholds); :meth:`build` then makes, in one read of each frame, level 1
    and the level-0 bitmaps at the thresholds asked for, and the further levels
    and their histograms."""

    def __init__(self, frames: list[np.ndarray], dims: list[tuple[int, int]], exclude_range: int) -> None:
        self.k, self.ws = _state(dims)
        self.q = runtime().queue
        self.dims = dims
        self.excl = exclude_range
        self.frames = frames  # keeps USE_HOST_PTR memory alive
        n = self.n = len(frames)
        ws = self.ws
        ws.ensure_slots(n)
        mf = cl.mem_flags
        ctx = ws.ctx
        h, w = dims[0]
        #: the level whose (sampled) histogram gives the clip fractions, the mean grey and the
        #: thresholds of levels 0 and 1; every ``stat_step``-th row of it is counted
        self.stat_level = s = 1 if len(dims) > 1 else 0
        self.stat_step = ws.stat_step
        #: RGB input: level 0 exists only as bitmaps; grey input: the frames themselves
        self.rgb = frames[0].ndim == 3
        self.src: list[cl.Buffer] = []
        self.aligned: list[bool] = []
        for i, f in enumerate(frames):
            # zero-copy on PoCL's CPU device; read-only arrays (shared ground truth) get copied
            host_flag = mf.USE_HOST_PTR if f.flags.writeable else mf.COPY_HOST_PTR
            self.src.append(cl.Buffer(ctx, mf.READ_ONLY | host_flag, hostbuf=f))
            # rows aligned: width a multiple of 16 (RGB rows of 3·w bytes, level-1 rows of 8·k bytes)
            # and the frame itself on a 16-byte boundary (a copy always is)
            self.aligned.append(w % 16 == 0 and (host_flag == mf.COPY_HOST_PTR or f.ctypes.data % 16 == 0))
        self.hist: list[list[np.ndarray | None]] = [[None] * len(dims) for _ in range(n)]
        if self.rgb:
            for i, src in enumerate(self.src):
                knl = self.k.stat_hist_for[self.aligned[i], s == 0]
                knl(self.q, (ws.nstat,), (1,), src, ws.stat_dev[i], w, h, self.stat_step)
                cl.enqueue_copy(self.q, ws.stat_host[i], ws.stat_dev[i], is_blocking=False)
            self.q.finish()
            for i in range(n):
                self.hist[i][s] = ws.stat_host[i].sum(axis=0, dtype=np.int64)
        else:
            for i, (f, src) in enumerate(zip(frames, self.src)):
                if s == 1:
                    h1, w1 = dims[1]
                    self.k.downsample(self.q, _chunks(w1) + (h1, 1), (_DS_LOCAL, 1, 1), src, 0,
                                      ws.pyr_sub[i][1], 0, w, w1, h1)
                    g = np.empty((h1, w1), np.uint8)
                    cl.enqueue_copy(self.q, g, ws.pyr_sub[i][1], is_blocking=True)
                else:
                    g = f
                self.hist[i][s] = np.bincount(g[:: self.stat_step].ravel(), minlength=256).astype(np.int64)
        #: level buffers per frame (level 0: the grey frame, or None for RGB input; the tests read them)
        self.levels = [[(None if self.rgb else src) if l == 0 else ws.pyr_sub[i][l] for l in range(len(dims))]
                       for i, src in enumerate(self.src)]
        #: per level: (frame, threshold) -> bitmap index in the level's bitmap buffer
        self._bitmap_index: list[dict[tuple[int, int], int]] = [{} for _ in dims]

    def build(self, level0: dict[int, set[int]]) -> None:
        """Level 1 and the level-0 bitmaps of each frame at the thresholds ``level0[i]`` (RGB input: one
        pass over each frame, which is not read again), then levels 2 and up and their histograms."""
        ws, dims, n = self.ws, self.dims, self.n
        h, w = dims[0]
        if self.rgb:
            index = self._bitmap_index[0]
            thr = []
            firsts = []
            for i in range(n):
                firsts.append(len(thr))
                for t in sorted(level0.get(i, ())):
                    index[(i, t)] = len(thr)
                    thr.append(t)
            bm = ws.bitmaps(0, max(1, len(thr)))
            thr_buf = cl.Buffer(ws.ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                                hostbuf=np.array(thr or [0], np.int32))
            for i, src in enumerate(self.src):
                g1 = ws.pyr_sub[i][1] if len(dims) > 1 else ws.scratch1
                count = (firsts[i + 1] if i + 1 < n else len(thr)) - firsts[i]
                self.k.grey_pyr_pack[self.aligned[i]](self.q, (ws.nfused,), (1,), src, g1, bm, ws.bstride[0],
                                                      thr_buf, firsts[i], count, w, h, ws.wpr[0], self.excl)
        else:
            self._ensure_bitmaps(0, {(i, t) for i, ts in level0.items() for t in ts})
        for l in range(2, len(dims)):
            (_, ws_), (hd, wd) = dims[l - 1], dims[l]
            self.k.downsample(self.q, _chunks(wd) + (hd, n), (_DS_LOCAL, 1, 1), ws.pyr[l - 1], ws.pstride[l - 1],
                              ws.pyr[l], ws.pstride[l], ws_, wd, hd)
        for l in range(2, len(dims)):
            hl, wl = dims[l]
            self.k.histogram(self.q, (ws.nchunk[l], n), (1, 1), ws.pyr[l], ws.pstride[l], ws.hist_dev[l],
                             hl * wl, _HIST_CHUNK)
            cl.enqueue_copy(self.q, ws.hist_host[l], ws.hist_dev[l], is_blocking=False)
        self.q.finish()
        for i in range(n):
            for l in range(2, len(dims)):
                self.hist[i][l] = ws.hist_host[l][i].sum(axis=0, dtype=np.int64)

    def mean_grey(self, i: int) -> float:
        h = self.hist[i][self.stat_level]
        return float((h * np.arange(256)).sum()) / float(h.sum())

    def threshold(self, i: int, level: int, p: float) -> int:
        """Frame i's threshold at ``level`` for percentile p: levels up to the statistics level share its
        (sampled) histogram, further levels use their own."""
        return percentile_threshold(self.hist[i][max(level, self.stat_level)], p)

    def percentile(self, a: int, b: int) -> tuple[float, bool]:
        s = self.stat_level
        return pair_percentile(clip_fractions(self.hist[a][s]), clip_fractions(self.hist[b][s]))

    def _ensure_bitmaps(self, level: int, wanted: set[tuple[int, int]]) -> cl.Buffer:
        """Pack the (frame, threshold) bitmaps of ``level`` not made yet: one launch for the bracket
        (per frame for a grey frame's own level 0)."""
        index = self._bitmap_index[level]
        new = sorted(wanted - index.keys())
        ws = self.ws
        cap_before = ws.bm_cap[level]
        if level == 0 and self.rgb and new:
            raise RuntimeError(f"align: level-0 bitmaps {new} were not made by build()")
        buf = ws.bitmaps(level, len(index) + len(new))
        if ws.bm_cap[level] != cap_before and index:  # grown: the earlier bitmaps are gone, pack them again
            new = sorted(wanted | index.keys())
            index.clear()
        if not new:
            return buf
        by_frame: dict[int, list[int]] = {}
        for i, t in new:
            by_frame.setdefault(i, []).append(t)
        groups, thr = [], np.zeros(len(index) + len(new), np.int32)
        for i, ts in by_frame.items():
            first = len(index)
            for t in ts:
                thr[len(index)] = t
                index[(i, t)] = len(index)
            groups.append((i, first, len(ts), 0))
        hl, wl = self.dims[level]
        wpr = ws.wpr[level]
        ctx = ws.ctx
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        thr_buf = cl.Buffer(ctx, ro, hostbuf=thr)
        if level == 0:  # the caller's grey frames: separate buffers, any alignment
            for g in groups:
                gb = cl.Buffer(ctx, ro, hostbuf=np.array([(0,) + g[1:]], np.int32))
                self.k.pack(self.q, _rows(hl) + (1,), (_LOCAL, 1), self.src[g[0]], 0, buf, ws.bstride[level],
                            gb, thr_buf, wl, hl, wpr, self.excl)
        else:
            gb = cl.Buffer(ctx, ro, hostbuf=np.array(groups, np.int32))
            # slots are 4096-byte aligned: rows are 16-byte aligned when the width is a multiple of 16
            knl = self.k.pack16 if wl % 16 == 0 else self.k.pack
            knl(self.q, _rows(hl) + (len(groups),), (_LOCAL, 1), ws.pyr[level], ws.pstride[level], buf,
                ws.bstride[level], gb, thr_buf, wl, hl, wpr, self.excl)
        return buf

    def score(self, level: int, pairs: Sequence[tuple[int, int, int, int, int, int]]) -> np.ndarray:
        """(pairs, 9, 2) int64 (diff, valid) counts of the candidates around (dx0, dy0) of each pair
        (reference a, frame b, thresholds ta, tb, dx0, dy0): one pack and one score launch for all."""
        wanted = {(a, ta) for a, _, ta, _, _, _ in pairs} | {(b, tb) for _, b, _, tb, _, _ in pairs}
        buf = self._ensure_bitmaps(level, wanted)
        index = self._bitmap_index[level]
        table = np.array([(index[(a, ta)], index[(b, tb)], dx0, dy0) for a, b, ta, tb, dx0, dy0 in pairs], np.int32)
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        pbuf = cl.Buffer(self.ws.ctx, ro, hostbuf=table)
        hl = self.dims[level][0]
        dev, host = self.ws.scores(len(pairs))
        self.k.score9(self.q, _rows(hl) + (len(pairs),), (_LOCAL, 1), buf, self.ws.bstride[level], pbuf, dev,
                      hl, self.ws.wpr[level])
        host = host[: len(pairs) * hl * 18]
        cl.enqueue_copy(self.q, host, dev, is_blocking=True)
        return host.reshape(len(pairs), hl, 9, 2).sum(axis=1, dtype=np.int64)


def _align_pairs(br: _Bracket, pairs: Sequence[tuple[int, int]],
                 names: Sequence[str] | None = None) -> list[tuple[int, int, int, int]]:
    """Offset of frame b onto frame a (pyramid search) and its level-0 (diff, valid), for each pair (a, b);
    the pairs searched in lockstep, one launch per level for all of them. ``names`` name the frames in
    the warnings (:func:`frame_names`)."""
    label = frame_names(names, len(br.frames))
    pct = []
    for a, b in pairs:
        p, ok = br.percentile(a, b)
        if not ok:
            log.warning("%s and %s share no unclipped grey range; alignment is a guess", label[a], label[b])
        pct.append(p)
    est = [(0, 0, 0, 0)] * len(pairs)
    for level in range(len(br.dims) - 1, -1, -1):
        counts = br.score(level, [(a, b, br.threshold(a, level, p), br.threshold(b, level, p), e[0], e[1])
                                  for (a, b), p, e in zip(pairs, pct, est)])
        est = [best_candidate(c, e[0], e[1]) for c, e in zip(counts, est)]
        if level:
            est = [(2 * dx, 2 * dy, d, v) for dx, dy, d, v in est]
    return est


def _level0_thresholds(br: _Bracket, pairs: Sequence[tuple[int, int]]) -> dict[int, set[int]]:
    """The level-0 thresholds each frame needs for ``pairs`` (its one per pair it is in)."""
    out: dict[int, set[int]] = {}
    for a, b in pairs:
        p, _ = br.percentile(a, b)
        out.setdefault(a, set()).add(br.threshold(a, 0, p))
        out.setdefault(b, set()).add(br.threshold(b, 0, p))
    return out


def _evaluate(br: _Bracket, pairs: Sequence[tuple[int, int, int, int]]) -> list[tuple[int, int]]:
    """(diff, valid) at level 0 of frame b at offset (dx, dy) against frame a, for each (a, b, dx, dy)."""
    rows = []
    for a, b, dx, dy in pairs:
        p, _ = br.percentile(a, b)
        rows.append((a, b, br.threshold(a, 0, p), br.threshold(b, 0, p), dx, dy))
    return [(int(c[4, 0]), int(c[4, 1])) for c in br.score(0, rows)]


def frame_names(names: Sequence[str] | None, n: int) -> list[str]:
    """What the warnings call each frame: its given name (a file name, a camera's frame id), else "frame k"."""
    if names is None:
        return [f"frame {k}" for k in range(n)]
    if len(names) != n:
        raise ValueError(f"{len(names)} frame names for {n} frames")
    return [str(x) for x in names]


def align_mtb(frames: Sequence[np.ndarray], reference: int | None = None,
              times: Sequence[float] | None = None, max_bits: int = 6,
              exclude_range: int = 4, chain: bool = False,
              names: Sequence[str] | None = None) -> AlignResult:
    """Align a bracket with median threshold bitmaps (Ward 2003, with the fixes above).

    ``frames``: H x W x 3 uint8 RGB (or H x W uint8 grey) arrays of one size.
    ``reference``: index of the reference frame (default: middle exposure).
    ``times``: exposure times, used only to choose the default reference.
    ``max_bits``: pyramid levels; offsets up to +-(2**max_bits - 1) px.
    ``exclude_range``: half-width of the exclusion band around the threshold.
    ``chain``: align to the exposure neighbour and accumulate (see module doc).
    ``names``: what the warnings call each frame (file names, frame ids; default "frame k").
    """
    fr = validate_frames(frames)
    n = len(fr)
    label = frame_names(names, n)
    if not 1 <= int(max_bits) <= 15:
        raise ValueError(f"max_bits must be in 1..15, got {max_bits}")
    if not 0 <= int(exclude_range) < 128:
        raise ValueError(f"exclude_range must be in 0..127, got {exclude_range}")
    if times is not None:
        times = [float(t) for t in times]
        if len(times) != n:
            raise ValueError(f"{len(times)} exposure times for {n} frames")
        if not all(0 < t < math.inf for t in times):
            raise ValueError(f"exposure times must be positive and finite, got {times}")
    if reference is not None and (isinstance(reference, bool) or reference != int(reference)
                                  or not 0 <= int(reference) < n):
        raise ValueError(f"reference index {reference!r} is not a frame index (0..{n - 1})")
    dims = pyramid_dims(fr[0].shape[0], fr[0].shape[1], int(max_bits))
    with _lock:
        br = _Bracket(fr, dims, int(exclude_range))
        means = [br.mean_grey(i) for i in range(n)]
        ref = int(reference) if reference is not None else choose_reference(n, means, times)
        offsets: list[tuple[int, int]] = [(0, 0)] * n
        stats: dict[int, tuple[int, int]] = {}
        others = [i for i in range(n) if i != ref]
        if chain:
            order = exposure_order(n, means, times)
            pos = order.index(ref)
            links = [(order[j - step], order[j]) for step in (-1, 1) for j in range(pos + step, n if step > 0 else -1, step)]
            br.build(_level0_thresholds(br, links + [(ref, i) for i in others]))
            found = dict(zip(links, _align_pairs(br, links, label)))
            for step in (-1, 1):
                j = pos + step
                while 0 <= j < n:
                    nb = order[j - step]
                    ddx, ddy, _, _ = found[(nb, order[j])]
                    offsets[order[j]] = (offsets[nb][0] + ddx, offsets[nb][1] + ddy)
                    j += step
            stats = dict(zip(others, _evaluate(br, [(ref, i, *offsets[i]) for i in others])))
        else:
            br.build(_level0_thresholds(br, [(ref, i) for i in others]))
            for i, (dx, dy, d, v) in zip(others, _align_pairs(br, [(ref, i) for i in others], label)):
                offsets[i] = (dx, dy)
                stats[i] = (d, v)
        conf = [1.0] * n
        dis = [0.0] * n
        npix = dims[0][0] * dims[0][1]
        for i in range(n):
            if i == ref:
                continue
            d, v = stats[i]
            dis[i] = d / v if v else 1.0
            conf[i] = 1.0 - dis[i]
            if v < MIN_VALID_FRACTION * npix:
                log.warning("%s: only %d valid bits (%.2f%% of pixels) at offset %s against "
                            "reference %s; alignment unreliable", label[i], v, 100.0 * v / npix, offsets[i], label[ref])
            elif dis[i] > POOR_DISAGREEMENT:
                log.warning("%s: %.1f%% of valid bits disagree with reference %s at offset %s; "
                            "alignment unreliable", label[i], 100.0 * dis[i], label[ref], offsets[i])
        br.frames = []
        br.src = []
    return AlignResult(offsets=offsets, confidence=conf, disagreement=dis, reference=ref)


def align(frames: Sequence[np.ndarray], reference: int | None = None) -> list[tuple[int, int]]:
    """Offsets (dx, dy) per frame (see :func:`align_mtb`)."""
    return align_mtb(frames, reference=reference).offsets
