"""``folder:///PATH``: brackets dropped into a folder by tethering software (JPEG, TIFF, PNG, RAW).

*Ready files.* A file is *ready* once its size, mtime and inode were the same
on two scans, its mtime is at least ``settle_s`` old (an mtime in the future —
a skewed clock, a copy that kept the camera's — counts from the first scan that
saw the file so) and :func:`capture.frames.image_complete` says it is whole (a
JPEG ends with its end-of-image marker, …): a file still being written
changes, is too fresh, or is cut off (a writer that stalls longer than
``settle_s`` leaves a stable but truncated file).  A file that stays incomplete
and unchanged for ``stuck_s`` (default ``max(60, 10 × settle_s)``) is given up
on: it is logged once (``folder_bad_file``) and offered alone as a *bad
bracket* (:attr:`FolderBracket.error` set, no exposure times) so the caller
reports it and calls :meth:`FolderSource.processed`, which moves it aside like
any other.

*Shots.* Ready files are read for their exposure time and EXIF capture time
(DateTimeOriginal 0x9003, else DateTime 0x0132, else mtime; RAW files by their
tags).  Files with the same name stem (case-insensitive), the same exposure
and capture times within ``gap_s`` are one *shot* — a camera in RAW+JPEG mode
writes ``IMG_0001.DNG`` and ``IMG_0001.JPG``.

*Brackets.* Shots ordered by capture time are cut into brackets where the gap
to the previous shot exceeds ``gap_s`` or where an exposure time repeats (a new
bracket sequence started); a bracket must hold at least two distinct
exposures.  Each bracket uses one kind of file (``raw``, ``tiff``, ``png``,
``jpeg``): the first kind in the preference order (``prefer``; default
``raw,tiff,png,jpeg`` — the linear 16-bit path first) that every shot has,
else the kind most shots have (shots without it give no frame).  The shots'
other files are the bracket's :attr:`~FolderBracket.companions`: claimed,
released and moved with it, never offered in another bracket.  A bracket is
held back while it is younger than ``gap_s`` (the newest one) or while an image
file that is not ready yet (being written, too fresh, incomplete) has an mtime
from ``gap_s`` before its first file on (the newest bracket) or within ``gap_s``
of its files (older ones): a bracket still arriving is not cut short. Settled
files that form no bracket (a single exposure with no other shot within
``gap_s``, e.g. a manual bracket whose shots are 15 s apart under the default
2 s) are logged once (``folder_lone_shot``, with the distance to the nearest
shot) and left where they are, so a restart with a larger ``gap=`` takes them.

*Handled files* are known by (path, size, mtime_ns, inode), so a new file
reusing a name (camera counter wrapped, card swapped) is a new file.  With
``move=1`` (default) they are moved to ``PATH/processed/`` under a name that is
free there (``IMG_0001.JPG``, else ``IMG_0001-1.JPG``, ``IMG_0001-2.JPG`` …;
never overwriting: a hard link then unlink, or an exclusively created
placeholder replaced by a rename where hard links are not possible) and
forgotten once moved; with ``move=0`` they are kept and remembered while they
are in the folder unchanged (for the life of this object: a restarted daemon
with ``move=0`` sees kept files again).  Everything remembered is pruned to the
files present on each scan, so the memory is bounded by the folder's content.
A bracket being worked on is *claimed* (:meth:`FolderSource.claim`): it is not
offered again, and :meth:`FolderSource.release` puts it back (e.g. discarded at
shutdown, so the next run merges it).

URI: ``folder:///PATH?move=0|1&settle=S&gap=S&stuck=S&prefer=K[,K…]&make=M&model=M&serial=S``
(``prefer``: kinds from ``raw``, ``tiff``, ``png``, ``jpeg`` — also ``dng``,
``tif``, ``jpg`` — tried first, the rest follow in the default order, e.g.
``prefer=jpeg`` for the camera's JPEGs; the last three name the camera for the
calibration store and output names; default ``folder``, the folder's name,
``0``).
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import logging
import os
import shutil
import stat
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from urllib.parse import unquote, urlsplit

from capture.frames import FrameReadError, image_complete, read_frame
from capture.radiance_io import unlink_quietly
from capture.raw import RAW_SUFFIXES, RawDecodeError, is_raw_path, read_raw_metadata

__all__ = ["FolderSource", "FolderBracket", "capture_time", "file_kind", "KINDS"]

log = logging.getLogger("hdrcap.folder")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff", ".png") + RAW_SUFFIXES

#: File kinds, in the default preference order (linear 16-bit RAW first, 8-bit JPEG last).
KINDS = ("raw", "tiff", "png", "jpeg")
_KIND_ALIASES = {"dng": "raw", "tif": "tiff", "jpg": "jpeg"}

#: (path, size, mtime_ns, inode): one version of one file.
FileKey = tuple[Path, int, int, int]


def file_kind(path: str | os.PathLike[str]) -> str:
    """``raw``, ``tiff``, ``png`` or ``jpeg``, from the file name's suffix."""
    s = Path(path).suffix.lower()
    if s in RAW_SUFFIXES:
        return "raw"
    return {".tif": "tiff", ".tiff": "tiff", ".png": "png"}.get(s, "jpeg")


