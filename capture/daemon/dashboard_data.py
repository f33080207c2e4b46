"""The JSON documents behind the daemon's web page (:mod:`.dashboard`): state, brackets, map, curve, drift.

Everything here only reads: the running pipeline's public state (its status
document, health, metrics, configuration) and the catalog through a separate
read-only SQLite connection (the catalog is in WAL mode, so such a reader never
blocks the daemon's writes nor sees a half-written row). Strings that come from
the camera or the catalog are passed through as JSON strings; the page renders
them as text, never as markup.

The map document describes the last merged map from the pipeline's small copy
of it (the subsample auto-bracketing plans from): log₂ luminance relative to
its median, binned in stops, and the shares of pixels clipped high and low
(:data:`merge_cl.merge.CLIPPED_HIGH`, :data:`merge_cl.merge.CLIPPED_LOW`).
Luminance weights are ITU-R BT.709's.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from merge_cl.merge import CLIPPED_HIGH, CLIPPED_LOW

from . import status as api

if TYPE_CHECKING:
    from .pipeline import Pipeline

__all__ = ["state_document", "brackets_page", "map_document", "curve_document", "drift_document",
           "output_path", "histogram_stops", "PAGE_MAX", "BIN_STOPS"]

#: Most catalog rows one page of ``/ui/brackets.json`` returns.
PAGE_MAX = 100
#: Width of one histogram bin, stops.
BIN_STOPS = 0.5
#: Most points of the drift series (the newest).
DRIFT_POINTS = 500
_BT709 = np.array([0.2126, 0.7152, 0.0722])
_ROW_COLUMNS = ("id", "captured_at", "status", "reason", "nominal_s", "true_s", "curve_source", "clipped_share",
                "consistency_rms", "radiance_path", "preview_path", "pruned_at", "lum_p50")


def _catalog(path: Path) -> sqlite3.Connection:
    """A read-only connection to the catalog (WAL: it never blocks the daemon's single writer)."""
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
    db.row_factory = sqlite3.Row
    return db


def _query(path: Path, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
    db = _catalog(path)
    try:
        return db.execute(sql, args).fetchall()
    finally:
        db.close()


def _json_list(text: str | None) -> list[Any] | None:
    try:
        v = json.loads(text) if text else None
    except ValueError:
        return None
    return v if isinstance(v, list) else None


def state_document(p: "Pipeline") -> dict[str, Any]:
    """``/status`` plus what the page shows beside it: health and its reason, each stage's last time,
    the retention settings and what retention did, and the newest brackets that were not written."""
    doc = api.status_document(p)
    code, reason = api.health(p)
    doc["health"] = {"ok": code == 200, "reason": reason}
    m, cfg = p.metrics, p.cfg
    for stage, summary in doc["stages"].items():
        summary["last_s"] = m.get("hdrcap_stage_last_seconds", stage=stage)
    doc["retention"] = {"max_age_days": cfg.max_age_days, "min_free_gb": cfg.min_free_gb,
                        "min_free_percent": cfg.min_free_percent,
                        "pruned_brackets": int(m.total("hdrcap_pruned_brackets_total")),
                        "pruned_bytes": int(m.total("hdrcap_pruned_bytes_total"))}
    rows = _query(p.catalog.path, "SELECT id, captured_at, status, reason, error FROM brackets "
                  "WHERE status <> 'written' ORDER BY id DESC LIMIT 5")
    doc["last_failures"] = [dict(r) for r in rows]
    return doc


def _row(r: sqlite3.Row) -> dict[str, Any]:
    d = {k: r[k] for k in _ROW_COLUMNS}
    d["nominal_s"], d["true_s"] = _json_list(r["nominal_s"]), _json_list(r["true_s"])
    live = r["status"] == "written" and r["pruned_at"] is None
    d["has_map"] = live and bool(r["radiance_path"])
    d["has_preview"] = live and bool(r["preview_path"])
    d["map_name"] = Path(r["radiance_path"]).name if r["radiance_path"] else None
    del d["radiance_path"], d["preview_path"]
    return d


def brackets_page(catalog: Path, before: int | None, limit: int) -> dict[str, Any]:
    """The newest ``limit`` catalog rows with an id below ``before`` (keyset paging: a page stays the
    same rows while new brackets arrive), and the ``before`` of the next page (None on the last)."""
    limit = max(1, min(int(limit), PAGE_MAX))
    if before is None:
        rows = _query(catalog, f"SELECT {', '.join(_ROW_COLUMNS)} FROM brackets ORDER BY id DESC LIMIT ?",
                      (limit + 1,))
    else:
        rows = _query(catalog, f"SELECT {', '.join(_ROW_COLUMNS)} FROM brackets WHERE id < ? "
                      "ORDER BY id DESC LIMIT ?", (int(before), limit + 1))
    more = len(rows) > limit
    rows = rows[:limit]
    return {"rows": [_row(r) for r in rows], "next_before": rows[-1]["id"] if more else None}


def output_path(catalog: Path, row_id: int, kind: str) -> Path | None:
    """The radiance map (``kind="map"``) or preview (``"preview"``) of a written, unpruned catalog row;
    None when the row has none. Only files the catalog lists are ever served."""
    column = {"map": "radiance_path", "preview": "preview_path"}[kind]
    rows = _query(catalog, f"SELECT {column} FROM brackets WHERE id = ? AND status = 'written' "
                  "AND pruned_at IS NULL", (int(row_id),))
    return Path(rows[0][0]) if rows and rows[0][0] else None


def histogram_stops(radiance: NDArray[np.floating], clipped: NDArray[np.uint8],
                    bin_stops: float = BIN_STOPS) -> dict[str, Any]:
    """Histogram of log₂ luminance relative to its median (stops), and the clipped shares.

    ``radiance`` is H×W×3 linear RGB, ``clipped`` the merge's H×W flags. Pixels of zero or
    non-finite luminance (none in a merged map) are left out of the histogram."""
    lum = np.asarray(radiance, dtype=np.float64).reshape(-1, 3) @ _BT709
    lum = lum[np.isfinite(lum) & (lum > 0)]
    flags = np.asarray(clipped).ravel()
    n = max(flags.size, 1)
    doc: dict[str, Any] = {"bin_stops": bin_stops, "pixels": int(flags.size),
                           "clipped_high": float(np.count_nonzero(flags & CLIPPED_HIGH) / n),
                           "clipped_low": float(np.count_nonzero(flags & CLIPPED_LOW) / n)}
    if lum.size == 0:
        return {**doc, "start_stops": 0.0, "counts": [], "dynamic_range_stops": 0.0}
    stops = np.log2(lum / np.median(lum))
    lo = np.floor(stops.min() / bin_stops) * bin_stops
    hi = np.ceil(stops.max() / bin_stops) * bin_stops
    nbins = max(int(round((hi - lo) / bin_stops)), 1)
    counts, _ = np.histogram(stops, bins=nbins, range=(lo, lo + nbins * bin_stops))
    p01, p99 = np.percentile(stops, [1, 99])
    return {**doc, "start_stops": float(lo), "counts": counts.tolist(),
            "dynamic_range_stops": float(p99 - p01)}


def _last_map(p: "Pipeline") -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The pipeline's copy of the last merged map: (relative radiance subsample, inverse response,
    clipped flags), or None before the first merge."""
    with p._lock:
        return p._last_radiance


def map_document(p: "Pipeline") -> dict[str, Any]:
    """The last map's histogram in stops and clipped shares, and its exposure plan."""
    last = p.last_bracket
    cfg = p.cfg
    plan = {"mode": cfg.bracket_mode, "frames": cfg.frames, "ev_step": cfg.ev_step,
            "auto_max_ev_step": cfg.auto_max_ev_step, "auto_min_frames": cfg.auto_min_frames,
            "auto_max_frames": cfg.auto_max_frames}
    if last is not None:
        plan.update(nominal_s=last.get("nominal_s"), exposures_s=last.get("exposures_s"),
                    offsets=last.get("offsets"))
    small = _last_map(p)
    return {"n": None if last is None else last.get("n"), "plan": plan,
            "histogram": None if small is None else histogram_stops(small[0], small[2])}


def curve_document(p: "Pipeline") -> dict[str, Any]:
    """The response curve in use: log₂ of the inverse response (relative exposure per code, normalised
    to 1 at code 128) per channel; the last merge's curve, else the stored one, else none yet."""
    small = _last_map(p)
    stored = p.calibration.curve  # calib.store.StoredCurve or None
    inverse = small[1] if small is not None else (stored.curve.inverse if stored is not None else None)
    last = p.last_bracket
    source = (last.get("curve_source") if last is not None and small is not None
              else ("store" if stored is not None else "recover"))
    doc: dict[str, Any] = {"source": source, "curve_id": stored.id if stored is not None else None,
                           "log2_inverse": None}
    if inverse is not None:
        inv = np.asarray(inverse, dtype=np.float64)
        doc["log2_inverse"] = np.round(np.log2(np.maximum(inv, 1e-30)), 4).tolist()
    return doc


def drift_document(p: "Pipeline") -> dict[str, Any]:
    """Calibration agreement over time: each catalogued bracket's RMS disagreement with the curve
    (stops, ``consistency_rms``), newest :data:`DRIFT_POINTS`, oldest first; and the drift threshold
    (which the drift monitor applies to the systematic part)."""
    rows = _query(p.catalog.path, "SELECT captured_at, consistency_rms FROM brackets WHERE consistency_rms "
                  "IS NOT NULL ORDER BY id DESC LIMIT ?", (DRIFT_POINTS,))
    return {"threshold_stops": p.cfg.drift_threshold_stops, "checking": p.drift is not None,
            "points": [[r[0], r[1]] for r in reversed(rows)]}
