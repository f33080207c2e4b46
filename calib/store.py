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
* **Concurrency**: WAL lets readers in other processes read while one writer
  writes; writes use ``BEGIN IMMEDIATE`` and a 30 s busy timeout.
* **Files**: :func:`export_curve` writes JSON (this store's own format,
  :data:`JSON_FORMAT`) or CSV ``code,r,g,b``; :func:`read_curve_file` reads
  JSON, CSV and ``.npy`` (3×256 RGB or OpenCV's 256×1×3 BGR).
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

import hashlib
import json
import logging
import os
import sqlite3
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from .curve import N_CHANNELS, N_CODES, ResponseCurve, load_curve, normalise_inverse, save_curve, validate_inverse_response

__all__ = [
    "CameraKey",
    "CalibrationStore",
    "JSON_FORMAT",
    "MIGRATIONS",
    "SCHEMA_VERSION",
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

    def __init__(self, path: str | os.PathLike[str] | None = None, readonly: bool = False) -> None:
        self.path = Path(path) if path is not None else default_store_path()
        self.readonly = bool(readonly)
        try:
            if readonly:
                if not self.path.is_file():
                    raise StoreError(f"{self.path}: calibration store does not exist")
                self._db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
                self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._migrate()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not a usable calibration store ({exc})") from None
        except OSError as exc:
            raise StoreError(f"{self.path}: cannot open calibration store ({exc})") from None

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
            raise StoreError(f"{self.path}: schema version {version} needs migrating; open it writable once")
        self._db.execute("BEGIN IMMEDIATE")
        try:
            version = int(self._db.execute("PRAGMA user_version").fetchone()[0])
            for k in range(version, SCHEMA_VERSION):
                for stmt in MIGRATIONS[k].split(";"):
                    if stmt.strip():
                        self._db.execute(stmt)
            self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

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

        ``sql`` takes the camera's row id first, then ``values``. ``BEGIN IMMEDIATE`` takes the
        write lock up front, so a concurrent writer waits (busy timeout) instead of failing midway.
        """
        try:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute("INSERT OR IGNORE INTO cameras (make, model, serial) VALUES (?, ?, ?)",
                                 (camera.make, camera.model, camera.serial))
                cam_id = self._db.execute("SELECT id FROM cameras WHERE make=? AND model=? AND serial=?",
                                          (camera.make, camera.model, camera.serial)).fetchone()[0]
                cur = self._db.execute(sql, (cam_id, *values))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot add {what} ({exc})") from None
        return int(cur.lastrowid)

    def pin(self, curve_id: int) -> None:
        """Make ``curve_id`` current for its camera + settings until another is pinned."""
        self._writable()
        row = self._db.execute("SELECT camera_id, settings FROM curves WHERE id=?", (int(curve_id),)).fetchone()
        if row is None:
            raise StoreError(f"{self.path}: no curve with id {curve_id}")
        self.get_curve(int(curve_id))  # refuses a corrupt record
        try:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute("INSERT OR REPLACE INTO pins (camera_id, settings, curve_id) VALUES (?, ?, ?)",
                             (row[0], row[1], int(curve_id)))
            self._db.execute("COMMIT")
        except sqlite3.DatabaseError as exc:
            self._db.execute("ROLLBACK")
            raise StoreError(f"{self.path}: cannot pin curve {curve_id} ({exc})") from None

    # -- reading ----------------------------------------------------------
    _SELECT = (
        "SELECT c.id, m.make, m.model, m.serial, c.settings, c.method, c.params, c.summary, c.residual, "
        "c.inverse, c.unconstrained, c.created_at, c.checksum, "
        "EXISTS (SELECT 1 FROM pins p WHERE p.curve_id = c.id) "
        "FROM curves c JOIN cameras m ON m.id = c.camera_id"
    )

    def _decode(self, row: tuple) -> StoredCurve:
        cid, make, model, serial, st, method, params, summary, residual, inv, unc, created, chk, pinned = row
        cam = CameraKey(make, model, serial)
        if _checksum(cam, st, method, params, summary, residual, inv, unc, created) != chk:
            raise StoreError(f"{self.path}: curve record {cid} ({cam}) fails its checksum; not used")
        try:
            inverse = np.frombuffer(inv, dtype="<f8").reshape(N_CHANNELS, N_CODES)
            mask = np.frombuffer(unc, dtype=np.uint8).reshape(N_CHANNELS, N_CODES).astype(bool)
            curve = ResponseCurve(inverse=inverse, method=method,
                                  residual=float("nan") if residual is None else float(residual),
                                  unconstrained=mask, summary=json.loads(summary), params=json.loads(params))
        except (ValueError, json.JSONDecodeError) as exc:
            raise StoreError(f"{self.path}: curve record {cid} ({cam}) is invalid: {exc}") from None
        return StoredCurve(id=int(cid), camera=cam, settings=json.loads(st), curve=curve,
                           created_at=datetime.fromisoformat(created), pinned=bool(pinned))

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
            raise StoreError(f"{self.path}: cannot list curves ({exc})") from None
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

    _SELECT_MODEL = ("SELECT o.id, m.make, m.model, m.serial, o.kind, o.settings, o.params, o.data, o.created_at, "
                     "o.checksum FROM models o JOIN cameras m ON m.id = o.camera_id")

    def _decode_model(self, row: tuple) -> StoredModel:
        mid, make, model, serial, kind, st, params, data, created, chk = row
        cam = CameraKey(make, model, serial)
        if _model_checksum(kind, cam, st, params, data, created) != chk:
            raise StoreError(f"{self.path}: {kind} record {mid} ({cam}) fails its checksum; not used")
        try:
            p = json.loads(params)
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
        except (ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
            raise StoreError(f"{self.path}: {kind} record {mid} ({cam}) is invalid: {exc}") from None
        return StoredModel(id=int(mid), camera=cam, kind=kind, settings=json.loads(st), value=value,
                           created_at=datetime.fromisoformat(created))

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
        self._db.close()

    def __enter__(self) -> "CalibrationStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- files -------------------------------------------------------------------


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def export_curve(stored: StoredCurve, path: str | os.PathLike[str], fmt: str | None = None) -> Path:
    """Write a stored curve as JSON (``fmt="json"``, everything) or CSV (the 256 rows only), atomically.

    ``fmt=None`` picks from the extension (``.csv`` → CSV, else JSON).
    """
    p = Path(path)
    fmt = fmt or ("csv" if p.suffix.lower() == ".csv" else "json")
    if not p.parent.is_dir():
        raise StoreError(f"{p}: folder {p.parent} does not exist")
    if fmt == "csv":
        save_curve(stored.curve, p)
        return p
    if fmt != "json":
        raise ValueError(f"unknown export format {fmt!r} (use json or csv)")
    c = stored.curve
    doc = {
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
    _atomic_write(p, json.dumps(doc, indent=1, default=_jsonable) + "\n")
    return p


def read_curve_file(path: str | os.PathLike[str]) -> tuple[ResponseCurve, CameraKey | None, dict[str, str] | None]:
    """Read ``.json`` (this store's format), ``.csv`` or ``.npy``; returns (curve, camera, settings).

    Camera and settings come only from JSON (None otherwise).  Errors name the file.
    """
    p = Path(path)
    if p.suffix.lower() != ".json":
        return load_curve(p), None, None
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: cannot read curve JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != JSON_FORMAT:
        raise ValueError(f"{p}: not an hdrcap curve file (field 'format' must be {JSON_FORMAT!r})")
    if doc.get("version") != JSON_VERSION:
        raise ValueError(f"{p}: field 'version' is {doc.get('version')!r}, this hdrcap reads {JSON_VERSION}")
    try:
        inv = np.array([doc["inverse"][k] for k in "rgb"], dtype=np.float64)
        unc = np.array([doc["unconstrained"][k] for k in "rgb"], dtype=bool)
        cam = CameraKey(**{k: str(doc["camera"][k]) for k in ("make", "model", "serial")})
        settings = {str(k): str(v) for k, v in dict(doc["settings"]).items()}
        method = str(doc["method"])
        residual = float("nan") if doc["residual"] is None else float(doc["residual"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{p}: missing or malformed field {exc}") from None
    try:
        inv = validate_inverse_response(inv)
        curve = ResponseCurve(inverse=normalise_inverse(inv), method=method, residual=residual,
                              unconstrained=unc, summary=dict(doc.get("summary") or {}),
                              params=dict(doc.get("params") or {}))
    except ValueError as exc:
        raise ValueError(f"{p}: field 'inverse': {exc}") from None
    return curve, cam, settings
