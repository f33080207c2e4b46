"""Radiance map files: OpenEXR (OpenEXR package), Radiance RGBE and PFM (OpenCV).

Every writer goes through a temporary file in the destination folder that is
renamed into place (``os.replace``), so a crash or a full disk never leaves a
partial file under the final name.

* ``.exr``: scanline, lossless PIZ compression by default (wavelet + Huffman, the
  format's choice for noisy photographic data; ``compression`` picks another of
  :data:`EXR_COMPRESSIONS`), half float by default
  (``float32=True`` for full precision). Metadata goes into string attributes
  prefixed ``hdrcap:`` plus OpenEXR's standard ``owner``/``comments``.
  Reading opens the file with ``separate_channels=True`` (channels of
  different pixel types, e.g. half R/B and float G, cannot be coalesced into
  one array) and stacks R, G, B as float32, ignoring A; a file with only a
  Y channel reads as grey (Y in all three). Luminance/chroma files (Y, RY, BY,
  written by OpenEXR's RgbaOutputFile in its YC modes) are refused with an
  error: the Python binding does not decode them and no reference file from
  the library's own writer was at hand to check a conversion against.
* ``.hdr``: Radiance RGBE (Ward, "Real Pixels", Graphics Gems II 1991), run-length
  encoded by OpenCV, in strips of rows on a thread per core (:func:`write_rgbe`); RGBE keeps 8-bit mantissas, about 1 % relative precision.
  OpenCV decodes the pixels but ignores the header's ``EXPOSURE=`` and
  ``COLORCORR=`` lines; the reader parses the header text (up to the blank
  line before the resolution string) and divides by them, as the Radiance
  file format specifies: both are cumulative, true radiance = stored /
  (product of all EXPOSURE= values) / (per-channel product of all COLORCORR=
  values). The writer writes neither (OpenCV's header has no EXPOSURE= line),
  so stored = true.
* ``.pfm``: Portable Float Map, 32-bit float, written by OpenCV (scale line
  ``-1``: little endian, |scale| = 1). Grey ``Pf`` files read as grey in all
  three channels. The |scale| of the third header line has no authoritative
  definition (Netpbm's pfm(5) calls it the "scale factor" and notes that none
  of the PFM variants is authoritatively documented); hdrcap keeps OpenCV's
  reading, which *divides* the stored values by |scale| (a file with scale
  -2.0 reads at half its stored values), and its own files use |scale| = 1, so
  the question never arises for them.
"""

from __future__ import annotations

import math
import os
import tempfile
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import OpenEXR

from .cores import thread_count

FORMATS = (".exr", ".hdr", ".pfm")
_HALF_MAX = 65504.0
_HALF_MIN_NORMAL = 2.0**-14


#: OpenEXR compressions by the names ``output.exr_compression`` takes (those this OpenEXR offers). The
#: lossless ones: none, rle, zips, zip, piz, pxr24 (lossless on half float, 24-bit on float32), zstd,
#: htj2k32; b44, b44a, dwaa and dwab are lossy (DWA: a DCT, for archives only looked at, not measured).
EXR_COMPRESSIONS: dict[str, int] = {
    name: getattr(OpenEXR, f"{const}_COMPRESSION")
    for name, const in (("none", "NO"), ("rle", "RLE"), ("zips", "ZIPS"), ("zip", "ZIP"), ("piz", "PIZ"),
                        ("pxr24", "PXR24"), ("zstd", "ZSTD"), ("htj2k32", "HTJ2K32"), ("b44", "B44"),
                        ("b44a", "B44A"), ("dwaa", "DWAA"), ("dwab", "DWAB"))
    if hasattr(OpenEXR, f"{const}_COMPRESSION")
}
#: PIZ (wavelet + Huffman): of the lossless choices the smallest file of a merged photograph and, after
#: none and RLE (twice the size), the least CPU to write.
DEFAULT_EXR_COMPRESSION = "piz"


class RadianceFileError(Exception):
    """A radiance file cannot be written or read; the message names the file."""


def atomic_temp(path: Path) -> tuple[int, str]:
    """A temporary file beside ``path`` for an atomic write (fd, name).

    ``mkstemp`` creates files readable by the owner only; the file gets the
    permissions an ordinary ``open()`` would give (0666 less the umask), so
    outputs can be served or shared as usual.
    """
    path = Path(path)
    # Keep the extension last: OpenCV chooses the codec from it.
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
    except BaseException:
        os.close(fd)
        unlink_quietly(name)
        raise
    return fd, name


