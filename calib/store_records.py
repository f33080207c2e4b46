"""The calibration store's record types and their encoding: camera keys, stored curves and models,
the JSON and blobs of a row and its checksum (SHA-256 over the row's fields, so a damaged row is
named, not trusted), and where the store lives by default (``$HDRCAP_STORE``, else the XDG data folder).
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from .curve import ResponseCurve

__all__ = ["StoreError", "StoreDamaged", "CameraKey", "StoredCurve", "StoredModel", "default_store_path"]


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


