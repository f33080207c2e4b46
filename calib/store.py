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
* **Files**: :func:`export_curve` writes JSON (this store's own format,
  :data:`JSON_FORMAT`), CSV ``code,r,g,b`` or ``.npy`` (3×256 float64 RGB,
  the :mod:`calib.curve` layout); :func:`read_curve_file` reads JSON, CSV and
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
import hashlib
import json
import logging
import os
import secrets
import sqlite3
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from .curve import (
    N_CHANNELS,
    N_CODES,
    ResponseCurve,
    atomic_write_bytes,
    curve_csv_text,
    curve_npy_bytes,
    load_curve,
    normalise_inverse,
    validate_inverse_response,
)

__all__ = [
    "CameraKey",
    "CalibrationStore",
    "JSON_FORMAT",
    "MIGRATIONS",
    "SCHEMA_VERSION",
    "StoreDamaged",
    "StoreError",
    "StoredCurve",
    "StoredModel",
    "default_store_path",
    "export_curve",
    "read_curve_file",
]

log = logging.getLogger("hdrcap.calib.store")

JSON_FORMAT = "hdrcap-response-curve"
JSON_VERSION = 1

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


class StoreError(Exception):
    """A store problem; the one-line message names the store file and record."""


class StoreDamaged(StoreError):
    """The store file itself is damaged: it fails SQLite's ``PRAGMA quick_check`` or a read finds a malformed
    page (``SQLITE_CORRUPT``, https://www.sqlite.org/rescode.html#corrupt). Not a missing record: nothing is
    written into such a file, and what it still holds may be incomplete."""


#: SQLite's primary result codes of a damaged file: SQLITE_CORRUPT, SQLITE_NOTADB.
_DAMAGE_CODES = (11, 26)


def _database_error(path: Path, what: str, exc: sqlite3.DatabaseError) -> StoreError:
    """SQLite's error while ``what``: :class:`StoreDamaged` for a damaged file, else :class:`StoreError`."""
    code = (getattr(exc, "sqlite_errorcode", 0) or 0) & 0xFF
    if code in _DAMAGE_CODES or "malformed" in str(exc):
        return StoreDamaged(f"{path}: calibration store is damaged ({exc}) while trying to {what}; "
                            "restore it from a backup")
    return StoreError(f"{path}: cannot {what} ({exc})")


@dataclass(frozen=True)
class CameraKey:
    """Camera identity: make, model, serial (calib's own type; capture maps its identity onto it)."""

    make: str
    model: str
    serial: str

    @classmethod
    def parse(cls, text: str) -> "CameraKey":
        """``"MAKE/MODEL/SERIAL"`` or a free name (``CameraKey(name, "", "")``)."""
        t = text.strip()
        if not t:
            raise ValueError("camera id must not be empty (use MAKE/MODEL/SERIAL or a name)")
        parts = t.split("/")
        if len(parts) == 3:
            return cls(*(p.strip() for p in parts))
        if "/" in t:
            raise ValueError(f"camera id {text!r}: use MAKE/MODEL/SERIAL (two slashes) or a name without '/'")
        return cls(t, "", "")

    def __str__(self) -> str:
        if not self.model and not self.serial:
            return self.make
        return f"{self.make}/{self.model}/{self.serial}"


@dataclass(frozen=True)
class StoredCurve:
    id: int
    camera: CameraKey
    settings: dict[str, str]
    curve: ResponseCurve
    created_at: datetime
    pinned: bool


def default_store_path() -> Path:
    """``$HDRCAP_STORE``, else ``$XDG_DATA_HOME/hdrcap/calibration.sqlite`` (default ``~/.local/share``)."""
    env = os.environ.get("HDRCAP_STORE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "hdrcap" / "calibration.sqlite"


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def _dumps(o: Any) -> str:
    return json.dumps(o, sort_keys=True, separators=(",", ":"), default=_jsonable)


def _settings_json(settings: Mapping[str, str] | None) -> str:
    s = {} if settings is None else dict(settings)
    for k, v in s.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise ValueError(f"settings must map str to str, got {k!r}: {v!r}")
    return _dumps(s)


def _checksum(cam: CameraKey, settings: str, method: str, params: str, summary: str, residual: float | None,
              inverse: bytes, unconstrained: bytes, created_at: str) -> str:
    h = hashlib.sha256()
    head = _dumps([cam.make, cam.model, cam.serial, settings, method, params, summary,
                   None if residual is None else repr(float(residual)), created_at])
    h.update(head.encode())
    h.update(inverse)
    h.update(unconstrained)
    return h.hexdigest()


def _text(value: Any, field: str) -> str:
    """A text column read as bytes (``CAST … AS BLOB``), decoded here so a bad record fails alone."""
    if not isinstance(value, bytes):
        raise ValueError(f"field {field!r} is not text (got {type(value).__name__})")
    try:
        return value.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"field {field!r} is not valid UTF-8 ({exc.reason} at byte {exc.start})") from None