def parse_prefer(value: str) -> tuple[str, ...]:
    """``"jpeg"`` → ``("jpeg", "raw", "tiff", "png")``; ValueError for an unknown kind."""
    names = [_KIND_ALIASES.get(n, n) for n in (x.strip().lower() for x in value.split(",")) if n]
    if not names or any(n not in KINDS for n in names):
        raise ValueError(f"prefer={value!r}: kinds are {', '.join(KINDS)}")
    return tuple(dict.fromkeys([*names, *KINDS]))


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
    """One bracket: ``paths`` (one file per shot, one kind) with their exposure times.

    ``companions``: the shots' other files (e.g. the JPEGs of a RAW+JPEG bracket), handled with it.
    ``error``: set for a *bad bracket* — a file that cannot be used (``paths`` holds it, ``times_s`` is
    empty); report it and call :meth:`FolderSource.processed` to move it aside.
    """

    paths: list[Path]
    times_s: list[float]
    companions: list[Path] = field(default_factory=list)
    error: str | None = None
    keys: dict[Path, FileKey] = field(default_factory=dict, compare=False, repr=False)

    @property
    def files(self) -> list[Path]:
        """Every file the bracket stands for: its frames, then its companions."""
        return [*self.paths, *self.companions]


@dataclass
class _File:
    path: Path
    key: FileKey
    mtime: float
    captured: float
    exposure_s: float
    kind: str


