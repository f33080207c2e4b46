"""Retention: delete the oldest outputs by age and to keep free space; pause capture when it cannot.

Only files the catalog lists as outputs of a written bracket are ever deleted
(never anything else in the output folder); the row stays, with
``pruned_at`` set, so the record of what was captured survives its pixels.

Only brackets inside the *current* output folder are pruned: the disk whose
free space is watched. Rows of files elsewhere — an earlier ``output.dir``
sharing the catalog (``catalog.path``) — are left alone, neither deleted nor
marked, whatever the free space. The catalog stores absolute paths; a relative
one (catalogs of older versions, written relative to the directory that run
started in) is read as ``<output.dir>/<YYYY-MM-DD>/<file>`` — its dated folder
and file name in the current output folder. A catalogued file that is already
gone (deleted by hand) has its row marked pruned but frees nothing: it is
logged (``prune_missing``), not counted as pruned, and pruning for space goes
on to the next bracket.

Free space must stay above ``max(min_free_gb·10⁹ bytes, min_free_percent·total)``, and once a write has
failed for want of space (:meth:`Retention.need_room`) above the room one more such bracket needs, whatever
the configured floor: a disk that is really full is pruned even with both settings at 0.
:meth:`Retention.enforce` first prunes brackets older than ``max_age_days``
(0 = never), then, while free space is below the floor, prunes the oldest
brackets in batches. If the floor still cannot be met the caller pauses
capture (:class:`DiskState.low`) — better no new brackets than broken files.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Callable

from .catalog import Catalog, CatalogError
from .logs import event

__all__ = ["Retention", "DiskState"]

log = logging.getLogger("hdrcap.daemon.retention")
_DATED = re.compile(r"^\d{4}-\d{2}-\d{2}$")


def _size(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


@dataclass(frozen=True)
class Pruned:
    """What one :meth:`Retention._prune` did: rows marked pruned, of which ``deleted`` had files removed
    (``freed_bytes`` in all) and ``missing`` had none left to remove."""

    marked: int = 0
    deleted: int = 0
    missing: int = 0
    freed_bytes: int = 0


@dataclass(frozen=True)
class DiskState:
    free_bytes: int
    total_bytes: int
    floor_bytes: int

    @property
    def low(self) -> bool:
        return self.free_bytes < self.floor_bytes


class Retention:
    def __init__(self, out_dir: Path, catalog: Catalog, max_age_days: float, min_free_gb: float,
                 min_free_percent: float, disk_usage: Callable[[Path], tuple[int, int, int]] = shutil.disk_usage,
                 on_prune: Callable[[int], None] | None = None, on_freed: Callable[[int], None] | None = None) -> None:
        self.out_dir, self.catalog = Path(os.path.abspath(out_dir)), catalog  # as config.resolved(): symlinks kept
        self.max_age_days, self.min_free_gb, self.min_free_percent = max_age_days, min_free_gb, min_free_percent
        self._usage = disk_usage
        self._on_prune = on_prune
        self._on_freed = on_freed
        self.headroom_bytes = 0  # learnt from a write that failed for want of space

    def need_room(self, nbytes: int) -> None:
        """Keep at least ``nbytes`` free from now on (a write failed for want of space: see the module)."""
        self.headroom_bytes = max(self.headroom_bytes, int(nbytes))

    def locate(self, stored: str) -> Path:
        """Where a catalogued path is: absolute as stored; a relative one (older catalogs) in ``out_dir``."""
        p = Path(stored)
        if p.is_absolute():
            return p
        if len(p.parts) >= 2 and _DATED.match(p.parts[-2]):
            return self.out_dir / p.parts[-2] / p.parts[-1]
        return self.out_dir / p

    def _oldest(self, before: datetime | None = None, limit: int = 64):
        return self.catalog.oldest_outputs(before=before, limit=limit, under=self.out_dir)

    def disk(self) -> DiskState:
        total, _used, free = self._usage(self.out_dir)
        floor = int(max(self.min_free_gb * 1e9, self.min_free_percent / 100.0 * total, self.headroom_bytes))
        return DiskState(int(free), int(total), floor)

    def _prune(self, rows) -> Pruned:
        marked = deleted = missing = freed = 0
        folders: set[Path] = set()
        for row in rows:
            removed = 0
            for stored in [row.radiance_path, row.preview_path, *row.frame_paths]:
                if not stored:
                    continue
                p = self.locate(stored)
                folders.add(p.parent)
                try:
                    size = p.stat().st_size
                    p.unlink()
                except FileNotFoundError:
                    continue
                except OSError as exc:
                    event(log, logging.WARNING, "prune_failed", f"cannot delete {p}: {exc.strerror}", path=str(p))
                    continue
                removed += 1
                freed += size
            try:
                self.catalog.mark_pruned(row.id)
            except CatalogError as exc:
                event(log, logging.WARNING, "prune_failed", str(exc))
                break
            marked += 1
            if removed:
                deleted += 1
                if self._on_prune:
                    self._on_prune(1)
            else:
                missing += 1
                event(log, logging.WARNING, "prune_missing", f"bracket {row.id} ({row.captured_at}): its files are "
                      f"already gone; marked pruned, nothing freed",
                      id=row.id, path=row.radiance_path)
        if freed and self._on_freed:
            self._on_freed(freed)
        for folder in folders - {self.out_dir}:
            try:
                folder.rmdir()  # only when empty
            except OSError:
                pass
        return Pruned(marked, deleted, missing, freed)

    def enforce(self) -> DiskState:
        """Prune by age, then by free space; return the disk state afterwards."""
        if self.max_age_days > 0:
            cutoff = datetime.now(timezone.utc) - timedelta(days=self.max_age_days)
            while True:
                rows = self._oldest(before=cutoff)
                if not rows:
                    break
                done = self._prune(rows)
                if done.deleted:
                    event(log, logging.INFO, "pruned_by_age", f"deleted {done.deleted} bracket(s) older than "
                          f"{self.max_age_days:g} days ({_size(done.freed_bytes)})", count=done.deleted,
                          freed_bytes=done.freed_bytes)
                if done.marked == 0:
                    break
        state = self.disk()
        while state.low:
            rows = self._oldest(limit=1)
            if not rows:
                break
            done = self._prune(rows)
            if done.deleted:
                event(log, logging.WARNING, "pruned_for_space", f"disk nearly full ({state.free_bytes / 1e9:.2f} GB "
                      f"free, floor {state.floor_bytes / 1e9:.2f} GB): deleted the {done.deleted} oldest bracket(s) "
                      f"({_size(done.freed_bytes)})", count=done.deleted, free_bytes=state.free_bytes,
                      freed_bytes=done.freed_bytes)
            if done.marked == 0:
                break
            state = self.disk()
        return state