def _blob(value: Any, field: str) -> bytes:
    if not isinstance(value, bytes):
        raise ValueError(f"field {field!r} is not a blob (got {type(value).__name__})")
    return value


def _number_or_null(value: Any, field: str) -> float | None:
    """A REAL column: a number or NULL (text or a blob there — read as bytes — is a corrupt record)."""
    if value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
        return value
    shown = bytes(value)[:40] if isinstance(value, bytes) else value
    raise ValueError(f"field {field!r} is not a number ({shown!r})")


def _json_object(text: str, field: str) -> dict[str, Any]:
    """``text`` parsed as a JSON object; ValueError naming ``field`` otherwise."""
    value = json.loads(text)
    if not isinstance(value, dict):
        raise ValueError(f"field {field!r} is not a JSON object (got {type(value).__name__})")
    return value


def _json_settings(text: str) -> dict[str, str]:
    value = _json_object(text, "settings")
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in value.items()):
        raise ValueError("field 'settings' must map text to text")
    return value


MODEL_KINDS = ("vignetting", "absolute", "noise")


@dataclass(frozen=True)
class StoredModel:
    """A stored non-curve calibration; ``value`` is a VignettingModel, AbsoluteScale or {"gain", "read"}."""

    id: int
    camera: CameraKey
    kind: str
    settings: dict[str, str]
    value: Any
    created_at: datetime


def _model_checksum(kind: str, cam: CameraKey, settings: str, params: str, data: bytes, created_at: str) -> str:
    h = hashlib.sha256()
    h.update(_dumps([kind, cam.make, cam.model, cam.serial, settings, params, created_at]).encode())
    h.update(data)
    return h.hexdigest()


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


# -- files -------------------------------------------------------------------


EXPORT_FORMATS = ("json", "csv", "npy")


def export_curve(stored: StoredCurve, path: str | os.PathLike[str], fmt: str | None = None) -> Path:
    """Write a stored curve as JSON (``fmt="json"``, everything), CSV or ``.npy`` (the curve only), atomically.

    ``fmt=None`` picks from the extension: ``.csv`` → CSV, ``.npy`` → ``(3, 256)`` float64 RGB (the
    :mod:`calib.curve` layout, what :func:`read_curve_file` reads back bit-exactly), else JSON.  A
    failure to write (missing or unwritable folder, ``path`` a directory, full disk) is a
    :class:`StoreError` naming ``path``; the temporary file is removed and ``path`` left as it was.
    """
    p = Path(path)
    fmt = fmt or {".csv": "csv", ".npy": "npy"}.get(p.suffix.lower(), "json")
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (use {', '.join(EXPORT_FORMATS)})")
    if fmt == "npy" and p.suffix.lower() != ".npy":
        raise ValueError(f"{p}: a .npy export needs a file name ending in .npy (numpy reads it by that name)")
    if fmt != "npy" and p.suffix.lower() == ".npy":
        raise ValueError(f"{p}: a .npy file must hold the curve as a numpy array, not {fmt.upper()}; "
                         "use another extension or format npy")
    if not p.parent.is_dir():
        raise StoreError(f"{p}: folder {p.parent} does not exist")
    if p.is_dir():
        raise StoreError(f"{p}: is a directory; give a file name")
    if fmt == "csv":
        data = curve_csv_text(stored.curve).encode("utf-8")
    elif fmt == "npy":
        data = curve_npy_bytes(stored.curve)
    else:
        data = (json.dumps(_json_doc(stored), indent=1, default=_jsonable) + "\n").encode("utf-8")
    try:
        atomic_write_bytes(p, data)
    except OSError as exc:
        raise StoreError(f"{p}: cannot write the curve file ({exc.strerror or exc})") from None
    return p


def _json_doc(stored: StoredCurve) -> dict[str, Any]:
    """The :data:`JSON_FORMAT` document of a stored curve."""
    c = stored.curve
    return {
        "format": JSON_FORMAT,
        "version": JSON_VERSION,
        "id": stored.id,
        "camera": {"make": stored.camera.make, "model": stored.camera.model, "serial": stored.camera.serial},
        "settings": stored.settings,
        "created_at": stored.created_at.isoformat(),
        "method": c.method,
        "residual": None if not np.isfinite(c.residual) else c.residual,
        "params": c.params,
        "summary": c.summary,
        "inverse": {"r": c.inverse[0].tolist(), "g": c.inverse[1].tolist(), "b": c.inverse[2].tolist()},
        "unconstrained": {"r": c.unconstrained[0].tolist(), "g": c.unconstrained[1].tolist(),
                          "b": c.unconstrained[2].tolist()},
    }


