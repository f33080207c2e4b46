"""``folder:///PATH``: brackets dropped into a folder by tethering software (JPEG, TIFF, RAW).

A file is *ready* once its size and mtime were the same on two scans and the
mtime is at least ``settle_s`` old (a file still being written changes size,
or is too fresh).  Ready files are ordered by EXIF capture time
(DateTimeOriginal 0x9003, else DateTime 0x0132, else mtime) and cut into
brackets where the gap to the previous file exceeds ``gap_s`` or where an
exposure time repeats (a new bracket sequence started); a group must hold at
least two distinct exposures.  The newest group is held back until it is
``gap_s`` old, so a bracket still arriving is not cut short.  Processed files
are moved to ``PATH/processed/`` (``move=1``, default) or kept and remembered
(for the life of this object: a restarted daemon with ``move=0`` sees kept
files again). A bracket being worked on is *claimed* (:meth:`claim`): it is
not offered again, and :meth:`release` puts it back (e.g. discarded at
shutdown, so the next run merges it).

URI: ``folder:///PATH?move=0|1&settle=S&gap=S&make=M&model=M&serial=S`` (the
last three name the camera for the calibration store and output names;
default ``folder``, the folder's name, ``0``).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from urllib.parse import unquote, urlsplit

from capture.frames import FrameReadError, read_frame
from capture.raw import RAW_SUFFIXES, RawDecodeError, is_raw_path, read_raw_metadata

__all__ = ["FolderSource", "FolderBracket", "capture_time"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff", ".png") + RAW_SUFFIXES


def capture_time(path: Path) -> float:
    """EXIF DateTimeOriginal (or DateTime) as a POSIX time; the file's mtime without EXIF.

    RAW files: :func:`capture.raw.read_raw_metadata` (their TIFF/EXIF tags, else LibRaw's timestamp).
    """
    if is_raw_path(path):
        try:
            stamp = read_raw_metadata(path).captured_at
        except RawDecodeError:
            stamp = None
        return stamp.timestamp() if stamp is not None else path.stat().st_mtime
    try:
        from PIL import Image

        with Image.open(path) as im:
            ex = im.getexif()
            text = ex.get_ifd(0x8769).get(0x9003) or ex.get(0x0132)
        if text:
            return datetime.strptime(str(text).strip("\x00 "), "%Y:%m:%d %H:%M:%S").timestamp()
    except Exception:  # unreadable: fall back to the mtime
        pass
    return path.stat().st_mtime


@dataclass(frozen=True)
class FolderBracket:
    paths: list[Path]
    times_s: list[float]


class FolderSource:
    """Watches one folder and hands out complete brackets (see the module docstring)."""

    def __init__(self, folder: str | Path, move: bool = True, settle_s: float = 2.0, gap_s: float = 2.0) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FrameReadError(f"{self.folder}: not a folder")
        self.move, self.settle_s, self.gap_s = bool(move), float(settle_s), float(gap_s)
        self._seen: dict[Path, tuple[int, float]] = {}
        self._done: set[Path] = set()
        self.uri = f"folder://{self.folder}"
        self.names = ("folder", self.folder.name or "root", "0")

    @classmethod
    def from_uri(cls, uri: str) -> "FolderSource":
        from capture.ptp.camera import parse_options

        parts = urlsplit(uri)
        o = parse_options(parts.query, uri, {"move": lambda v: v not in ("0", "false", "no"), "settle": float,
                                             "gap": float, "make": str, "model": str, "serial": str})
        src = cls(unquote(parts.netloc + parts.path), o.get("move", True), o.get("settle", 2.0), o.get("gap", 2.0))
        src.uri = uri
        src.names = (str(o.get("make", "folder")), str(o.get("model", src.folder.name or "root")),
                     str(o.get("serial", "0")))
        return src

    def claim(self, bracket: FolderBracket) -> None:
        """Hold ``bracket``'s files back from later scans while it is being processed."""
        self._done.update(bracket.paths)

    def release(self, bracket: FolderBracket) -> None:
        """Offer a claimed, unprocessed bracket again on the next scans."""
        for p in bracket.paths:
            self._done.discard(p)
            self._seen.pop(p, None)

    def ready_files(self, now: float | None = None) -> list[Path]:
        now = time.time() if now is None else now
        ready = []
        for p in sorted(self.folder.iterdir()):
            if not p.is_file() or p.suffix.lower() not in IMAGE_SUFFIXES or p in self._done:
                continue
            st = p.stat()
            sig = (st.st_size, st.st_mtime)
            stable = self._seen.get(p) == sig
            self._seen[p] = sig
            if stable and st.st_size > 0 and now - st.st_mtime >= self.settle_s:
                ready.append(p)
        return ready

    def brackets(self, now: float | None = None) -> list[FolderBracket]:
        """Complete brackets among the ready files (the caller then calls :meth:`processed`)."""
        now = time.time() if now is None else now
        items = []
        for p in self.ready_files(now):
            try:
                t = read_raw_metadata(p).exposure_s if is_raw_path(p) else read_frame(p).exif_exposure_s
            except (FrameReadError, RawDecodeError):
                continue
            if t is not None:
                items.append((capture_time(p), p, t))
        items.sort()
        groups: list[list[tuple[float, Path, float]]] = []
        for it in items:
            g = groups[-1] if groups else None
            if g is None or it[0] - g[-1][0] > self.gap_s or any(abs(it[2] - x[2]) <= 1e-6 * it[2] for x in g):
                groups.append([it])
            else:
                g.append(it)
        if groups and now - max(p.stat().st_mtime for _, p, _ in groups[-1]) < self.gap_s:
            groups.pop()  # may still be arriving
        return [FolderBracket([p for _, p, _ in g], [t for _, _, t in g]) for g in groups if len(g) >= 2]

    def processed(self, bracket: FolderBracket) -> None:
        for p in bracket.paths:
            self._done.add(p)
            if self.move:
                dest = self.folder / "processed"
                dest.mkdir(exist_ok=True)
                shutil.move(str(p), str(dest / p.name))
