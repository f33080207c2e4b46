"""The startup sweep: outputs that no catalog row names are adopted or removed.

A daemon killed between renaming a bracket's radiance map into place and
committing its catalog row (or whose row a full disk refused and that was
stopped before it could be committed) leaves a complete file nobody
references: retention, which only deletes catalogued files, would never
reclaim it. At start, before capture, every file of the daemon's naming
(``<camera>_<YYYYmmddTHHMMSSfffZ>[-n].<ext>``) in the output folder's dated
folders that no row names is handled so:

* a radiance map (``.exr``/``.hdr``/``.pfm``) that reads back whole is
  **adopted**: a ``written`` row with reason ``adopted``, the camera, capture
  time and exposure times from its own metadata (the file's modification time
  where it has none), its preview and source frames when they are there —
  from then on retention manages it like any other bracket;
* one that does not read back is **removed**, with its preview and frames;
* a preview or frame whose radiance map is gone is **removed**.

Each file is logged (``orphan_adopted`` / ``orphan_removed``). Files of any
other name are never touched.
"""

from __future__ import annotations

import json
import logging
import re
from datetime import datetime, timezone
from pathlib import Path

from ..radiance_io import RadianceFileError, read_radiance
from .catalog import Catalog, CatalogError
from .logs import event

__all__ = ["sweep_orphans"]

log = logging.getLogger("hdrcap.daemon")
_NAME = re.compile(r"^(?P<stem>.+_\d{8}T\d{6}\d{3}Z(?:-\d+)?)(?P<frame>_f\d+)?\.(?P<ext>exr|hdr|pfm|jpg|png)$")
_RADIANCE = ("exr", "hdr", "pfm")


def _times(meta: dict[str, str], key: str) -> list[float] | None:
    try:
        return [float(v) for v in meta[key].split(",")] if meta.get(key) else None
    except ValueError:
        return None


def _located(out_dir: Path, stored: str) -> Path:
    """A catalogued path as retention reads it: absolute as stored, a relative one in its dated folder."""
    p = Path(stored)
    return p if p.is_absolute() else out_dir.joinpath(*p.parts[-2:])


def _remove(p: Path, why: str) -> None:
    try:
        p.unlink()
    except OSError as exc:
        event(log, logging.WARNING, "orphan_remove_failed", f"cannot remove {p} ({why}): {exc.strerror or exc}",
              path=str(p))
        return
    event(log, logging.WARNING, "orphan_removed", f"removed {p}: {why}", path=str(p), reason=why)


def sweep_orphans(out_dir: Path, catalog: Catalog) -> tuple[int, int]:
    """Adopt or remove the outputs in ``out_dir``'s dated folders that no catalog row names: (adopted, removed)."""
    out_dir = Path(out_dir)
    try:
        known = {str(_located(out_dir, k)) for k in catalog.known_paths()}
    except CatalogError as exc:
        event(log, logging.WARNING, "orphan_sweep_failed", f"startup sweep skipped: {exc}")
        return 0, 0
    groups: dict[Path, dict[str, list[Path]]] = {}
    for p in sorted(out_dir.glob("[0-9][0-9][0-9][0-9]-[0-9][0-9]-[0-9][0-9]/*")):
        m = _NAME.match(p.name)
        if m is None or not p.is_file() or str(p) in known:
            continue
        kind = "frame" if m["frame"] else ("radiance" if m["ext"] in _RADIANCE else "preview")
        groups.setdefault(p.parent / m["stem"], {}).setdefault(kind, []).append(p)
    adopted = removed = 0
    for stem, files in groups.items():
        radiance = (files.get("radiance") or [None])[0]
        rest = files.get("preview", []) + sorted(files.get("frame", []))
        if radiance is None or not _adopt(catalog, radiance, files):
            for p in ([radiance] if radiance is not None else []) + rest:
                _remove(p, "no catalog row names it and its bracket cannot be adopted")
                removed += 1
            continue
        adopted += 1
    return adopted, removed


def _adopt(catalog: Catalog, radiance: Path, files: dict[str, list[Path]]) -> bool:
    try:
        _, meta = read_radiance(radiance)
    except RadianceFileError:
        return False
    try:
        when = datetime.fromisoformat(meta["captured_at"]).astimezone(timezone.utc)
    except (KeyError, ValueError):
        when = datetime.fromtimestamp(radiance.stat().st_mtime, timezone.utc)
    preview = (files.get("preview") or [None])[0]
    frames = [str(p) for p in sorted(files.get("frame", []))]
    try:
        catalog.add({"captured_at": when.isoformat(), "camera": meta.get("camera") or "unknown",
                     "status": "written", "reason": "adopted", "nominal_s": _times(meta, "exposure_times_nominal_s"),
                     "true_s": _times(meta, "exposure_times_s"), "radiance_path": str(radiance),
                     "preview_path": str(preview) if preview is not None else None, "frame_paths": frames,
                     "error": None})
    except CatalogError as exc:
        event(log, logging.WARNING, "orphan_adopt_failed", f"cannot adopt {radiance}: {exc}", path=str(radiance))
        return True  # kept as it is: the next start tries again
    event(log, logging.WARNING, "orphan_adopted", f"adopted {radiance}: a complete bracket no catalog row named "
          f"(an interrupted run)", path=str(radiance), frames=json.dumps(frames))
    return True
