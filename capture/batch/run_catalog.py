"""The catalog of batch runs: ``reprocess.sqlite`` in the output folder, one row per run and one per
bracket and run, so what each run made, skipped or could not merge (and why) is kept.

Written by the driver only (one connection); SQLite's journal keeps every committed row through a crash.
A rerun reads the latest ``input_hash`` recorded per output (:meth:`RunCatalog.latest_hashes`): for
formats without header attributes (.hdr, .pfm) it is what tells a matching output from a stale one.
"""

from __future__ import annotations

import json
import sqlite3
from datetime import datetime, timezone
from pathlib import Path

from ..errors import UserError

__all__ = ["RunCatalog"]

FILE_NAME = "reprocess.sqlite"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    started_at TEXT NOT NULL,
    finished_at TEXT,
    command TEXT NOT NULL,
    sources TEXT NOT NULL,
    settings TEXT NOT NULL,
    counts TEXT
);
CREATE TABLE IF NOT EXISTS brackets (
    run_id INTEGER NOT NULL REFERENCES runs (id),
    key TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('written', 'skipped', 'failed')),
    reason TEXT,
    input_hash TEXT,
    output TEXT,
    seconds REAL,
    worker TEXT,
    frames TEXT,
    recorded_at TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS brackets_key ON brackets (key, run_id);
"""


def _now() -> str:
    return datetime.now(timezone.utc).isoformat()


class RunCatalog:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self._db = sqlite3.connect(self.path, timeout=10.0, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.executescript(_SCHEMA)
        except sqlite3.Error as exc:
            raise UserError(f"{self.path}: cannot open the run catalog: {exc}") from None
        self.run_id: int | None = None

    def start(self, command: str, sources: list[str], settings: dict) -> int:
        cur = self._db.execute("INSERT INTO runs (started_at, command, sources, settings) VALUES (?, ?, ?, ?)",
                               (_now(), command, json.dumps(sources), json.dumps(settings, sort_keys=True)))
        self.run_id = int(cur.lastrowid)
        return self.run_id

    def record(self, outcome, frames: tuple[str, ...]) -> None:
        self._db.execute(
            "INSERT INTO brackets (run_id, key, status, reason, input_hash, output, seconds, worker, frames, "
            "recorded_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (self.run_id, outcome.key, outcome.status, outcome.reason, outcome.input_hash, outcome.output,
             outcome.seconds, outcome.worker, json.dumps(list(frames)), _now()))

    def finish(self, counts: dict[str, int]) -> None:
        self._db.execute("UPDATE runs SET finished_at = ?, counts = ? WHERE id = ?",
                         (_now(), json.dumps(counts), self.run_id))

    def latest_hashes(self) -> dict[str, str]:
        """``output path → input_hash`` of the latest run that wrote or skipped it."""
        rows = self._db.execute(
            "SELECT output, input_hash FROM brackets WHERE status IN ('written', 'skipped') "
            "AND input_hash IS NOT NULL ORDER BY run_id, rowid").fetchall()
        return {out: h for out, h in rows}

    def rows(self, run_id: int | None = None) -> list[tuple]:
        return self._db.execute("SELECT key, status, reason, input_hash, output FROM brackets WHERE run_id = ? "
                                "ORDER BY rowid", (run_id or self.run_id,)).fetchall()

    def close(self) -> None:
        self._db.close()
