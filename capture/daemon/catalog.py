"""The bracket catalog: one SQLite row per bracket, whatever became of it.

SQLite in WAL mode with a busy timeout, so readers in other processes
(``sqlite3 catalog.sqlite``, a web page) never see "database is locked" and
never block the daemon; the daemon is the only writer and serialises its
writes through one connection and a lock. Each row is one transaction: a
crash or a full disk can lose the row being written, never corrupt earlier
ones (SQLite's journal guarantees it).

Columns: ``captured_at`` (UTC ISO 8601), ``camera`` (make model serial),
``status`` (``written`` | ``discarded`` | ``dropped`` | ``failed``),
``reason`` (for the others), ``nominal_s``/``true_s`` (JSON lists of the
exposures commanded and reported), ``curve_id`` (calibration store id or
NULL) and ``curve_source`` (``store`` | ``recovered`` | ``linear``),
``offsets``/``confidence`` (JSON, alignment), ``radiance_path``,
``preview_path``, ``frame_paths`` (JSON), luminance ``lum_min``, ``lum_p01``,
``lum_p50``, ``lum_p99``, ``lum_max``, ``clipped_share``, ``consistency_rms``
(stops, calibration check), ``stage_s`` (JSON per-stage seconds), ``error``,
``pruned_at`` (set when retention deleted the files).

Paths are absolute (since the daemon resolves ``output.dir``); catalogs from
older versions may hold paths relative to the directory that run was started
in — :class:`~.retention.Retention` reads those as ``<output.dir>/<date>/<file>``.

Schema changes are made on open, idempotently (``CREATE … IF NOT EXISTS``), so
a catalog of any earlier version keeps working: ``brackets_live`` is a partial
index on the rows retention looks for (written, not pruned), so its queries
cost O(live rows) however many pruned or discarded rows months of operation
have left.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

__all__ = ["Catalog", "CatalogError", "CatalogRow", "SavedBracket"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS brackets (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    captured_at TEXT NOT NULL,
    camera TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('written', 'discarded', 'dropped', 'failed')),
    reason TEXT,
    nominal_s TEXT,
    true_s TEXT,
    curve_id INTEGER,
    curve_source TEXT,
    offsets TEXT,
    confidence TEXT,
    radiance_path TEXT,
    preview_path TEXT,
    frame_paths TEXT,
    lum_min REAL, lum_p01 REAL, lum_p50 REAL, lum_p99 REAL, lum_max REAL,
    clipped_share REAL,
    consistency_rms REAL,
    stage_s TEXT,
    error TEXT,
    pruned_at TEXT
);
CREATE INDEX IF NOT EXISTS brackets_time ON brackets (captured_at);
CREATE INDEX IF NOT EXISTS brackets_live ON brackets (captured_at, id) WHERE status = 'written' AND pruned_at IS NULL;
"""
_COLUMNS = ("captured_at", "camera", "status", "reason", "nominal_s", "true_s", "curve_id", "curve_source",
            "offsets", "confidence", "radiance_path", "preview_path", "frame_paths", "lum_min", "lum_p01",
            "lum_p50", "lum_p99", "lum_max", "clipped_share", "consistency_rms", "stage_s", "error")


class CatalogError(Exception):
    """The catalog cannot be opened or written; the message names the file."""


@dataclass(frozen=True)
class CatalogRow:
    id: int
    captured_at: str
    radiance_path: str | None
    preview_path: str | None
    frame_paths: list[str]


@dataclass(frozen=True)
class SavedBracket:
    """A written bracket as a re-merge needs it: its frames, the exposures the camera reported, when and by
    which camera it was taken (:meth:`Catalog.saved_brackets`)."""

    id: int
    captured_at: str
    camera: str
    true_s: list[float]
    radiance_path: str | None
    frame_paths: list[str]


