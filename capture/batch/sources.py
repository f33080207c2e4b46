"""Where the brackets of a batch run come from: ``SOURCE`` arguments to :class:`BracketSpec` lists.

A SOURCE is one of

* an output folder of ``hdrcap daemon`` run with ``output.save_frames = true``: its catalog
  (:class:`capture.daemon.catalog.Catalog`) names the saved frames of every written bracket, with
  the exposure times the camera reported, the capture time and the camera;
* a folder of loose bracket files (JPEG, TIFF, PNG, RAW), grouped into brackets exactly as the
  ``folder://`` source groups them (:class:`capture.cameras.folder.FolderSource`: EXIF capture time and
  exposure, ``gap_s``); files never moved;
* a text or CSV file listing one bracket per row: the frame paths (relative paths are relative to the
  list file) or fsspec URLs (:mod:`.frame_io`), optionally one cell ``times=1/60 1/15 1/4`` (else EXIF);
  ``#`` starts a comment line.

Only descriptions (paths, times) are made here; the frames are read by the worker that merges them.
"""

from __future__ import annotations

import csv
import os
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import UserError
from .frame_io import check_locations, is_url

__all__ = ["BracketSpec", "read_sources"]

#: File names a daemon output folder holds its catalog under (``[catalog] path`` default).
DAEMON_CATALOG = "catalog.sqlite"
LIST_SUFFIXES = (".txt", ".csv", ".lst")


@dataclass(frozen=True)
class BracketSpec:
    """One bracket to process: a unique ``key`` (the output's path under ``--out``, without suffix),
    its frame paths, exposure times (None: the frames' EXIF), capture time and camera if known, and
    ``error`` when the source already knows it cannot be merged (an incomplete file)."""

    key: str
    frames: tuple[str, ...]
    times_s: tuple[float, ...] | None = None
    captured_at: str | None = None
    camera: str | None = None
    error: str | None = None


def _daemon_brackets(folder: Path) -> list[BracketSpec]:
    from ..daemon.catalog import Catalog, CatalogError

    try:
        catalog = Catalog(folder / DAEMON_CATALOG)
        try:
            rows = catalog.saved_brackets()
        finally:
            catalog.close()
    except CatalogError as exc:
        raise UserError(str(exc)) from None
    out = []
    for row in rows:
        frames = [_relocated(folder, p) for p in row.frame_paths]
        if len(frames) < 2:  # written without output.save_frames: nothing to re-merge
            continue
        radiance = Path(row.radiance_path) if row.radiance_path else Path(frames[0])
        key = f"{radiance.parent.name}/{radiance.stem}"
        out.append(BracketSpec(key, tuple(frames), tuple(row.true_s) if row.true_s else None,
                               row.captured_at, row.camera))
    if not out:
        raise UserError(f"{folder}: the daemon's catalog lists no bracket with saved frames "
                        "(run the daemon with output.save_frames = true)")
    return out


def _relocated(folder: Path, path: str) -> str:
    """A catalogued frame path, or the same file under ``folder/<date>/`` when the archive was moved."""
    p = Path(path)
    if p.is_absolute() and p.exists():
        return str(p)
    return str(folder / p.parent.name / p.name)


def _folder_brackets(folder: Path, gap_s: float) -> list[BracketSpec]:
    from ..cameras.folder import FolderSource

    source = FolderSource(folder, move=False, settle_s=0.0, gap_s=gap_s)
    # a settled archive: every file is ready on the second scan, no bracket is "still arriving"
    now = time.time() + gap_s + 1.0
    source.brackets(now)
    out = []
    for b in source.brackets(now + source.stuck_s + 1.0):
        out.append(BracketSpec(Path(b.paths[0]).stem, tuple(str(p) for p in b.paths),
                               tuple(b.times_s) if b.times_s else None, error=b.error))
    if not out:
        raise UserError(f"{folder}: no bracket found (image files of at least two exposures taken within "
                        f"{gap_s:g} s of each other)")
    return out


def _list_brackets(path: Path) -> list[BracketSpec]:
    from ..bracket import parse_exposure_time

    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read the bracket list: {exc}") from None
    out = []
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    dialect = "excel" if path.suffix.lower() == ".csv" or any("," in ln for ln in lines) else "excel-tab"
    for n, cells in enumerate(csv.reader(lines, dialect=dialect), start=1):
        cells = [c.strip() for c in cells if c.strip()] if dialect == "excel" else \
            [c for ln in cells for c in ln.split()]
        times = None
        frames = []
        for c in cells:
            if c.startswith("times="):
                try:
                    times = tuple(parse_exposure_time(t) for t in c[len("times="):].split())
                except ValueError as exc:
                    raise UserError(f"{path}: bracket {n}: {exc}") from None
            else:
                frames.append(c if is_url(c) or os.path.isabs(c) else str(path.parent / c))
        if times is not None and len(times) != len(frames):
            raise UserError(f"{path}: bracket {n}: times= gives {len(times)} values for {len(frames)} frames")
        if len(frames) < 2:
            raise UserError(f"{path}: bracket {n}: a bracket needs at least 2 frames, got {len(frames)}")
        out.append(BracketSpec(Path(frames[0]).stem, tuple(frames), times))
    if not out:
        raise UserError(f"{path}: the bracket list is empty")
    check_locations((f for s in out for f in s.frames), str(path))
    return out


def read_source(source: str, gap_s: float = 2.0) -> list[BracketSpec]:
    """The brackets of one SOURCE (see the module docstring); UserError naming it if it is none of them."""
    p = Path(source[len("folder://"):] if source.startswith("folder://") else source)
    if p.is_dir():
        if (p / DAEMON_CATALOG).is_file():
            return _daemon_brackets(p)
        return _folder_brackets(p, gap_s)
    if p.is_file():
        if p.suffix.lower() not in LIST_SUFFIXES:
            raise UserError(f"{p}: not a bracket list (.txt, .csv) nor a folder")
        return _list_brackets(p)
    raise UserError(f"{source}: no such folder or bracket list")


def read_sources(sources: list[str], gap_s: float = 2.0) -> list[BracketSpec]:
    """All brackets of all SOURCEs, with keys made unique (``-2``, ``-3`` … in the order given); several
    sources put each one's brackets under its own folder name."""
    specs: list[BracketSpec] = []
    for source in sources:
        found = read_source(source, gap_s)
        if len(sources) > 1:
            prefix = Path(source.rstrip("/")).stem
            found = [BracketSpec(f"{prefix}/{s.key}", *_rest(s)) for s in found]
        specs.extend(found)
    seen: dict[str, int] = {}
    unique = []
    for s in specs:
        n = seen.get(s.key, 0) + 1
        seen[s.key] = n
        unique.append(s if n == 1 else BracketSpec(f"{s.key}-{n}", *_rest(s)))
    return unique


def _rest(s: BracketSpec) -> tuple:
    return s.frames, s.times_s, s.captured_at, s.camera, s.error


def describe(specs: list[BracketSpec]) -> dict[str, object]:
    """A short summary of an archive (counts, first and last capture, cameras) for provenance."""
    times = sorted(s.captured_at for s in specs if s.captured_at)
    return {"brackets": len(specs), "frames": sum(len(s.frames) for s in specs),
            "first": times[0] if times else None, "last": times[-1] if times else None,
            "cameras": sorted({s.camera for s in specs if s.camera})}

