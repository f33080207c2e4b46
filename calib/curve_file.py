"""Response-curve files: export a stored curve as JSON, CSV or ``.npy``, and read any of them back.

JSON (``"format": "hdrcap-response-curve"``, ``"version": 1``) carries everything the store keeps
for a curve (camera, settings, method, parameters, the inverse and log responses, residual, the
creation time); CSV (``code,r,g,b``) and ``.npy`` (``(3, 256)`` float64 RGB, the :mod:`calib.curve`
layout) carry the inverse response alone. Reading validates every field and names the file and
field that is wrong.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .curve import (
    N_CODES,
    ResponseCurve,
    atomic_write_bytes,
    curve_csv_text,
    curve_npy_bytes,
    load_curve,
    normalise_inverse,
    validate_inverse_response,
)
from .store_records import CameraKey, StoredCurve, StoreError, _jsonable

__all__ = ["EXPORT_FORMATS", "JSON_FORMAT", "export_curve", "read_curve_file"]

JSON_FORMAT = "hdrcap-response-curve"
JSON_VERSION = 1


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