def _same_exposure(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(a, b)


def _unique_move(src: Path, dest_dir: Path) -> Path:
    """Move ``src`` into ``dest_dir`` under its name or ``STEM-N.SUFFIX``, never replacing a file there."""
    dest_dir.mkdir(exist_ok=True)
    stem, suffix = src.stem, src.suffix
    use_link = True
    for n in itertools.count():
        cand = dest_dir / (src.name if n == 0 else f"{stem}-{n}{suffix}")
        if use_link:
            try:
                os.link(src, cand)  # atomic, fails if the name is taken
            except FileExistsError:
                continue
            except OSError as exc:
                if exc.errno == errno.ENOENT:
                    raise
                use_link = False  # no hard links here (FAT, some network shares, a mount point): reserve names
            else:
                try:
                    os.unlink(src)
                except OSError:
                    unlink_quietly(str(cand))  # the link, so the file is not in both places
                    raise
                return cand
        try:
            fd = os.open(cand, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)  # the name is ours now
        except FileExistsError:
            continue
        os.close(fd)
        try:
            try:
                os.replace(src, cand)  # replaces only our own empty placeholder
            except OSError as exc:
                if exc.errno != errno.EXDEV:
                    raise
                shutil.copy2(src, cand)
                os.unlink(src)
        except BaseException:
            unlink_quietly(str(cand))  # our placeholder (or a partial copy)
            raise
        return cand
    raise AssertionError("unreachable")  # pragma: no cover


class FolderSource:
    """Watches one folder and hands out complete brackets (see the module docstring)."""

    def __init__(self, folder: str | Path, move: bool = True, settle_s: float = 2.0, gap_s: float = 2.0,
                 stuck_s: float | None = None, prefer: str | tuple[str, ...] = KINDS) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FrameReadError(f"{self.folder}: not a folder")
        self.move, self.settle_s, self.gap_s = bool(move), float(settle_s), float(gap_s)
        self.stuck_s = max(60.0, 10 * self.settle_s) if stuck_s is None else float(stuck_s)
        self.prefer = parse_prefer(prefer) if isinstance(prefer, str) else parse_prefer(",".join(prefer))
        self._lock = threading.RLock()  # take() and done() run on different daemon threads
        self._seen: dict[Path, tuple[tuple[int, int, int], float]] = {}  # path → (size, mtime_ns, inode), since
        self._done: set[FileKey] = set()  # claimed, kept (move=0), or not movable: not offered while unchanged
        self._meta: dict[FileKey, tuple[float, float] | None] = {}  # → (capture time, exposure s)
        self._complete: dict[FileKey, bool] = {}
        self._reported: set[FileKey] = set()  # bad files already logged
        self.uri = f"folder://{self.folder}"
        self.names = ("folder", self.folder.name or "root", "0")

    @classmethod
    def from_uri(cls, uri: str) -> "FolderSource":
        from capture.cameras.uri import parse_options

        parts = urlsplit(uri)
        o = parse_options(parts.query, uri, {"move": lambda v: v not in ("0", "false", "no"), "settle": float,
                                             "gap": float, "stuck": float, "prefer": parse_prefer, "make": str,
                                             "model": str, "serial": str})
        src = cls(unquote(parts.netloc + parts.path), o.get("move", True), o.get("settle", 2.0), o.get("gap", 2.0),
                  o.get("stuck"), o.get("prefer", KINDS))  # type: ignore[arg-type]
        src.uri = uri
        src.names = (str(o.get("make", "folder")), str(o.get("model", src.folder.name or "root")),
                     str(o.get("serial", "0")))
        return src

    # -- claims ---------------------------------------------------------------------
    def _keys_of(self, bracket: FolderBracket) -> list[tuple[Path, FileKey | None]]:
        out = []
        for p in bracket.files:
            k = bracket.keys.get(p)
            if k is None:
                try:
                    st = p.stat()
                    k = (p, st.st_size, st.st_mtime_ns, st.st_ino)
                except OSError:
                    k = None
            out.append((p, k))
        return out

    def claim(self, bracket: FolderBracket) -> None:
        """Hold ``bracket``'s files (companions too) back from later scans while it is being processed."""
        with self._lock:
            self._done.update(k for _, k in self._keys_of(bracket) if k is not None)

    def release(self, bracket: FolderBracket) -> None:
        """Offer a claimed, unprocessed bracket again on the next scans."""
        with self._lock:
            for p, k in self._keys_of(bracket):
                self._done.discard(k)  # type: ignore[arg-type]
                self._seen.pop(p, None)

    def processed(self, bracket: FolderBracket) -> None:
        """The bracket is finished: move its files (companions too) aside, or remember them (``move=0``).

        Raises the first :class:`OSError` of a file that could not be moved, after trying the others; such a
        file is remembered instead, so it is not offered again while it stays unchanged.
        """
        first_error: OSError | None = None
        with self._lock:
            for p, k in self._keys_of(bracket):
                if not self.move:
                    if k is not None:
                        self._done.add(k)
                    continue
                try:
                    with contextlib.suppress(FileNotFoundError):  # gone already: forgotten as if moved
                        _unique_move(p, self.folder / "processed")
                except OSError as exc:
                    if k is not None:
                        self._done.add(k)
                    first_error = first_error or exc
                    continue
                if k is not None:  # moved away: forgotten (a new file of that name is a new file)
                    self._done.discard(k)
                    self._meta.pop(k, None)
                    self._complete.pop(k, None)
                    self._reported.discard(k)
                self._seen.pop(p, None)
        if first_error is not None:
            raise first_error

    # -- scanning -------------------------------------------------------------------
    def _is_complete(self, p: Path, key: FileKey) -> bool:
        ok = self._complete.get(key)
        if ok is None:
            ok = self._complete[key] = bool(image_complete(p))
        return ok

    def _scan(self, now: float) -> tuple[list[tuple[Path, FileKey, float]], list[float],
                                         list[tuple[Path, FileKey, float]]]:
        """(ready files, mtimes of files not ready yet, stuck files) — each ready/stuck one with its key and
        mtime (stuck: how long it has been unchanged); prunes what is remembered to the files present.

        An mtime later than the first scan that saw the file as it is counts as that scan's time.
        """
        ready, pending, stuck = [], [], []
        present: set[FileKey] = set()
        seen: dict[Path, tuple[tuple[int, int, int], float]] = {}
        for p in sorted(self.folder.iterdir()):
            if p.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            try:
                st = p.stat()
            except FileNotFoundError:  # removed since the listing
                continue
            if not stat.S_ISREG(st.st_mode):
                continue
            key: FileKey = (p, st.st_size, st.st_mtime_ns, st.st_ino)
            present.add(key)
            if key in self._done:
                continue
            sig = key[1:]
            prev = self._seen.get(p)
            stable = prev is not None and prev[0] == sig
            since = prev[1] if stable else now  # type: ignore[index]
            seen[p] = (sig, since)  # type: ignore[assignment]
            mtime = min(st.st_mtime, since)  # an mtime in the future (a skewed clock, a copy keeping it): since
            if stable and now - mtime >= self.settle_s:
                if self._is_complete(p, key):
                    ready.append((p, key, mtime))
                    continue
                if now - since >= self.stuck_s:
                    stuck.append((p, key, now - since))
                    continue
            pending.append(mtime)
        self._seen = seen
        self._done &= present
        self._reported &= present
        for cache in (self._meta, self._complete):
            for k in [k for k in cache if k not in present]:
                del cache[k]
        return ready, pending, stuck

    def ready_files(self, now: float | None = None) -> list[Path]:
        """The ready files (one scan: a file must look the same on two calls to be ready)."""
        with self._lock:
            return [p for p, _, _ in self._scan(time.time() if now is None else now)[0]]

    def _metadata(self, p: Path, key: FileKey) -> tuple[float, float] | None:
        if key not in self._meta:
            try:
                t = read_raw_metadata(p).exposure_s if is_raw_path(p) else read_frame(p).exif_exposure_s
                self._meta[key] = None if t is None else (capture_time(p), float(t))
            except (FrameReadError, RawDecodeError, OSError):
                self._meta[key] = None
        return self._meta[key]

    def _shots(self, files: list[_File]) -> list[list[_File]]:
        """Files of one shot (same stem, exposure, capture time within gap_s) together, in capture-time order."""
        shots: list[list[_File]] = []
        by_stem: dict[str, list[list[_File]]] = {}
        for f in sorted(files, key=lambda f: (f.captured, self.prefer.index(f.kind), f.path)):
            cands = by_stem.setdefault(f.path.stem.lower(), [])
            for s in cands:
                if (all(x.kind != f.kind for x in s) and _same_exposure(s[0].exposure_s, f.exposure_s)
                        and abs(f.captured - s[0].captured) <= self.gap_s):
                    s.append(f)
                    break
            else:
                cands.append([f])
                shots.append(cands[-1])
        return shots

    def _bracket(self, group: list[list[_File]]) -> FolderBracket | None:
        kinds = [{f.kind: f for f in shot} for shot in group]
        kind = next((k for k in self.prefer if all(k in s for s in kinds)), None)
        if kind is None:  # no kind every shot has: the one most have
            kind = max(self.prefer, key=lambda k: (sum(k in s for s in kinds), -self.prefer.index(k)))
        frames = [s[kind] for s in kinds if kind in s]
        if len(frames) < 2:
            return None
        companions = [f for shot in group for f in shot if f not in frames]
        return FolderBracket([f.path for f in frames], [f.exposure_s for f in frames], [f.path for f in companions],
                             keys={f.path: f.key for shot in group for f in shot})

    def brackets(self, now: float | None = None) -> list[FolderBracket]:
        """Bad brackets (files given up on), then complete brackets among the ready files.

        The caller then calls :meth:`processed` (or :meth:`claim` first).
        """
        now = time.time() if now is None else now
        with self._lock:
            ready, pending, stuck = self._scan(now)
            bad = []
            for p, key, idle in stuck:
                msg = (f"{p.name}: incomplete image file, unchanged for {idle:.0f} s "
                       f"(its writer stalled or gave up); set aside")
                if key not in self._reported:
                    self._reported.add(key)
                    log.warning(msg, extra={"event": "folder_bad_file", "fields": {"path": str(p)}})
                bad.append(FolderBracket([p], [], error=msg, keys={p: key}))
            files = []
            for p, key, mtime in ready:
                m = self._metadata(p, key)
                if m is not None:
                    files.append(_File(p, key, mtime, m[0], m[1], file_kind(p)))
            groups: list[list[list[_File]]] = []
            for shot in self._shots(files):
                g = groups[-1] if groups else None
                if (g is None or shot[0].captured - g[-1][0].captured > self.gap_s
                        or any(_same_exposure(shot[0].exposure_s, s[0].exposure_s) for s in g)):
                    groups.append([shot])
                else:
                    g.append(shot)
            out = []
            for i, g in enumerate(groups):
                newest = i == len(groups) - 1
                mt = [f.mtime for shot in g for f in shot]
                lo, hi = min(mt) - self.gap_s, max(mt) + self.gap_s
                if newest and now - max(mt) < self.gap_s:
                    continue  # may still be arriving
                if any(m >= lo and (newest or m <= hi) for m in pending):
                    continue  # a file of it may still be being written
                b = self._bracket(g)
                if b is not None:
                    out.append(b)
                elif not newest:
                    near = [g[0][0].captured - groups[i - 1][-1][0].captured] if i > 0 else []
                    near.append(groups[i + 1][0][0].captured - g[-1][0].captured)
                    self._report_lone(g, min(near))
            return bad + out

    def _report_lone(self, group: list[list[_File]], nearest_s: float) -> None:
        """Log once that these settled files form no bracket, and why; they stay where they are.

        One shot with no other within ``gap_s``: a larger ``gap=`` takes it. One shot with another
        within ``gap_s``: that one repeats an exposure time, which starts a new bracket (a retake).
        Several shots: no two of them have a file of one kind.
        """
        keys = [f.key for shot in group for f in shot]
        if all(k in self._reported for k in keys):
            return
        self._reported.update(keys)
        names = ", ".join(f.path.name for shot in group for f in shot)
        # capture_time reads EXIF's zone-less camera clock as local time: shown back as such
        when = f"captured {datetime.fromtimestamp(group[0][0].captured):%Y-%m-%d %H:%M:%S} camera clock"
        if len(group) > 1:
            kinds = ", ".join(sorted({f.kind for shot in group for f in shot}))
            msg = (f"{names}: {len(group)} exposures ({when}) but no two with a file of one kind ({kinds}), so no "
                   "bracket; left in the folder")
        elif nearest_s > self.gap_s:
            msg = (f"{names}: a single exposure, no other shot captured within gap={self.gap_s:g} s of it ({when}, "
                   f"the nearest other shot {nearest_s:.0f} s away), so no bracket; left in the folder (raise gap= "
                   "if the camera takes longer between the shots of a bracket)")
        else:
            msg = (f"{names}: a single exposure ({when}); the shots {nearest_s:.0f} s from it are another bracket "
                   "because an exposure time repeats (a retake, or a new bracket sequence), so no bracket; left in "
                   "the folder")
        log.warning(msg, extra={"event": "folder_lone_shot", "fields": {"paths": names}})