def _read_umask() -> int:
    # Read once at import: os.umask is process-wide, so toggling it later could race other threads.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _use_all_cores_for_exr() -> None:
    """Let OpenEXR compress and decompress on a worker pool of one thread per core.

    The library's default is no pool: a 12 MP half-float ZIP EXR took 1.41 s to
    write here on one core, 0.83 s with two (byte-identical file; PIZ gains alike). A count the
    application set before importing this module is left as it is.
    """
    if OpenEXR.global_thread_count() == 0:
        OpenEXR.set_global_thread_count(max(1, min(thread_count(), 16)))


_use_all_cores_for_exr()


#: Per-channel factor 1 for :func:`_to_half`'s multiply (OpenCV takes a four-element scalar).
_ONE = (1.0, 1.0, 1.0, 1.0)


def _to_half(rgb: np.ndarray) -> np.ndarray:
    """``rgb.astype(np.float16)``, bit for bit, by OpenCV: its conversion to CV_16F runs on the CPU's
    half-precision vector instructions (F16C: round to nearest even, as numpy) on OpenCV's threads, where
    numpy converts value by value in software on one thread (a 12 MP map: 0.18 s of CPU against 0.11).
    The multiply by exactly 1 changes no value (signed zeros, subnormals, infinities and NaN included)."""
    out = np.empty(rgb.shape, np.float16)
    cv2.multiply(rgb, _ONE, dst=out, dtype=cv2.CV_16F)
    return out


def os_reason(exc: BaseException) -> str:
    """The OS's words for an OSError ("Permission denied"), else the exception's text."""
    return (getattr(exc, "strerror", None) or str(exc)) if isinstance(exc, OSError) else str(exc)