class Catalog:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, timeout=10.0, check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA busy_timeout=10000")
            # a bounded WAL (checkpoint every 100 pages, truncated back to 1 MB): on a nearly full disk the
            # journal must not grow by megabytes between checkpoints (https://www.sqlite.org/wal.html)
            self._db.execute("PRAGMA wal_autocheckpoint=100")
            self._db.execute("PRAGMA journal_size_limit=1048576")
            self._db.executescript(_SCHEMA)
            ok = self._db.execute("PRAGMA quick_check").fetchone()[0]
        except (sqlite3.Error, OSError) as exc:
            raise CatalogError(f"{self.path}: cannot open the catalog: {exc}") from None
        if ok != "ok":
            raise CatalogError(f"{self.path}: catalog fails its integrity check: {ok}")

    def add(self, row: Mapping[str, Any]) -> int:
        """Insert one bracket row (keys from the column list; lists/dicts stored as JSON); returns its id."""
        unknown = set(row) - set(_COLUMNS)
        if unknown:
            raise CatalogError(f"{self.path}: unknown catalog columns {sorted(unknown)}")
        values = [json.dumps(v) if isinstance(v, (list, tuple, dict)) else v for v in (row.get(c) for c in _COLUMNS)]
        try:
            with self._lock:
                cur = self._db.execute(
                    f"INSERT INTO brackets ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' * len(_COLUMNS))})", values)
                return int(cur.lastrowid)
        except sqlite3.Error as exc:
            raise CatalogError(f"{self.path}: cannot record the bracket: {exc}") from None

    @staticmethod
    def oldest_query(before: datetime | None = None, limit: int = 64,
                     under: str | Path | None = None) -> tuple[str, list[Any]]:
        """The SQL (and its arguments) of :meth:`oldest_outputs`; it is answered from ``brackets_live``."""
        q = "SELECT id, captured_at, radiance_path, preview_path, frame_paths FROM brackets " \
            "WHERE status = 'written' AND pruned_at IS NULL"
        args: list[Any] = []
        if before is not None:
            q += " AND captured_at < ?"
            args.append(before.astimezone(timezone.utc).isoformat())
        if under is not None:
            # inside the folder: an exact (binary) prefix range; or a relative path (older catalogs)
            prefix = str(under).rstrip("/") + "/"
            q += " AND ((radiance_path >= ? AND radiance_path < ?) OR substr(radiance_path, 1, 1) <> '/')"
            args += [prefix, prefix[:-1] + "0"]  # "0" is the character after "/"
        q += " ORDER BY captured_at, id LIMIT ?"
        args.append(limit)
        return q, args

    def oldest_outputs(self, before: datetime | None = None, limit: int = 64,
                       under: str | Path | None = None) -> list[CatalogRow]:
        """Written, not yet pruned brackets, oldest first (optionally captured before ``before``; with
        ``under`` only those whose radiance file is inside that absolute folder, or is a relative path)."""
        q, args = self.oldest_query(before, limit, under)
        try:
            with self._lock:
                rows = self._db.execute(q, args).fetchall()
        except sqlite3.Error as exc:
            raise CatalogError(f"{self.path}: cannot read the catalog: {exc}") from None
        return [CatalogRow(r[0], r[1], r[2], r[3], json.loads(r[4]) if r[4] else []) for r in rows]

    def known_paths(self) -> set[str]:
        """Every radiance, preview and frame path a row names (the startup sweep's reference: :mod:`.orphans`)."""
        try:
            with self._lock:
                rows = self._db.execute("SELECT radiance_path, preview_path, frame_paths FROM brackets "
                                        "WHERE radiance_path IS NOT NULL OR preview_path IS NOT NULL").fetchall()
        except sqlite3.Error as exc:
            raise CatalogError(f"{self.path}: cannot read the catalog: {exc}") from None
        known: set[str] = set()
        for radiance, preview, frames in rows:
            known.update(p for p in (radiance, preview) if p)
            try:
                known.update(json.loads(frames) if frames else [])
            except ValueError:
                pass
        return known

    def mark_pruned(self, row_id: int) -> None:
        try:
            with self._lock:
                self._db.execute("UPDATE brackets SET pruned_at = ? WHERE id = ?",
                                 (datetime.now(timezone.utc).isoformat(), row_id))
        except sqlite3.Error as exc:
            raise CatalogError(f"{self.path}: cannot mark bracket {row_id} pruned: {exc}") from None

    def counts(self) -> dict[str, int]:
        try:
            with self._lock:
                return {s: n for s, n in self._db.execute("SELECT status, COUNT(*) FROM brackets GROUP BY status")}
        except sqlite3.Error as exc:
            raise CatalogError(f"{self.path}: cannot read the catalog: {exc}") from None

    def saved_brackets(self) -> list[SavedBracket]:
        """Every written bracket whose files retention has not deleted, oldest first, with its saved frame
        paths (empty unless the daemon ran with ``output.save_frames``)."""
        q = ("SELECT id, captured_at, camera, true_s, radiance_path, frame_paths FROM brackets "
             "WHERE status = 'written' AND pruned_at IS NULL ORDER BY captured_at, id")
        try:
            with self._lock:
                rows = self._db.execute(q).fetchall()
        except sqlite3.Error as exc:
            raise CatalogError(f"{self.path}: cannot read the catalog: {exc}") from None
        return [SavedBracket(r[0], r[1], r[2], json.loads(r[3]) if r[3] else [], r[4],
                             json.loads(r[5]) if r[5] else []) for r in rows]

    def close(self) -> None:
        with self._lock:
            self._db.close()