def _field(doc: Mapping[str, Any], name: str, kind: type | tuple[type, ...], what: str, where: str = "") -> Any:
    """``doc[name]`` checked with ``isinstance(…, kind)``; ValueError("missing or malformed field …") otherwise."""
    label = f"{where}.{name}" if where else name
    if name not in doc:
        raise ValueError(f"missing or malformed field {label!r}: missing")
    value = doc[name]
    if not _is(value, kind):
        raise ValueError(f"missing or malformed field {label!r}: expected {what}, got {_type_name(value)}")
    return value


def _is(value: Any, kind: type | tuple[type, ...]) -> bool:
    """``isinstance``, except that a JSON ``true``/``false`` is no number (``bool`` subclasses ``int``)."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return bool in kinds if isinstance(value, bool) else isinstance(value, kinds)


def _type_name(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null",
            int: "a number", float: "a number"}.get(type(value), type(value).__name__)


def _channels(doc: Mapping[str, Any], name: str, item: type | tuple[type, ...], what: str) -> list[list[Any]]:
    """``doc[name]`` = ``{"r": [256 × item], "g": …, "b": …}``, each element checked with ``isinstance``."""
    obj = _field(doc, name, dict, "an object with lists r, g, b")
    rows = []
    for k in "rgb":
        row = _field(obj, k, list, f"a list of 256 {what}", name)
        if len(row) != N_CODES:
            raise ValueError(f"missing or malformed field '{name}.{k}': expected 256 {what}, got {len(row)}")
        bad = next((i for i, v in enumerate(row) if not _is(v, item)), None)
        if bad is not None:
            raise ValueError(f"missing or malformed field '{name}.{k}': element {bad} is {_type_name(row[bad])}, "
                             f"expected {what}")
        rows.append(row)
    return rows


def _parse_curve_doc(doc: Mapping[str, Any]) -> tuple[Any, ...]:
    """The fields of a :data:`JSON_FORMAT` document, type-checked; ValueError naming the field."""
    inv = np.array(_channels(doc, "inverse", (int, float), "numbers"), dtype=np.float64)
    unc = np.array(_channels(doc, "unconstrained", bool, "booleans (true/false)"), dtype=bool)
    camera = _field(doc, "camera", dict, "an object with make, model, serial")
    cam = CameraKey(*(_field(camera, k, str, "a string", "camera") for k in ("make", "model", "serial")))
    settings = _field(doc, "settings", dict, "an object mapping names to strings")
    for k, v in settings.items():
        if not isinstance(v, str):
            raise ValueError(f"missing or malformed field 'settings.{k}': expected a string, got {_type_name(v)}")
    method = _field(doc, "method", str, "a string")
    residual = _field(doc, "residual", (int, float, type(None)), "a number or null")
    residual = float("nan") if residual is None else float(residual)
    extra = []
    for name in ("summary", "params"):
        value = doc.get(name)
        if value is not None and not isinstance(value, dict):
            raise ValueError(f"missing or malformed field {name!r}: expected an object, got {_type_name(value)}")
        extra.append(dict(value or {}))
    return inv, unc, cam, dict(settings), method, residual, extra[0], extra[1]


def read_curve_file(path: str | os.PathLike[str]) -> tuple[ResponseCurve, CameraKey | None, dict[str, str] | None]:
    """Read ``.json`` (this store's format), ``.csv`` or ``.npy``; returns (curve, camera, settings).

    Camera and settings come only from JSON (None otherwise).  Every failure is a one-line
    ``ValueError`` naming the file (and, for JSON, the field: each is type-checked, no value is
    coerced — ``"false"`` is not a boolean, ``null`` not a camera make).
    """
    p = Path(path)
    if p.suffix.lower() != ".json":
        return load_curve(p), None, None
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{p}: cannot read curve JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != JSON_FORMAT:
        raise ValueError(f"{p}: not an hdrcap curve file (field 'format' must be {JSON_FORMAT!r})")
    if doc.get("version") != JSON_VERSION:
        raise ValueError(f"{p}: field 'version' is {doc.get('version')!r}, this hdrcap reads {JSON_VERSION}")
    try:
        inv, unc, cam, settings, method, residual, summary, params = _parse_curve_doc(doc)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
    except OverflowError as exc:  # an integer too large for a float, in 'inverse' or 'residual'
        raise ValueError(f"{p}: malformed field 'inverse' or 'residual': {exc}") from None
    try:
        inv = validate_inverse_response(inv)
    except ValueError as exc:
        raise ValueError(f"{p}: field 'inverse': {exc}") from None
    curve = ResponseCurve(inverse=normalise_inverse(inv), method=method, residual=residual,
                          unconstrained=unc, summary=summary, params=params)
    return curve, cam, settings
