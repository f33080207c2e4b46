"""Where a bracket's products go and how they are written: dated folders, safe names, atomic files.

Layout: ``OUT/YYYY-MM-DD/<camera slug>_<YYYYmmddTHHMMSSfffZ>.exr`` (and ``.jpg`` for the
preview), dated by the capture time in UTC. The camera slug comes from
:meth:`capture.camera.CameraIdentity.slug`, which keeps only ``[A-Za-z0-9._-]``,
so camera-supplied strings can never form a path.

:func:`check_outputs` is the one check every command runs on its output paths (``-o``, ``--preview``,
``--plot`` …) before doing any work: a writable kind of file, in an existing writable folder, not a
folder itself, and never one of the command's inputs or the calibration store.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from .errors import UserError
from .radiance_io import RadianceFileError, atomic_temp, commit_staged, os_reason, unlink_quietly

#: Extensions of the 8-bit previews (``hdrcap tonemap -o``, ``hdrcap merge --preview``).
PREVIEW_FORMATS = (".jpg", ".jpeg", ".png")
#: Files beside an SQLite store that belong to it (write-ahead log, shared memory, rollback journal).
STORE_SIDE_FILES = ("-wal", "-shm", "-journal")

PathLike = str | os.PathLike[str]


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` name one file: the same inode when both exist, else the same resolved path."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))


def _either(options: Sequence[str]) -> str:
    """``.a``, ``.a or .b``, ``.a, .b or .c``."""
    return options[0] if len(options) == 1 else f"{', '.join(options[:-1])} or {options[-1]}"


def _store_files(store: Path) -> list[Path]:
    return [store] + [store.with_name(store.name + side) for side in STORE_SIDE_FILES]


def check_outputs(
    outputs: Iterable[tuple[str, PathLike | None, Sequence[str] | None]],
    inputs: Iterable[tuple[str, PathLike | None]] = (),
    store: PathLike | None = None,
    store_written: bool = False,
) -> list[Path | None]:
    """Refuse, before any work is done, output paths that cannot be written or would destroy data.

    ``outputs``: ``(option, path, extensions)`` per output (``path`` None: not asked for, skipped;
    ``extensions`` None: any). ``inputs``: ``(what, path)`` per input file (``("frame", "a.png")``,
    ``("--curve", …)``). ``store``: the calibration store the command reads or writes; an output may
    not be it nor its ``-wal``/``-shm``/``-journal`` files. ``store_written``: the command writes the
    store, so the store may not be one of the inputs either.

    Each output must have one of ``extensions``, must not be an existing folder or other non-regular
    file, its folder must exist and be writable, and it must differ from every input, from the store
    and from the other outputs (compared by inode, so links and ``..`` paths count).

    Returns the outputs as Paths (None where not asked for). Raises :class:`UserError` with one line
    naming the option and the path.
    """
    ins = [(what, Path(p)) for what, p in inputs if p is not None]
    store_path = Path(store) if store is not None else None
    if store_path is not None and store_written:
        for what, p in ins:
            for sp in _store_files(store_path):
                if _same_file(sp, p):
                    raise UserError(f"--store {store_path}: is the input {what} {p}; "
                                    "the calibration store must be a file of its own")
    if store_path is not None and store_written and store_path.is_file():
        _refuse_damaged_store(store_path)
    seen: list[tuple[str, Path]] = []
    result: list[Path | None] = []
    for option, raw, extensions in outputs:
        if raw is None:
            result.append(None)
            continue
        path = Path(raw)
        where = f"{option} {path}"
        if extensions is not None and path.suffix.lower() not in extensions:
            raise UserError(f"{where}: unsupported output format '{path.suffix}' (use {_either(extensions)})")
        if path.is_dir():
            raise UserError(f"{where}: is a folder; give a file name")
        if path.exists() and not path.is_file():
            raise UserError(f"{where}: exists and is not a regular file")
        parent = path.parent
        if not parent.exists():
            raise UserError(f"{where}: folder {parent} does not exist")
        if not parent.is_dir():
            raise UserError(f"{where}: {parent} is not a folder")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise UserError(f"{where}: folder {parent} is not writable")
        for what, p in ins:
            if _same_file(path, p):
                raise UserError(f"{where}: is the input {what} {p}; refusing to overwrite it")
        if store_path is not None:
            for sp in _store_files(store_path):
                if _same_file(path, sp):
                    raise UserError(f"{where}: is the calibration store {sp}; refusing to overwrite it")
        for other_option, other in seen:
            if _same_file(path, other):
                raise UserError(f"{where}: is also the {other_option} output; give two different files")
        seen.append((option, path))
        result.append(path)
    return result


def _refuse_damaged_store(path: Path) -> None:
    """:class:`calib.store.StoreDamaged` before any work when the store to be written is damaged."""
    from calib.store import CalibrationStore, StoreDamaged, StoreError

    try:
        CalibrationStore(path, readonly=True).close()
    except StoreDamaged:
        raise
    except StoreError:  # anything else (an older schema to migrate, ...) is the writer's to handle
        pass


@dataclass(frozen=True)
class BracketPaths:
    radiance: Path
    preview: Path


def bracket_paths(out_dir: Path, camera_slug: str, captured_at: datetime, fmt: str = ".exr") -> BracketPaths:
    """Output paths of one bracket (the folder is created)."""
    if "/" in camera_slug or "\\" in camera_slug or camera_slug in ("", ".", ".."):
        raise ValueError(f"camera slug {camera_slug!r} is not a safe file name")
    t = captured_at.astimezone(timezone.utc)
    folder = Path(out_dir) / t.strftime("%Y-%m-%d")
    folder.mkdir(parents=True, exist_ok=True)
    stamp = t.strftime("%Y%m%dT%H%M%S") + f"{t.microsecond // 1000:03d}Z"
    base = f"{camera_slug}_{stamp}"
    n = 0
    while True:  # two brackets within one millisecond never overwrite each other
        name = base if n == 0 else f"{base}-{n}"
        paths = BracketPaths(folder / f"{name}{fmt}", folder / f"{name}.jpg")
        if not paths.radiance.exists() and not paths.preview.exists():
            return paths
        n += 1


def encode_preview(rgb8: np.ndarray, suffix: str = ".jpg", quality: int = 92) -> bytes:
    """An 8-bit RGB preview encoded in memory as the file :func:`stage_preview` writes (JPEG at
    ``quality``, or PNG, by ``suffix``): OpenCV's ``imencode``, the same encoder and parameters as its
    ``imwrite``, so the same bytes. The daemon encodes its preview in the merge stage and writes the bytes
    in the write stage (:func:`stage_encoded`). ValueError on a wrong array or suffix, cv2.error from OpenCV."""
    if rgb8.dtype != np.uint8 or rgb8.ndim != 3 or rgb8.shape[2] != 3:
        raise ValueError(f"preview must be H×W×3 uint8, got {rgb8.dtype} {rgb8.shape}")
    if suffix.lower() not in PREVIEW_FORMATS:
        raise ValueError(f"unsupported preview format '{suffix}' (use {_either(PREVIEW_FORMATS)})")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if suffix.lower() in (".jpg", ".jpeg") else []
    ok, enc = cv2.imencode(suffix.lower(), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError("OpenCV could not encode the preview")
    return enc.tobytes()


def stage_preview(path: PathLike, rgb8: np.ndarray, quality: int = 92) -> str:
    """Encode an 8-bit RGB preview (JPEG, or PNG by extension) into a temporary file beside ``path``.

    Returns the temporary's name, for :func:`capture.radiance_io.commit_staged`; on an error
    (RadianceFileError naming ``path``) nothing is left behind.
    """
    path = Path(path)
    try:
        data = encode_preview(rgb8, path.suffix, quality)
    except ValueError as exc:
        raise RadianceFileError(f"{path}: {exc}") from None
    except cv2.error as exc:
        raise RadianceFileError(f"{path}: cannot write the preview: {str(exc).strip().splitlines()[-1]}") from exc
    return stage_encoded(path, data)


def stage_encoded(path: PathLike, data: bytes) -> str:
    """Write an already encoded file's bytes into a temporary file beside ``path``; returns its name, for
    :func:`capture.radiance_io.commit_staged`. On an error (RadianceFileError naming ``path``) nothing is
    left behind."""
    path = Path(path)
    tmp: str | None = None
    try:
        fd, tmp = atomic_temp(path)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        done, tmp = tmp, None
        return done
    except OSError as exc:
        raise RadianceFileError(f"{path}: cannot write ({os_reason(exc)})") from exc
    finally:
        if tmp is not None:
            unlink_quietly(tmp)


def write_preview(path: PathLike, rgb8: np.ndarray, quality: int = 92) -> Path:
    """Write an 8-bit RGB preview JPEG (or PNG by extension) atomically.

    Errors raise :class:`RadianceFileError` naming ``path`` (an OSError as its cause); no file is left.
    """
    path = Path(path)
    tmp = stage_preview(path, rgb8, quality)
    commit_staged([(tmp, path)])
    return path
