"""Retention over an unattended daemon's catalog: absolute catalog paths (also of older catalogs written
from another working directory or through a symlinked output folder), only the current output folder
touched, missing files marked pruned, and the catalog's partial index of live rows used by its queries.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from datetime import date, datetime, timedelta, timezone
from pathlib import Path

import pytest

from capture.daemon.catalog import Catalog, CatalogError
from capture.daemon.retention import Retention
from daemon_harness import ROOT, Daemon, catalog_rows, patience

pytestmark = pytest.mark.daemon

SMALL = "sim://?width=96&height=64"


# -- 5. retention: absolute paths, only the current output folder -----------------------------------

def _bracket_files(folder: Path, names: list[str], size: int = 1000) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for n in names:
        p = folder / n
        p.write_bytes(b"x" * size)
        out.append(p)
    return out


def _add(cat: Catalog, i: int, radiance: str, preview: str | None = None) -> None:
    cat.add({"captured_at": f"2024-01-01T00:00:{i:02d}+00:00", "camera": "c", "status": "written",
             "radiance_path": radiance, "preview_path": preview})


def test_retention_finds_relative_paths_of_older_catalogs_from_another_cwd(tmp_path, monkeypatch):
    home = tmp_path / "home"
    files = _bracket_files(home / "out" / "2024-01-01", [f"b{i}.exr" for i in range(3)])
    cat = Catalog(home / "out" / "catalog.sqlite")
    for i, f in enumerate(files):
        _add(cat, i, f"out/2024-01-01/{f.name}")  # as an older version stored them (cwd = home)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")  # a systemd unit's working directory
    free = {"bytes": 0}
    r = Retention(home / "out", cat, 0.0, 0.0, 20.0,
                  disk_usage=lambda _p: (10_000, 0, free["bytes"] + 1000 * sum(not f.exists() for f in files)))
    assert not r.enforce().low  # floor 2000 bytes: two brackets really deleted
    assert [f.exists() for f in files] == [False, False, True]
    cat.close()


def test_retention_through_a_symlinked_output_dir_prunes_the_oldest_first(tmp_path):
    """output.dir reached through a symlink: older catalogs stored the configured path, and the daemon keeps
    it as configured (DaemonConfig.resolved: abspath, not resolve), so the old rows still match and are
    pruned first (resolving the link had left them behind and deleted the newest brackets instead)."""
    from capture.daemon.config import DaemonConfig

    real = tmp_path / "disk" / "hdr"
    real.mkdir(parents=True)
    link = tmp_path / "hdr"
    link.symlink_to(real)
    files = _bracket_files(link / "2024-01-01", [f"b{i}.exr" for i in range(3)])
    cat = Catalog(tmp_path / "cat.sqlite")
    for i, f in enumerate(files):
        _add(cat, i, str(f))
    out = DaemonConfig(out_dir=link).resolved().out_dir
    assert out == link  # kept as configured
    r = Retention(out, cat, 0.0, 0.0, 20.0, disk_usage=lambda _p: (10_000, 0, 1000 * sum(not f.exists() for f in files)))
    r.enforce()
    assert [f.exists() for f in files] == [False, False, True]
    cat.close()


def test_retention_leaves_an_earlier_output_dir_alone(tmp_path):
    old = _bracket_files(tmp_path / "oldisk" / "2024-01-01", ["a.exr", "a.jpg"])
    new = _bracket_files(tmp_path / "newdisk" / "2024-01-02", ["b.exr", "b.jpg"])
    cat = Catalog(tmp_path / "cat.sqlite")  # catalog.path shared by both runs
    _add(cat, 0, str(old[0]), str(old[1]))
    _add(cat, 1, str(new[0]), str(new[1]))
    pruned: list[int] = []
    r = Retention(tmp_path / "newdisk", cat, 0.0, 0.0, 50.0, disk_usage=lambda _p: (10_000, 0, 1000),
                  on_prune=pruned.append)
    assert r.enforce().low  # the new disk cannot be helped by deleting the old disk's files
    assert all(p.exists() for p in old) and not any(p.exists() for p in new)
    assert pruned == [1]
    live = {row.radiance_path for row in cat.oldest_outputs()}
    assert live == {str(old[0])}  # the old disk's row is neither deleted nor marked
    cat.close()


def test_retention_marks_missing_files_pruned_without_counting_them(tmp_path):
    day = tmp_path / "out" / "2024-01-01"
    files = _bracket_files(day, ["b0.exr", "b1.exr", "b2.exr"])
    cat = Catalog(tmp_path / "out" / "catalog.sqlite")
    for i, f in enumerate(files):
        _add(cat, i, str(f))
    files[0].unlink()  # deleted by hand
    pruned: list[int] = []
    freed: list[int] = []
    deleted = lambda: sum(not f.exists() for f in files[1:])  # noqa: E731
    r = Retention(tmp_path / "out", cat, 0.0, 0.0, 20.0, disk_usage=lambda _p: (10_000, 0, 1000 + 1000 * deleted()),
                  on_prune=pruned.append, on_freed=freed.append)
    assert not r.enforce().low
    assert [f.exists() for f in files] == [False, False, True]  # the missing one did not stop pruning
    assert pruned == [1] and freed == [1000]
    assert [row.radiance_path for row in cat.oldest_outputs()] == [str(files[2])]
    cat.close()


def test_daemon_catalogs_absolute_paths_for_a_relative_output_dir(tmp_path):
    env = {**os.environ, "HDRCAP_STORE": str(tmp_path / "none.sqlite"), "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "capture.cli", "daemon", "--camera", SMALL, "--frames", "3",
                        "--out", "out", "--brackets", "1", "--listen", ""], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=patience(60))
    assert p.returncode == 0, p.stderr[-2000:]
    (row,) = catalog_rows(tmp_path / "out")
    for key in ("radiance_path", "preview_path"):
        path = Path(row[key])
        assert path.is_absolute() and path.exists() and path.parent.parent == (tmp_path / "out").resolve()


# -- 8. the catalog's partial index ---------------------------------------------------------------------

_OLD_SCHEMA = """
CREATE TABLE brackets (
    id INTEGER PRIMARY KEY AUTOINCREMENT, captured_at TEXT NOT NULL, camera TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('written', 'discarded', 'dropped', 'failed')), reason TEXT,
    nominal_s TEXT, true_s TEXT, curve_id INTEGER, curve_source TEXT, offsets TEXT, confidence TEXT,
    radiance_path TEXT, preview_path TEXT, frame_paths TEXT, lum_min REAL, lum_p01 REAL, lum_p50 REAL,
    lum_p99 REAL, lum_max REAL, clipped_share REAL, consistency_rms REAL, stage_s TEXT, error TEXT, pruned_at TEXT
);
CREATE INDEX brackets_time ON brackets (captured_at);
"""


def test_retention_queries_use_the_live_rows_index_also_in_older_catalogs(tmp_path):
    path = tmp_path / "catalog.sqlite"
    db = sqlite3.connect(path)
    db.executescript(_OLD_SCHEMA)  # a catalog written by an earlier version
    rows = [(f"2025-01-01T00:{i // 60:02d}:{i % 60:02d}+00:00", "c", "written", f"/x/{i}.exr", "[]",
             "2025-02-01T00:00:00+00:00" if i < 2900 else None) for i in range(3000)]
    db.executemany("INSERT INTO brackets (captured_at, camera, status, radiance_path, frame_paths, pruned_at) "
                   "VALUES (?,?,?,?,?,?)", rows)
    db.commit()
    db.close()
    cat = Catalog(path)  # migrated on open
    names = {r[0] for r in cat._db.execute("SELECT name FROM sqlite_master WHERE type = 'index'")}
    assert "brackets_live" in names
    for kw in ({"limit": 1}, {"before": datetime(2025, 1, 2, tzinfo=timezone.utc)}, {"limit": 1, "under": "/x"}):
        q, args = Catalog.oldest_query(**kw)
        plan = " ".join(str(r[-1]) for r in cat._db.execute("EXPLAIN QUERY PLAN " + q, args))
        assert "brackets_live" in plan, (kw, plan)
    assert [r.radiance_path for r in cat.oldest_outputs(limit=2)] == ["/x/2900.exr", "/x/2901.exr"]
    assert cat.oldest_outputs(limit=1, under="/y") == []
    assert len(cat.oldest_outputs(limit=1000, under="/x")) == 100
    cat.close()
    with pytest.raises(CatalogError, match="cannot read the catalog"):  # not a bare sqlite3 error
        cat.oldest_outputs()