def _fits_half(rgb: np.ndarray) -> bool:
    """Whether half float holds the map: its maximum at most 65504, and (on a sample of the pixels) at most
    1 % of the positive values below half's smallest normal number, 2^-14, where it keeps fewer bits and
    from 2^-25 on nothing (a map of long exposures, or of times given in the wrong unit)."""
    if not float(np.nanmax(rgb)) <= _HALF_MAX:
        return False
    flat = rgb.reshape(-1)
    sample = flat[:: max(1, flat.size // 100_000)]
    positive = np.count_nonzero(sample > 0)
    tiny = np.count_nonzero((sample > 0) & (sample < _HALF_MIN_NORMAL))
    return tiny <= 0.01 * positive


#: Rows per strip of :func:`write_rgbe`: enough work per call to keep every core busy, small enough that
#: the strips in flight (a BGR copy and its encoding each) cost a few MB, not a second map.
RGBE_STRIP_ROWS = 128


_strip_buffers = threading.local()


def _rgbe_strip(rgb: np.ndarray) -> tuple[np.ndarray, int, int]:
    """OpenCV's RGBE encoding of some rows: (the encoded bytes, end of the header before the resolution
    line, start of the run-length encoded scanlines after it). The BGR rows OpenCV wants go into one
    buffer per worker thread, reused strip after strip (a fresh array per strip is fresh memory the kernel
    must zero: a second map's worth of page faults over the whole file)."""
    shape = rgb.shape
    buf = getattr(_strip_buffers, "bgr", None)
    if buf is None or buf.shape[1:] != shape[1:] or buf.shape[0] < shape[0] or buf.dtype != rgb.dtype:
        buf = _strip_buffers.bgr = np.empty((max(shape[0], RGBE_STRIP_ROWS), *shape[1:]), rgb.dtype)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR, dst=buf[: shape[0]])
    ok, enc = cv2.imencode(".hdr", bgr)
    if not ok:
        raise ValueError("OpenCV could not encode the .hdr file")
    head = bytes(enc[:4096])
    head_end = head.find(b"\n\n")
    body = head.find(b"\n", head_end + 2) + 1  # after "-Y H +X W"
    if head_end < 0 or body <= 0:
        raise ValueError("OpenCV's .hdr encoding has no resolution line")
    return enc, head_end + 2, body


def write_rgbe(path: str | os.PathLike[str], rgb: np.ndarray) -> None:
    """Write an H×W×3 float32 RGB map as Radiance RGBE (``.hdr``), encoded by OpenCV in strips of rows
    on a thread per core.

    In the format's run-length encoding (Ward, "Real Pixels", Graphics Gems II 1991; the Radiance file
    format's "new" RLE) every scanline is coded on its own, so the scanlines of strips encoded apart and
    written in order under one header with the full resolution line are the file OpenCV writes for the
    whole map, byte for byte; OpenCV's encoder releases the GIL, so the strips run in parallel, and no
    second full-size copy (the BGR map OpenCV wants) is ever made. Strips are encoded at most two per
    worker ahead of the one being written, so the memory in flight stays a few strips.
    """
    h, w = rgb.shape[:2]
    strips = [(a, min(a + RGBE_STRIP_ROWS, h)) for a in range(0, h, RGBE_STRIP_ROWS)] or [(0, 0)]
    workers = max(1, min(thread_count(), 16, len(strips)))
    header = f"-Y {h} +X {w}\n".encode("ascii")

    def write(f, strip: tuple[np.ndarray, int, int]) -> None:
        enc, head_end, body = strip
        if f.tell() == 0:
            f.write(bytes(enc[:head_end]) + header)
        f.write(memoryview(enc.reshape(-1))[body:])

    with open(path, "wb") as f, ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        for a, b in strips:
            pending.append(pool.submit(_rgbe_strip, rgb[a:b]))
            if len(pending) > 2 * workers:
                write(f, pending.popleft().result())
        while pending:
            write(f, pending.popleft().result())


def stage_radiance(
    path: str | os.PathLike[str],
    radiance: np.ndarray,
    metadata: Mapping[str, object] | None = None,
    float32: bool = False,
    exr_attributes: Mapping[str, object] | None = None,
    compression: str = DEFAULT_EXR_COMPRESSION,
) -> str:
    """Encode a radiance map into a temporary file beside ``path``; returns the temporary's name.

    :func:`commit_staged` renames it into place (:func:`discard_staged` removes it), so several
    outputs of one command can be written first and then put in place together. Arguments and errors as
    :func:`write_radiance`; on an error nothing is left behind.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise RadianceFileError(f"{path}: unsupported output format '{ext}' (use .exr, .hdr or .pfm)")
    if compression not in EXR_COMPRESSIONS:
        raise ValueError(f"EXR compression {compression!r}: use one of {', '.join(EXR_COMPRESSIONS)}")
    if radiance.ndim != 3 or radiance.shape[2] != 3:
        raise RadianceFileError(f"{path}: radiance must be H×W×3, got {radiance.shape}")
    if not path.parent.is_dir():
        raise RadianceFileError(f"{path}: folder {path.parent} does not exist")
    rgb = np.ascontiguousarray(radiance, dtype=np.float32)
    tmp: str | None = None
    try:
        fd, tmp = atomic_temp(path)
        os.close(fd)
        if ext == ".exr":
            use_half = not float32 and _fits_half(rgb)
            header: dict[str, object] = {
                "compression": EXR_COMPRESSIONS[compression],
                "type": OpenEXR.scanlineimage,
            }
            for key, value in (metadata or {}).items():
                header[f"hdrcap:{key}"] = str(value)
            for key, value in (exr_attributes or {}).items():
                header[str(key)] = tuple(float(v) for v in value) if isinstance(value, (tuple, list)) else value
            pixels = _to_half(rgb) if use_half else rgb
            with OpenEXR.File(header, {"RGB": pixels}) as f:
                f.write(tmp)
        elif ext == ".hdr":
            write_rgbe(tmp, rgb)
        else:
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(tmp, bgr):
                raise RadianceFileError(f"{path}: OpenCV could not write the {ext} file")
        done, tmp = tmp, None
        return done
    except RadianceFileError:
        raise
    except OSError as exc:  # no permission, full disk ...: report, leave nothing behind
        raise RadianceFileError(f"{path}: cannot write ({os_reason(exc)})") from exc
    except Exception as exc:  # codec errors
        raise RadianceFileError(f"{path}: cannot write: {exc}") from exc
    finally:
        if tmp is not None:
            unlink_quietly(tmp)


def write_staged_together(stagers: Sequence[tuple[str | os.PathLike[str], Callable[[], str]]]) -> list[Path]:
    """Encode several outputs of one job at once, each on its own thread, then put them in place together.

    ``stagers`` are ``(final path, function returning its staged temporary)`` (:func:`stage_radiance`,
    :func:`capture.outputs.stage_preview`); the encoders (OpenEXR's and OpenCV's) release the GIL, so a
    preview's JPEG is encoded while the radiance map is. All or nothing: when one fails the others'
    temporaries are removed and the first failure (in the order given) is raised; else all are renamed
    into place (:func:`commit_staged`). Returns the final paths, in order.
    """
    with ThreadPoolExecutor(max_workers=max(1, len(stagers))) as pool:
        futures = [pool.submit(fn) for _, fn in stagers]
        outcomes = []
        for fut in futures:
            try:
                outcomes.append((fut.result(), None))
            except BaseException as exc:  # noqa: BLE001 - collected, the first one re-raised below
                outcomes.append((None, exc))
    staged = [(tmp, Path(p)) for (tmp, _), (p, _) in zip(outcomes, stagers) if tmp is not None]
    failure = next((exc for _, exc in outcomes if exc is not None), None)
    if failure is not None:
        discard_staged(staged)
        raise failure
    commit_staged(staged)
    return [p for _, p in staged]


def commit_staged(staged: Sequence[tuple[str, str | os.PathLike[str]]]) -> None:
    """Rename staged temporaries ``(temporary, final path)`` into place, in order.

    On a failure the temporaries not yet renamed are removed and a RadianceFileError names the final
    path and the OS's reason (files renamed before it stay: a rename within one folder fails only in
    rare cases, such as the folder being removed meanwhile).
    """
    for k, (tmp, final) in enumerate(staged):
        try:
            os.replace(tmp, final)
        except OSError as exc:
            discard_staged(staged[k:])
            raise RadianceFileError(f"{final}: cannot write ({os_reason(exc)})") from exc


def discard_staged(staged: Sequence[tuple[str, str | os.PathLike[str]]]) -> None:
    """Remove staged temporaries (see :func:`commit_staged`)."""
    for tmp, _ in staged:
        unlink_quietly(tmp)


def write_radiance(
    path: str | os.PathLike[str],
    radiance: np.ndarray,
    metadata: Mapping[str, object] | None = None,
    float32: bool = False,
    exr_attributes: Mapping[str, object] | None = None,
    compression: str = DEFAULT_EXR_COMPRESSION,
) -> Path:
    """Write an H×W×3 linear RGB radiance map atomically; the extension picks the format.

    ``compression`` names the EXR compression (:data:`EXR_COMPRESSIONS`, default PIZ); ignored for .hdr/.pfm.

    ``exr_attributes`` are standard OpenEXR header attributes written under
    their own names (e.g. ``whiteLuminance``: float, the luminance in cd/m² of
    RGB (1, 1, 1); ``chromaticities``: 8 floats); ignored for .hdr/.pfm.

    Half-float EXR cannot hold values above 65504, and keeps little of values below 2^-14 (nothing
    below 2^-25): such maps are written as float32 automatically rather than clipped or zeroed.

    Errors (unsupported extension, missing folder, no permission, full disk, codec) raise
    :class:`RadianceFileError` naming ``path`` (the OSError, if any, as its cause); no file is left.
    """
    path = Path(path)
    tmp = stage_radiance(path, radiance, metadata, float32=float32, exr_attributes=exr_attributes,
                         compression=compression)
    commit_staged([(tmp, path)])
    return path


def read_radiance(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, str]]:
    """Read an .exr/.hdr/.pfm radiance map as H×W×3 float32 RGB plus its hdrcap metadata."""
    path = Path(path)
    ext = path.suffix.lower()
    if not path.is_file():
        raise RadianceFileError(f"{path}: no such file")
    if ext == ".exr":
        try:
            with OpenEXR.File(str(path), separate_channels=True) as f:
                header = f.header()
                meta = {k[len("hdrcap:"):]: str(v) for k, v in header.items() if k.startswith("hdrcap:")}
                rgb = _exr_rgb(path, f.channels())
        except RadianceFileError:
            raise
        except Exception as exc:
            raise RadianceFileError(f"{path}: not a readable OpenEXR file: {exc}") from exc
        return rgb, meta
    if ext == ".pfm":
        # IMREAD_UNCHANGED: with IMREAD_COLOR OpenCV 5.1 fails on grey "Pf" files ("Internal imread issue").
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise RadianceFileError(f"{path}: not a readable .pfm file")
        img = img.astype(np.float32, copy=False)
        if img.ndim == 2:
            return np.ascontiguousarray(np.repeat(img[..., None], 3, axis=2)), {}
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)), {}
    if ext == ".hdr":
        img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
        if img is None:
            img = _read_rgbe_with_leading_lines(path)
        if img is None:
            raise RadianceFileError(f"{path}: not a readable .hdr file")
        rgb = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_BGR2RGB)
        divisor = _rgbe_header_divisor(path)
        if np.any(divisor != 1.0):
            rgb /= divisor
        return np.ascontiguousarray(rgb), {}
    raise RadianceFileError(f"{path}: unsupported radiance format '{ext}' (use .exr, .hdr or .pfm)")


def _exr_rgb(path: Path, channels: Mapping[str, object]) -> np.ndarray:
    """H×W×3 float32 RGB from an OpenEXR file's channels (separate R, G, B; A ignored; Y as grey).

    Coalesced "RGB"/"RGBA" entries (what the binding returns without ``separate_channels``) are
    accepted too.
    """
    names = set(channels)
    if "RY" in names or "BY" in names:
        raise RadianceFileError(
            f"{path}: luminance/chroma EXR (Y, RY, BY channels) not supported; convert it to RGB first"
        )

    def pixels(name: str) -> np.ndarray:
        return np.asarray(channels[name].pixels)  # type: ignore[attr-defined]

    if {"R", "G", "B"} <= names:
        planes = [pixels(c) for c in "RGB"]
        if not all(p.ndim == 2 and p.shape == planes[0].shape for p in planes):
            raise RadianceFileError(
                f"{path}: R, G, B channels differ in size ({', '.join(str(p.shape) for p in planes)})"
            )
        rgb = np.empty((*planes[0].shape, 3), np.float32)
        for i, plane in enumerate(planes):
            rgb[..., i] = plane
        return rgb
    for packed in ("RGB", "RGBA"):
        if packed in names:
            return np.ascontiguousarray(pixels(packed)[..., :3], dtype=np.float32)
    if "Y" in names:
        y = pixels("Y").astype(np.float32)
        return np.ascontiguousarray(np.repeat(y[..., None], 3, axis=2))
    raise RadianceFileError(f"{path}: no R, G, B or Y channels ({', '.join(sorted(names))})")


_RGBE_HEADER_LIMIT = 1 << 20


def _rgbe_header_divisor(path: Path) -> np.ndarray:
    """Per-channel (R, G, B) product of a Radiance header's EXPOSURE= and COLORCORR= values.

    The header is the text from the file's start (lines before ``#?RADIANCE`` included, see
    :func:`_read_rgbe_with_leading_lines`) to the first empty line; both variables are cumulative
    (Radiance file format, "Radiance Picture Format"). A value that is not a positive finite number
    is an error naming the file.
    """
    divisor = np.ones(3, np.float32)
    size = 0
    with open(path, "rb") as f:
        while size < _RGBE_HEADER_LIMIT:
            raw = f.readline(_RGBE_HEADER_LIMIT - size)
            size += len(raw)
            line = raw.rstrip(b"\r\n")
            if not line:
                break
            if line.startswith(b"EXPOSURE="):
                values = _header_numbers(path, line, 1)
                divisor *= np.float32(values[0])
            elif line.startswith(b"COLORCORR="):
                divisor *= np.asarray(_header_numbers(path, line, 3), np.float32)
    return divisor


def _header_numbers(path: Path, line: bytes, count: int) -> list[float]:
    text = line.decode("latin-1")
    try:
        values = [float(v) for v in text.split("=", 1)[1].split()]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) and v > 0 for v in values):
        raise RadianceFileError(f"{path}: bad Radiance header line {text!r} (want {count} positive number(s))")
    return values


def _read_rgbe_with_leading_lines(path: Path) -> np.ndarray | None:
    """Radiance files whose header has lines (e.g. ``VIEW=``) before ``#?RADIANCE``.

    The format's readers in practice accept them; OpenCV's does not. Move the
    magic line to the front in a temporary copy and let OpenCV decode it.
    """
    data = path.read_bytes()
    magic = None
    for candidate in (b"#?RADIANCE\n", b"#?RGBE\n"):
        if candidate in data[:4096]:
            magic = candidate
            break
    if magic is None:
        return None
    head, _, rest = data.partition(magic)
    if b"\n\n" not in rest and b"\n\n" not in head + rest:
        return None
    fixed = magic + head + rest
    fd, tmp = tempfile.mkstemp(suffix=".hdr")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(fixed)
        return cv2.imread(tmp, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
    finally:
        unlink_quietly(tmp)


def unlink_quietly(p: str) -> None:
    """Remove a file; a file already gone, or one that cannot be removed, is no error."""
    try:
        os.unlink(p)
    except OSError:
        pass
