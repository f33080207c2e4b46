"""Retention: delete the oldest outputs by age and to keep free space; pause capture when it cannot.

Only files the catalog lists as outputs of a written bracket are ever deleted
(never anything else in the output folder); the row stays, with
``pruned_at`` set, so the record of what was captured survives its pixels.

Free space must stay above ``max(min_free_gb·10⁹ bytes, min_free_percent·total)``.
:meth:`Retention.enforce` first prunes brackets older than ``max_age_days``
(0 = never), then, while free space is below the floor, prunes the oldest
brackets in batches. If the floor still cannot be met the caller pauses
capture (:class:`DiskState.low`) — better no new brackets than broken files.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Callable

from .catalog import Catalog, CatalogError
from .logs import event

__all__ = ["Retention", "DiskState"]

log = logging.getLogger("hdrcap.daemon.retention")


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
                 on_prune: Callable[[int], None] | None = None) -> None:
        self.out_dir, self.catalog = Path(out_dir), catalog
        self.max_age_days, self.min_free_gb, self.min_free_percent = max_age_days, min_free_gb, min_free_percent
        self._usage = disk_usage
        self._on_prune = on_prune

    def disk(self) -> DiskState:
        total, _used, free = self._usage(self.out_dir)
        floor = int(max(self.min_free_gb * 1e9, self.min_free_percent / 100.0 * total))
        return DiskState(int(free), int(total), floor)

    def _prune(self, rows) -> int:
        n = 0
        for row in rows:
            for p in [row.radiance_path, row.preview_path, *row.frame_paths]:
                if p:
                    try:
                        os.unlink(p)
                    except FileNotFoundError:
                        pass
                    except OSError as exc:
                        event(log, logging.WARNING, "prune_failed", f"cannot delete {p}: {exc.strerror}", path=p)
            try:
                self.catalog.mark_pruned(row.id)
            except CatalogError as exc:
                event(log, logging.WARNING, "prune_failed", str(exc))
                break
            n += 1
            if self._on_prune:
                self._on_prune(1)
        for folder in {Path(r.radiance_path).parent for r in rows if r.radiance_path}:
            try:
                folder.rmdir()  # only when empty
            except OSError:
                pass
        return n

    def enforce(self) -> DiskState:
        """Prune by age, then by free space; return the disk state afterwards."""
        if self.max_age_days > 0:
            cutoff = datetime.now(timezone.utc) - timedelta(days=self.max_age_days)
            while True:
                rows = self.catalog.oldest_outputs(before=cutoff)
                if not rows or self._prune(rows) == 0:
                    break
                event(log, logging.INFO, "pruned_by_age", f"deleted {len(rows)} bracket(s) older than "
                      f"{self.max_age_days:g} days", count=len(rows))
        state = self.disk()
        while state.low:
            rows = self.catalog.oldest_outputs(limit=1)
            if not rows:
                break
            n = self._prune(rows)
            event(log, logging.WARNING, "pruned_for_space", f"disk nearly full ({state.free_bytes / 1e9:.2f} GB free,"
                  f" floor {state.floor_bytes / 1e9:.2f} GB): deleted the {n} oldest bracket(s)",
                  count=n, free_bytes=state.free_bytes)
            if n == 0:
                break
            state = self.disk()
        return state
