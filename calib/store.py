"""Per-camera calibration store: one SQLite file (stdlib ``sqlite3``, WAL mode).

* **Layout**: ``cameras(make, model, serial)``; ``curves`` (camera, settings
  as canonical JSON, method, params, summary, residual, the 3×256 float64
  inverse and the 3×256 unconstrained mask as little-endian blobs, UTC
  creation time, SHA-256 checksum); ``pins`` (one pinned curve per camera
  and settings).  The schema version is SQLite's ``user_version``; opening
  an older file applies the missing migrations in one transaction
  (:data:`MIGRATIONS`), a newer one is refused.
* **Versioning**: curves are only ever inserted; "current" for a camera and
  settings is the pinned curve if any, else the newest (highest id).
* **Settings** match exactly (same keys and values).  ``settings=None`` in
  :meth:`CalibrationStore.current_curve` means "any settings": among all the
  camera's curves a pinned one wins, else the newest.
* **Checksum**: SHA-256 over the canonical JSON of every field plus the
  blobs; a record that fails it is skipped by ``current_curve``/``list_curves``
  (logged warning naming the file and record) and refused by ``get_curve``.
* **One bad record never hides the others**: text columns are read as bytes
  (``CAST … AS BLOB``) and decoded per record, so invalid UTF-8 (a flipped
  bit), a value of the wrong type (``residual = 'abc'``, a blob stored as
  TEXT) or malformed JSON makes *that* record's :class:`StoreError` —
  skipped with a warning by the listing/"current" reads, refused by
  ``get_curve``/``get_model``/``pin`` — instead of failing the whole query.
* **Concurrency**: WAL lets readers in other processes read while one writer
  writes; writes use ``BEGIN IMMEDIATE`` and a 30 s busy timeout.  Every
  write runs in one transaction (:meth:`CalibrationStore._write`): on any
  error it is rolled back if SQLite has not already done so, and the
  :class:`StoreError` carries SQLite's own message ("database is locked",
  "database or disk is full").
* **Creation is atomic**: a new store is built (schema and WAL mode) in a
  temporary file beside it and hard-linked into place, so a failed creation
  (full disk) leaves no half-made store behind; a file another process
  created meanwhile is used as is.  (A file at schema version 0 with no
  tables, e.g. left by an older hdrcap, is reported by a read-only open as
  not initialised; a writable open initialises it.)
* **Read-only stores in read-only folders**: a WAL database needs its
  ``-shm`` index file, which a reader cannot create in a folder it may not
  write to ("attempt to write a readonly database").  A read-only open then
  retries with SQLite's ``immutable=1``, which reads the main file without
  locks or WAL index.  That is only correct while no writer is active.  The
  retry happens only when there is no ``-shm`` file (while any connection has
  the store open, its ``-shm`` exists and the plain read-only open works,
  seeing the writer's changes), and it is refused when a non-empty ``-wal``
  file (changes not yet in the main file) lies beside the store.
* **Files**: :mod:`calib.curve_file` — :func:`~calib.curve_file.export_curve` writes JSON
  (:data:`~calib.curve_file.JSON_FORMAT`), CSV ``code,r,g,b`` or ``.npy`` (3×256 float64 RGB,
  the :mod:`calib.curve` layout); :func:`~calib.curve_file.read_curve_file` reads JSON, CSV and
  ``.npy`` (3×256 RGB or OpenCV's 256×1×3 BGR).  Every failure to read a
  curve file is a ``ValueError`` naming the file and field; every failure to
  write one a :class:`StoreError` naming the file.
* **Models** (schema v3): ``models`` holds the other per-camera calibrations,
  one row per version, ``kind`` ``vignetting`` (:class:`calib.vignetting.VignettingModel`),
  ``absolute`` (:class:`calib.absolute.AbsoluteScale`) or ``noise``
  (``{"gain", "read"}`` of ``merge_cl.noise.NoiseModel``): camera, settings,
  parameters as canonical JSON, an optional blob (the vignetting grid), UTC
  time and a SHA-256 checksum over all of them.  Methods
  ``add_vignetting/current_vignetting``, ``add_absolute_scale/current_absolute_scale``,
  ``add_noise_model/current_noise_model`` return/take :class:`StoredModel`;
  "current" is the newest valid record for the camera and exact settings
  (``settings=None``: any settings); no pins; a record failing its checksum
  is skipped with a warning by ``current_*`` and refused by :meth:`CalibrationStore.get_model`.
* **Camera identity strings** (:meth:`CameraKey.parse`): ``MAKE/MODEL/SERIAL``
  (exactly two slashes), or a free name, stored as ``CameraKey(name, "", "")``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import sqlite3
from collections.abc import Iterator, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from .curve import N_CHANNELS, N_CODES, ResponseCurve
from .store_records import (
    MODEL_KINDS,
    CameraKey,
    StoreDamaged,
    StoreError,
    StoredCurve,
    StoredModel,
    default_store_path,
    _blob,
    _checksum,
    _database_error,
    _dumps,
    _json_object,
    _json_settings,
    _model_checksum,
    _number_or_null,
    _settings_json,
    _text,
)

__all__ = [
    "CameraKey",
    "CalibrationStore",
    "MIGRATIONS",
    "SCHEMA_VERSION",
    "StoreDamaged",
    "StoreError",
    "StoredCurve",
    "StoredModel",
    "default_store_path",
]

log = logging.getLogger("hdrcap.calib.store")


#: Migration k (0-based) brings the schema from version k to k + 1.
MIGRATIONS: list[str] = [
    """
    CREATE TABLE cameras (
        id INTEGER PRIMARY KEY,
        make TEXT NOT NULL, model TEXT NOT NULL, serial TEXT NOT NULL,
        UNIQUE (make, model, serial));
    CREATE TABLE curves (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        camera_id INTEGER NOT NULL REFERENCES cameras(id),
        settings TEXT NOT NULL,
        method TEXT NOT NULL,
        params TEXT NOT NULL,
        summary TEXT NOT NULL,
        residual REAL,
        inverse BLOB NOT NULL,
        unconstrained BLOB NOT NULL,
        created_at TEXT NOT NULL,
        checksum TEXT NOT NULL);
    CREATE INDEX curves_by_camera ON curves (camera_id, settings, id);
    """,
    """
    CREATE TABLE pins (
        camera_id INTEGER NOT NULL REFERENCES cameras(id),
        settings TEXT NOT NULL,
        curve_id INTEGER NOT NULL REFERENCES curves(id),
        PRIMARY KEY (camera_id, settings));
    """,
    """
    CREATE TABLE models (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        camera_id INTEGER NOT NULL REFERENCES cameras(id),
        kind TEXT NOT NULL,
        settings TEXT NOT NULL,
        params TEXT NOT NULL,
        data BLOB NOT NULL,
        created_at TEXT NOT NULL,
        checksum TEXT NOT NULL);
    CREATE INDEX models_by_camera ON models (camera_id, kind, settings, id);
    """,
]
SCHEMA_VERSION = len(MIGRATIONS)


class CalibrationStore:
    """The calibration store (a context manager).  See the module docstring."""

    def __init__(self, path: str | os.PathLike[str] | None = None, readonly: bool = False,
                 allow_damaged: bool = False) -> None:
        """Open (or create) the store; :class:`StoreDamaged` when it fails ``PRAGMA quick_check``, unless
        ``allow_damaged`` (read-only opens only): then :attr:`damage` says what is wrong and reads return what
        is still readable."""
        self.path = Path(path) if path is not None else default_store_path()
        self.readonly = bool(readonly)
        self._db: sqlite3.Connection | None = None
        self.damage: str | None = None
        try:
            if readonly:
                if not self.path.is_file():
                    raise StoreError(f"{self.path}: calibration store does not exist")
                self._db = self._connect_readonly()
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                if not self.path.exists():
                    self._create()
                self._db = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
                self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._migrate()
            self.damage = self._quick_check()
            if self.damage is not None and not (allow_damaged and readonly):
                raise StoreDamaged(f"{self.path}: calibration store is damaged (SQLite quick_check: {self.damage}); "
                                   "nothing is written into it: restore it from a backup")
        except sqlite3.DatabaseError as exc:
            self._abandon()
            err = _database_error(self.path, "open it", exc)
            if isinstance(err, StoreDamaged):
                raise err from None
            raise StoreError(f"{self.path}: not a usable calibration store ({exc})") from None
        except OSError as exc:
            self._abandon()
            raise StoreError(f"{self.path}: cannot open calibration store ({exc})") from None
        except BaseException:
            self._abandon()
            raise

    def _quick_check(self) -> str | None:
        """None when ``PRAGMA quick_check`` passes, else its first complaint (and how many there are)."""
        rows = [str(r[0]) for r in self._db.execute("PRAGMA quick_check(20)").fetchall()]
        if rows == ["ok"]:
            return None
        lines = [ln for r in rows for ln in r.splitlines() if ln.strip() and not ln.startswith("***")]
        return (lines or rows)[0] + (f" (and {len(lines) - 1} more)" if len(lines) > 1 else "")

    def dangling(self) -> list[str]:
        """Records that name a row which is missing (a curve whose camera row is gone, a pin of a missing
        curve): ``PRAGMA foreign_key_check``, one line each. They are never used; callers report them."""
        try:
            rows = self._db.execute("PRAGMA foreign_key_check").fetchall()
        except sqlite3.DatabaseError as exc:
            raise _database_error(self.path, "check its references", exc) from None
        return [f"{table} record {rowid} names a missing {parent} row" for table, rowid, parent, _ in rows]

    def _abandon(self) -> None:
        """Close a connection a failed ``__init__`` leaves behind."""
        if self._db is not None:
            self._db.close()
            self._db = None

    def _create(self) -> None:
        """Build a new store in a temporary file beside ``path`` and link it into place (atomic creation).

        The schema is written in rollback-journal mode (committed straight into the main file), then the
        file is switched to WAL and closed, so the linked file is complete on its own.  ``os.link`` fails
        if ``path`` appeared meanwhile (another process created it: that one is used); a filesystem
        without hard links gets a rename, only if ``path`` is still absent.  On any failure the temporary
        files are removed and nothing is left at ``path``.
        """
        tmp = self.path.parent / f".{self.path.name}.{secrets.token_hex(6)}.new"
        os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        try:
            self._db = sqlite3.connect(str(tmp), timeout=30.0, isolation_level=None)
            self._migrate()
            mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise sqlite3.OperationalError(f"cannot switch the new store to WAL mode (got {mode!r})")
            self._abandon()
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                pass
            except OSError:
                if not self.path.exists():
                    os.replace(tmp, self.path)
        finally:
            self._abandon()
            for suffix in ("", "-wal", "-shm", "-journal"):
                Path(f"{tmp}{suffix}").unlink(missing_ok=True)

    #: SQLite's messages when a read-only connection cannot create the ``-shm`` index of a WAL database.
    _NO_SHM = ("attempt to write a readonly database", "unable to open database file")

    def _connect_readonly(self) -> sqlite3.Connection:
        """``mode=ro``; in a folder the reader may not write to, ``mode=ro&immutable=1`` (module docstring)."""
        uri = self.path.resolve().as_uri()
        db = sqlite3.connect(f"{uri}?mode=ro", uri=True, timeout=30.0)
        try:
            db.execute("PRAGMA user_version").fetchone()  # the first read opens (creates) the WAL index
            return db
        except sqlite3.OperationalError as exc:
            db.close()
            if not any(m in str(exc) for m in self._NO_SHM):
                raise
            reason = str(exc)
        wal = Path(f"{self.path}-wal")
        try:
            pending = wal.stat().st_size > 0
        except FileNotFoundError:
            pending = False
        if pending:
            raise StoreError(
                f"{self.path}: cannot read it in a read-only folder ({reason}) while its write-ahead log "
                f"{wal.name} holds changes not yet in the main file; open it once where the folder is writable"
            )
        log.debug("%s: folder not writable (%s); reading it as immutable", self.path, reason)
        db = sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True, timeout=30.0)
        try:
            db.execute("PRAGMA user_version").fetchone()
        except BaseException:
            db.close()
            raise
        return db

    @contextlib.contextmanager
    def _write(self, what: str) -> Iterator[None]:
        """One write transaction: ``BEGIN IMMEDIATE`` … ``COMMIT``, used by every write.

        ``BEGIN IMMEDIATE`` takes the write lock up front, so a concurrent writer waits (busy timeout)
        instead of failing midway.  On any exception (a ``StoreError`` or ``KeyboardInterrupt`` included)
        the transaction is rolled back if it is still open — SQLite itself has already rolled back after
        e.g. a full disk, and a failed ``BEGIN`` opened none — so a ``ROLLBACK`` error never hides the
        original one.  A ``sqlite3.DatabaseError`` becomes ``StoreError("PATH: cannot WHAT (MESSAGE)")``
        with SQLite's original message; anything else is re-raised as it is.
        """
        try:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    with contextlib.suppress(sqlite3.Error):
                        self._db.execute("ROLLBACK")
                raise
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot {what} ({exc})") from None

    # -- schema -----------------------------------------------------------
    def _migrate(self) -> None:
        version = int(self._db.execute("PRAGMA user_version").fetchone()[0])
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: schema version {version} is newer than this hdrcap's {SCHEMA_VERSION}; upgrade hdrcap"
            )
        if version == SCHEMA_VERSION:
            return
        if self.readonly:
            if version == 0 and self._db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0] == 0:
                raise StoreError(f"{self.path}: calibration store is not initialised (an empty database, e.g. "
                                 "left by a failed creation); open it writable once")
            raise StoreError(f"{self.path}: schema version {version} needs migrating; open it writable once")
        with self._write(f"migrate the schema to version {SCHEMA_VERSION}"):
            version = int(self._db.execute("PRAGMA user_version").fetchone()[0])
            for k in range(version, SCHEMA_VERSION):
                for stmt in MIGRATIONS[k].split(";"):
                    if stmt.strip():
                        self._db.execute(stmt)
            self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    @property
    def schema_version(self) -> int:
        return int(self._db.execute("PRAGMA user_version").fetchone()[0])

    # -- writing ----------------------------------------------------------
    def _writable(self) -> None:
        if self.readonly:
            raise StoreError(f"{self.path}: store opened read-only")

    def add_curve(self, camera: CameraKey, curve: ResponseCurve, settings: Mapping[str, str] | None = None) -> int:
        """Insert a new curve version for ``camera`` + ``settings``; returns its id."""
        self._writable()
        st = _settings_json(settings)
        inv = np.ascontiguousarray(curve.inverse, dtype="<f8").tobytes()
        unc = np.ascontiguousarray(curve.unconstrained, dtype=np.uint8).tobytes()
        params, summary = _dumps(curve.params), _dumps(curve.summary)
        residual = None if not np.isfinite(curve.residual) else float(curve.residual)
        created = datetime.now(timezone.utc).isoformat(timespec="microseconds")
        chk = _checksum(camera, st, curve.method, params, summary, residual, inv, unc, created)
        return self._insert(
            camera, f"a curve for {camera}",
            "INSERT INTO curves (camera_id, settings, method, params, summary, residual, inverse, "
            "unconstrained, created_at, checksum) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (st, curve.method, params, summary, residual, inv, unc, created, chk))

    def _insert(self, camera: CameraKey, what: str, sql: str, values: tuple) -> int:
        """One record for ``camera`` (its row created if new) in one write transaction; returns its id.

        ``sql`` takes the camera's row id first, then ``values`` (transaction: :meth:`_write`).
        """
        with self._write(f"add {what}"):
            self._db.execute("INSERT OR IGNORE INTO cameras (make, model, serial) VALUES (?, ?, ?)",
                             (camera.make, camera.model, camera.serial))
            cam_id = self._db.execute("SELECT id FROM cameras WHERE make=? AND model=? AND serial=?",
                                      (camera.make, camera.model, camera.serial)).fetchone()[0]
            cur = self._db.execute(sql, (cam_id, *values))
        return int(cur.lastrowid)

    def pin(self, curve_id: int) -> None:
        """Make ``curve_id`` current for its camera + settings until another is pinned."""
        self._writable()
        self.get_curve(int(curve_id))  # refuses a missing or corrupt record
        with self._write(f"pin curve {curve_id}"):
            # camera and settings copied inside SQLite: the pin's key is byte-identical to the curve's
            self._db.execute("INSERT OR REPLACE INTO pins (camera_id, settings, curve_id) "
                             "SELECT camera_id, settings, id FROM curves WHERE id=?", (int(curve_id),))

    # -- reading ----------------------------------------------------------
    # Text and blob columns come as bytes (decoded per record in _decode: one corrupt record cannot fail
    # the query), the residual as stored unless it is text or a blob.
    _SELECT = (
        "SELECT c.id, CAST(m.make AS BLOB), CAST(m.model AS BLOB), CAST(m.serial AS BLOB), "
        "CAST(c.settings AS BLOB), CAST(c.method AS BLOB), CAST(c.params AS BLOB), CAST(c.summary AS BLOB), "
        "CASE WHEN typeof(c.residual) IN ('real', 'integer', 'null') THEN c.residual "
        "ELSE CAST(c.residual AS BLOB) END, "
        "CAST(c.inverse AS BLOB), CAST(c.unconstrained AS BLOB), CAST(c.created_at AS BLOB), "
        "CAST(c.checksum AS BLOB), "
        "EXISTS (SELECT 1 FROM pins p WHERE p.curve_id = c.id) "
        "FROM curves c JOIN cameras m ON m.id = c.camera_id"
    )

    def _decode(self, row: tuple) -> StoredCurve:
        """A curve row as :class:`StoredCurve`; any defect of the record is its :class:`StoreError`."""
        cid, pinned = row[0], row[13]
        try:
            make, model, serial, st, method, params, summary = (
                _text(v, f) for v, f in zip(row[1:8], ("make", "model", "serial", "settings", "method", "params",
                                                       "summary")))
            residual = _number_or_null(row[8], "residual")
            inv, unc = _blob(row[9], "inverse"), _blob(row[10], "unconstrained")
            created, chk = _text(row[11], "created_at"), _text(row[12], "checksum")
        except ValueError as exc:
            raise StoreError(f"{self.path}: curve record {cid} is unreadable ({exc}); not used") from None
        cam = CameraKey(make, model, serial)
        if _checksum(cam, st, method, params, summary, residual, inv, unc, created) != chk:
            raise StoreError(f"{self.path}: curve record {cid} ({cam}) fails its checksum; not used")
        try:
            inverse = np.frombuffer(inv, dtype="<f8").reshape(N_CHANNELS, N_CODES)
            mask = np.frombuffer(unc, dtype=np.uint8).reshape(N_CHANNELS, N_CODES).astype(bool)
            curve = ResponseCurve(inverse=inverse, method=method,
                                  residual=float("nan") if residual is None else float(residual),
                                  unconstrained=mask, summary=_json_object(summary, "summary"),
                                  params=_json_object(params, "params"))
            return StoredCurve(id=int(cid), camera=cam, settings=_json_settings(st), curve=curve,
                               created_at=datetime.fromisoformat(created), pinned=bool(pinned))
        except (TypeError, ValueError) as exc:
            raise StoreError(f"{self.path}: curve record {cid} ({cam}) is invalid: {exc}") from None

    def _decode_or_warn(self, row: tuple) -> StoredCurve | None:
        try:
            return self._decode(row)
        except StoreError as exc:
            log.warning("%s", exc)
            return None

    def get_curve(self, curve_id: int) -> StoredCurve:
        """The record ``curve_id``; :class:`StoreError` if missing or corrupt."""
        try:
            row = self._db.execute(self._SELECT + " WHERE c.id=?", (int(curve_id),)).fetchone()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot read curve {curve_id} ({exc})") from None
        if row is None:
            raise StoreError(f"{self.path}: no curve with id {curve_id}")
        return self._decode(row)

    def list_curves(self, camera: CameraKey | None = None) -> list[StoredCurve]:
        """All valid records (oldest first), of one camera or of all; corrupt ones are logged and skipped."""
        q, args = self._SELECT, ()
        if camera is not None:
            q += " WHERE m.make=? AND m.model=? AND m.serial=?"
            args = (camera.make, camera.model, camera.serial)
        try:
            rows = self._db.execute(q + " ORDER BY c.id", args).fetchall()
        except sqlite3.DatabaseError as exc:
            raise _database_error(self.path, "list curves", exc) from None
        if camera is None:
            for text in self.dangling():
                log.warning("%s: %s; not used", self.path, text)
        return [s for s in (self._decode_or_warn(r) for r in rows) if s is not None]

    def current_curve(self, camera: CameraKey, settings: Mapping[str, str] | None = None) -> StoredCurve | None:
        """Pinned curve else the newest for ``camera`` (+ exact ``settings``; None: any); corrupt ones skipped."""
        cands = self.list_curves(camera)
        if settings is not None:
            want = json.loads(_settings_json(settings))
            cands = [s for s in cands if s.settings == want]
        if not cands:
            return None
        pinned = [s for s in cands if s.pinned]
        return max(pinned or cands, key=lambda s: s.id)

    # -- models (schema v3): vignetting, absolute scale, noise ----------------
    def _add_model(self, kind: str, camera: CameraKey, params: Mapping[str, Any], data: bytes,
                   settings: Mapping[str, str] | None) -> int:
        self._writable()
        st, pj = _settings_json(settings), _dumps(dict(params))
        created = datetime.now(timezone.utc).isoformat(timespec="microseconds")
        chk = _model_checksum(kind, camera, st, pj, data, created)
        return self._insert(
            camera, f"a {kind} record for {camera}",
            "INSERT INTO models (camera_id, kind, settings, params, data, created_at, checksum) "
            "VALUES (?, ?, ?, ?, ?, ?, ?)", (kind, st, pj, data, created, chk))

    _SELECT_MODEL = ("SELECT o.id, CAST(m.make AS BLOB), CAST(m.model AS BLOB), CAST(m.serial AS BLOB), "
                     "CAST(o.kind AS BLOB), CAST(o.settings AS BLOB), CAST(o.params AS BLOB), CAST(o.data AS BLOB), "
                     "CAST(o.created_at AS BLOB), CAST(o.checksum AS BLOB) "
                     "FROM models o JOIN cameras m ON m.id = o.camera_id")

    def _decode_model(self, row: tuple) -> StoredModel:
        """A model row as :class:`StoredModel`; any defect of the record is its :class:`StoreError`."""
        mid = row[0]
        try:
            make, model, serial, kind, st, params = (
                _text(v, f) for v, f in zip(row[1:7], ("make", "model", "serial", "kind", "settings", "params")))
            data, created, chk = _blob(row[7], "data"), _text(row[8], "created_at"), _text(row[9], "checksum")
        except ValueError as exc:
            raise StoreError(f"{self.path}: model record {mid} is unreadable ({exc}); not used") from None
        cam = CameraKey(make, model, serial)
        if _model_checksum(kind, cam, st, params, data, created) != chk:
            raise StoreError(f"{self.path}: {kind} record {mid} ({cam}) fails its checksum; not used")
        try:
            p = _json_object(params, "params")
            if kind == "vignetting":
                from .vignetting import VignettingModel

                value: Any = VignettingModel.from_record(p, bytes(data))
            elif kind == "absolute":
                from .absolute import AbsoluteScale

                value = AbsoluteScale.from_dict(p)
            elif kind == "noise":
                value = {"gain": float(p["gain"]), "read": float(p["read"])}
            else:
                raise ValueError(f"unknown kind {kind!r}")
            return StoredModel(id=int(mid), camera=cam, kind=kind, settings=_json_settings(st), value=value,
                               created_at=datetime.fromisoformat(created))
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            raise StoreError(f"{self.path}: {kind} record {mid} ({cam}) is invalid: {exc}") from None

    def get_model(self, model_id: int) -> StoredModel:
        """The model record ``model_id`` (any kind); :class:`StoreError` if missing or corrupt."""
        try:
            row = self._db.execute(self._SELECT_MODEL + " WHERE o.id=?", (int(model_id),)).fetchone()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot read model record {model_id} ({exc})") from None
        if row is None:
            raise StoreError(f"{self.path}: no model record with id {model_id}")
        return self._decode_model(row)

    def list_models(self, kind: str, camera: CameraKey | None = None) -> list[StoredModel]:
        """Valid records of ``kind`` (oldest first), of one camera or of all; corrupt ones logged and skipped."""
        if kind not in MODEL_KINDS:
            raise ValueError(f"model kind {kind!r}: use one of {', '.join(MODEL_KINDS)}")
        q, args = self._SELECT_MODEL + " WHERE o.kind=?", (kind,)
        if camera is not None:
            q += " AND m.make=? AND m.model=? AND m.serial=?"
            args += (camera.make, camera.model, camera.serial)
        try:
            rows = self._db.execute(q + " ORDER BY o.id", args).fetchall()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot list {kind} records ({exc})") from None
        out = []
        for r in rows:
            try:
                out.append(self._decode_model(r))
            except StoreError as exc:
                log.warning("%s", exc)
        return out

    def _current_model(self, kind: str, camera: CameraKey, settings: Mapping[str, str] | None) -> StoredModel | None:
        cands = self.list_models(kind, camera)
        if settings is not None:
            want = json.loads(_settings_json(settings))
            cands = [s for s in cands if s.settings == want]
        return max(cands, key=lambda s: s.id) if cands else None

    def add_vignetting(self, camera: CameraKey, model: Any, settings: Mapping[str, str] | None = None) -> int:
        """Store a :class:`calib.vignetting.VignettingModel` (settings e.g. lens, aperture); returns its id."""
        params, data = model.to_record()
        return self._add_model("vignetting", camera, params, data, settings)

    def current_vignetting(self, camera: CameraKey, settings: Mapping[str, str] | None = None) -> StoredModel | None:
        """Newest valid vignetting model for ``camera`` (+ exact ``settings``; None: any)."""
        return self._current_model("vignetting", camera, settings)

    def add_absolute_scale(self, camera: CameraKey, scale: Any, settings: Mapping[str, str] | None = None) -> int:
        """Store a :class:`calib.absolute.AbsoluteScale`; returns its id."""
        return self._add_model("absolute", camera, scale.as_dict(), b"", settings)

    def current_absolute_scale(self, camera: CameraKey,
                               settings: Mapping[str, str] | None = None) -> StoredModel | None:
        """Newest valid absolute scale for ``camera`` (+ exact ``settings``; None: any)."""
        return self._current_model("absolute", camera, settings)

    def add_noise_model(self, camera: CameraKey, model: Any, settings: Mapping[str, str] | None = None) -> int:
        """Store a sensor noise model (``merge_cl.noise.NoiseModel`` or a {"gain", "read"} mapping); returns its id."""
        d = model.as_dict() if hasattr(model, "as_dict") else dict(model)
        try:
            vals = {"gain": float(d["gain"]), "read": float(d["read"])}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"noise model: needs numeric 'gain' and 'read' ({exc})") from None
        for k, v in vals.items():
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"noise model: {k} must be finite and >= 0, got {v!r}")
        return self._add_model("noise", camera, vals, b"", settings)

    def current_noise_model(self, camera: CameraKey, settings: Mapping[str, str] | None = None) -> StoredModel | None:
        """Newest valid noise model (``value`` = {"gain", "read"}; ``NoiseModel(**value)``) for ``camera``."""
        return self._current_model("noise", camera, settings)

    def close(self) -> None:
        if self._db is not None:
            self._db.close()

    def __enter__(self) -> "CalibrationStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
