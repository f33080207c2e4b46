"""Reading bracket frames from files: 8/16-bit PNG, TIFF and JPEG, RAW, and their EXIF exposure.

Pixels are decoded by OpenCV (``IMREAD_UNCHANGED``, so 16-bit stays 16-bit),
returned as H×W×3 RGB (grey frames are replicated to three channels, alpha is
dropped). The exposure time comes from EXIF ExposureTime (tag 0x829A in the
Exif IFD, CIPA DC-008 / JEITA CP-3451), read with Pillow.
RAW files (:data:`capture.raw.RAW_SUFFIXES`, chosen by the file name) are
decoded by :func:`capture.raw.decode_raw` to linear 16-bit camera RGB, with
the exposure time, ISO, f-number and camera from their TIFF/EXIF tags or LibRaw.

Truncated files (:func:`image_complete`) are refused before they are decoded, and a bracket must not
mix grey and colour frames, sizes or bit depths; every error names the frame.
"""

from __future__ import annotations

import io
import math
import os
import re
import struct
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from capture.cores import thread_count
from capture.exif import ExifTypeError, exposure_time
from capture.limits import pixels_refused
from capture.orientation import EXIF_ORIENTATION, ORIENTATION_NAMES, apply_orientation, orientation_of
from capture.raw import RawDecodeError, decode_raw, is_raw_path
from merge_cl.merge_plan import MAX_FRAMES

EXIF_IFD = 0x8769
EXIF_EXPOSURE_TIME = 0x829A
EXIF_ISO = 0x8827
EXIF_FNUMBER = 0x829D
TIFF_MAKE = 0x010F
TIFF_MODEL = 0x0110
EXIF_BODY_SERIAL = 0xA431


class FrameReadError(Exception):
    """A frame file cannot be used; the message names the file and the problem."""


_JPEG_SOI = b"\xff\xd8"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGIC = (b"II*\x00", b"MM\x00*")
_TIFF_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 13: 4, 16: 8, 17: 8, 18: 8}
_TIFF_STRIPS = ((273, 279), (324, 325))  # (StripOffsets, StripByteCounts), (TileOffsets, TileByteCounts)
# In entropy-coded JPEG data a 0xFF byte is followed by 0x00 (stuffing), 0xD0-0xD7 (restart) or more 0xFF
# (fill); anything else is the next marker.
_JPEG_NEXT_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


def image_complete(path: str | os.PathLike[str]) -> bool:
    """Whether an image file is whole: it exists, is not empty, and is not cut off before its end.

    * JPEG (starts ``FF D8``): the marker segments and entropy-coded scans are followed from the start
      up to the end-of-image marker ``FF D9``; a file that ends before it is incomplete. Bytes after the
      marker (zero padding, maker trailers, the video of a "motion photo", a second MPO image) are allowed.
      libjpeg decodes a cut-off JPEG with only a warning and grey fill, so this check is what refuses it.
    * PNG (the 8-byte signature): the chunks are followed (lengths only, no decoding) up to ``IEND``.
    * TIFF (``II*\0``/``MM\0*``, also TIFF-based RAW such as DNG, CR2, NEF): the first image directory,
      the tag values it points to and every strip or tile it lists must lie inside the file.
    * A file shorter than one of these signatures but matching its start is incomplete too.
    * Anything else (other RAW formats, unknown data): only "a regular file, readable, not empty" is checked.

    Never raises: a missing, unreadable or malformed file is not complete. Cost: reading the file's
    structure (a JPEG is read once through, a PNG only its chunk headers), no pixel decoding.
    :func:`read_frame` uses it to refuse truncated frames; a folder watcher can use it to tell a file that
    is still being written from a finished one.
    """
    return _incomplete_reason(Path(path)) is None


def _incomplete_reason(path: Path) -> str | None:
    """Why ``path`` is not a complete image (see :func:`image_complete`), or None when it is."""
    try:
        with open(path, "rb") as f:
            return _stream_incomplete(f, os.fstat(f.fileno()).st_size)
    except OSError as exc:
        return f"cannot read: {exc.strerror or exc}"


def _stream_incomplete(f: BinaryIO, size: int) -> str | None:
    """:func:`_incomplete_reason` of an open file (or the bytes already read, as ``io.BytesIO``)."""
    try:
        if size == 0:
            return "empty file"
        head = f.read(16)
        for magic, kind in ((_JPEG_SOI + b"\xff", "JPEG"), (_PNG_SIGNATURE, "PNG"), (b"II*\x00", "TIFF"),
                            (b"MM\x00*", "TIFF")):
            if len(head) < len(magic) and magic.startswith(head):
                return f"truncated {kind} (only {size} bytes)"
        if head.startswith(_JPEG_SOI):
            f.seek(0)
            return _jpeg_incomplete(f.read())
        if head.startswith(_PNG_SIGNATURE):
            return _png_incomplete(f, size)
        if head[:4] in _TIFF_MAGIC:
            return _tiff_incomplete(f, size, "<" if head[:2] == b"II" else ">")
        return None
    except (OSError, struct.error) as exc:
        return f"cannot read: {getattr(exc, 'strerror', None) or exc}"


def _jpeg_incomplete(data: bytes) -> str | None:
    size, pos = len(data), 2
    truncated = f"truncated JPEG (it ends at byte {size} before the end-of-image marker FF D9)"
    while True:
        if pos + 2 > size:
            return truncated
        if data[pos] != 0xFF:  # stray bytes between segments: libjpeg skips them to the next marker (a warning)
            nxt = data.find(b"\xff", pos)
            if nxt < 0:
                return truncated
            pos = nxt
            continue
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker == 0xD9:  # EOI
            return None
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, RSTn: no length
            pos += 2
            continue
        if pos + 4 > size:
            return truncated
        seg_end = pos + 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
        if seg_end > size:
            return truncated
        if marker == 0xDA:  # SOS: entropy-coded data up to the next marker
            m = _JPEG_NEXT_MARKER.search(data, seg_end)
            if m is None:
                return truncated
            pos = m.start()
        else:
            pos = seg_end


def _png_incomplete(f, size: int) -> str | None:
    pos = 8
    while True:
        if pos + 8 > size:
            return f"truncated PNG (it ends at byte {size} before the IEND chunk)"
        f.seek(pos)
        length, ctype = struct.unpack(">I4s", f.read(8))
        if not ctype.isalpha():
            return f"not a readable image (corrupt PNG: no chunk type at byte {pos + 4})"
        end = pos + 12 + length
        if end > size:
            return f"truncated PNG (its {ctype.decode('latin-1')!r} chunk at byte {pos} runs past the end, {size} bytes)"
        if ctype == b"IEND":
            return None
        pos = end


_TIFF_MAX_IFDS = 64  # directories followed per file (IFD chain and SubIFDs), against loops in a corrupt file
_TIFF_SUBIFDS = 330


def _tiff_incomplete(f, size: int, bo: str) -> str | None:
    """Every image directory of a classic TIFF -- the IFD chain from IFD0 and the SubIFDs (tag 330) where
    camera RAW files (DNG, NEF, CR2) keep the full image behind a thumbnail -- and the tag values, strips
    and tiles they list must lie inside the file (at most :data:`_TIFF_MAX_IFDS` directories)."""
    f.seek(4)
    (first,) = struct.unpack(bo + "I", f.read(4))
    todo, seen = [first], set()
    while todo and len(seen) < _TIFF_MAX_IFDS:
        ifd = todo.pop(0)
        if ifd == 0 or ifd in seen:
            continue
        seen.add(ifd)
        why, nxt, subs = _tiff_ifd_incomplete(f, size, bo, ifd)
        if why:
            return why
        todo += [nxt, *subs]
    return None


def _tiff_ifd_incomplete(f, size: int, bo: str, ifd: int) -> tuple[str | None, int, list[int]]:
    """(why one IFD is incomplete or None, the next IFD's offset, its SubIFD offsets)."""
    if ifd < 8 or ifd + 2 > size:
        return f"truncated TIFF (its image directory at byte {ifd} is beyond the end, {size} bytes)", 0, []
    f.seek(ifd)
    (count,) = struct.unpack(bo + "H", f.read(2))
    if ifd + 2 + 12 * count + 4 > size:
        return f"truncated TIFF (its image directory at byte {ifd} runs past the end, {size} bytes)", 0, []
    entries = {}
    for _ in range(count):
        tag, typ, n, value = struct.unpack(bo + "HHI4s", f.read(12))
        entries[tag] = (typ, n, value)
        width = _TIFF_TYPE_SIZES.get(typ, 0) * n
        if width > 4:  # the values lie elsewhere in the file
            (off,) = struct.unpack(bo + "I", value)
            if off + width > size:
                return (f"truncated TIFF (the values of its tag {tag} end at byte {off + width}, the file has {size})",
                        0, [])
    (nxt,) = struct.unpack(bo + "I", f.read(4))

    def values(tag: int) -> list[int] | None:
        if tag not in entries:
            return None
        typ, n, raw = entries[tag]
        fmt = {3: "H", 4: "I", 13: "I", 16: "Q"}.get(typ)
        if fmt is None:
            return None
        width = struct.calcsize(fmt)
        if n * width <= 4:
            data = raw[: n * width]
        else:
            (off,) = struct.unpack(bo + "I", raw)
            if off + n * width > size:
                return [size + 1]  # the array itself lies past the end
            f.seek(off)
            data = f.read(n * width)
        return list(struct.unpack(bo + fmt * n, data))

    for off_tag, len_tag in _TIFF_STRIPS:
        offsets, lengths = values(off_tag), values(len_tag)
        if offsets is None or lengths is None:
            continue
        end = max((o + n for o, n in zip(offsets, lengths)), default=0)
        if max(offsets, default=0) > size or end > size:
            return f"truncated TIFF (its image data ends at byte {max(end, max(offsets))}, the file has {size})", 0, []
    return None, nxt, values(_TIFF_SUBIFDS) or []


@dataclass(frozen=True)
class FileFrame:
    """A frame read from a file."""

    path: Path
    pixels: np.ndarray  # H×W×3 RGB, uint8 or uint16
    exif_exposure_s: float | None
    make: str | None = None
    model: str | None = None
    serial: str | None = None
    iso: float | None = None
    f_number: float | None = None
    grey: bool = False  # the file holds one grey channel (replicated to RGB in ``pixels``)
    jpeg: bool = False  # lossy JPEG coding (blur and ringing around clipped areas: calib.sampling.sample_pairs)
    orientation: int = 1  # EXIF orientation, already applied to ``pixels`` (capture.orientation)


_PNG_TEXT_CHUNKS = (b"tEXt", b"zTXt", b"iTXt")


def _png_exif_chunk(data: bytes) -> bytes | None:
    """The payload of a PNG's ``eXIf`` chunk (PNG 3rd edition, 11.3.3.8), b"" when it has none; None when
    it has text chunks, where some writers keep EXIF instead (ImageMagick's ``Raw profile type exif``),
    or its chunks do not parse: Pillow reads those. Pillow's own ``getexif`` decodes the whole image to
    reach chunks after the image data (as much time as the decode itself for a 12 MP frame); walking the
    chunk headers costs microseconds."""
    pos, size, found = 8, len(data), b""
    while pos + 8 <= size:
        length, ctype = struct.unpack_from(">I4s", data, pos)
        if ctype in _PNG_TEXT_CHUNKS or pos + 12 + length > size:
            return None
        if ctype == b"eXIf":
            found = data[pos + 8:pos + 8 + length]
        if ctype == b"IEND":
            return found
        pos += 12 + length
    return None


def _exif(path: Path | BinaryIO) -> dict[str, object]:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow is a dependency
        return {}
    chunk = None
    if isinstance(path, io.BytesIO) and path.getbuffer()[:8] == _PNG_SIGNATURE:
        chunk = _png_exif_chunk(path.getvalue())
    try:
        if chunk is not None:
            ex = Image.Exif()
            if chunk:
                ex.load(chunk)
            sub = ex.get_ifd(EXIF_IFD)
        else:
            with Image.open(path) as im:
                ex = im.getexif()
                sub = ex.get_ifd(EXIF_IFD)
    except Exception:
        return {}

    def num(v: object) -> float | None:
        try:
            f = float(v)  # IFDRational and ints both convert
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return f if math.isfinite(f) and f > 0 else None

    def text(v: object) -> str | None:
        return str(v).strip("\x00 ").strip() or None if v is not None else None

    iso = sub.get(EXIF_ISO)
    if isinstance(iso, (tuple, list)):
        iso = iso[0] if iso else None
    return {
        "exposure": exposure_time(sub.get(EXIF_EXPOSURE_TIME)),  # ExifTypeError: not one RATIONAL
        "iso": num(iso),
        "fnumber": num(sub.get(EXIF_FNUMBER)),
        "make": text(ex.get(TIFF_MAKE)),
        "model": text(ex.get(TIFF_MODEL)),
        "serial": text(sub.get(EXIF_BODY_SERIAL)),
        "orientation": orientation_of(ex.get(EXIF_ORIENTATION)),
    }


#: imdecode flags that decode an 8-bit three-component JPEG straight to RGB (libjpeg's own output order:
#: no BGR frame and no second pass over it), with the pixels as stored, like ``IMREAD_UNCHANGED`` (no
#: EXIF rotation); None with an OpenCV older than 4.11, which has no RGB decoding.
_RGB_JPEG = (cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION) if hasattr(cv2, "IMREAD_COLOR_RGB") else None
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # SOF0..SOF15 less DHT, JPG, DAC


def _jpeg_frame_header(data: bytes) -> tuple[int, int] | None:
    """(sample precision, number of components) of a JPEG's frame header (the SOFn segment, ITU-T T.81
    B.2.2), or None when the segments before the first scan hold none."""
    pos, size = 2, len(data)
    while pos + 4 <= size and data[pos] == 0xFF:
        marker = data[pos + 1]
        if marker == 0xFF:
            pos += 1
            continue
        if marker in _JPEG_SOF:
            return (data[pos + 4], data[pos + 9]) if pos + 10 <= size else None
        if marker == 0xDA:  # start of scan: no frame header before it
            return None
        pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return None


def read_frame(path: str | os.PathLike[str]) -> FileFrame:
    """Read one frame (PNG/TIFF/JPEG, 8 or 16 bit, or RAW → linear 16 bit) as RGB with its EXIF exposure."""
    path = Path(path)
    if not path.is_file():
        raise FrameReadError(f"{path}: no such file" if not path.exists() else f"{path}: not a regular file")
    if is_raw_path(path):  # LibRaw refuses damaged files itself (capture.raw names them)
        return _read_raw_frame(path)
    # libjpeg decodes a cut-off JPEG with a warning on stderr and grey fill: refuse it before decoding
    # (the file is read once: checked and decoded from the same bytes)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameReadError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return frame_from_bytes(path, data)


def frame_from_bytes(path: str | os.PathLike[str], data: bytes, label: str | None = None) -> FileFrame:
    """:func:`read_frame` of a file's bytes already read (``path`` gives the name and, for RAW, the kind;
    ``label``, default ``path``, names the file in errors: a URL the bytes came from)."""
    path = Path(path)
    label = str(path) if label is None else label
    if is_raw_path(path):
        try:
            raw = decode_raw(data, label)
        except RawDecodeError as exc:
            raise FrameReadError(str(exc)) from None
        return _raw_frame(path, raw)
    reason = _stream_incomplete(io.BytesIO(data), len(data)) or _refused(data)
    if reason is not None:
        raise FrameReadError(f"{label}: {reason}")
    jpeg = data.startswith(_JPEG_SOI)
    flags = _RGB_JPEG if jpeg and _RGB_JPEG is not None and _jpeg_frame_header(data) == (8, 3) else cv2.IMREAD_UNCHANGED
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    except cv2.error as exc:  # OpenCV's own limits (CV_IO_MAX_IMAGE_PIXELS) on a format without a header check
        raise FrameReadError(f"{label}: not decodable ({str(exc).strip().splitlines()[-1]})") from None
    if img is None:
        raise FrameReadError(f"{label}: not a readable image (PNG, TIFF or JPEG expected)")
    if img.dtype not in (np.uint8, np.uint16):
        raise FrameReadError(f"{label}: {img.dtype} pixels; frames must be 8- or 16-bit integers")
    grey = img.ndim == 2 or img.shape[2] == 1
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        rgb = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 3:
        rgb = img if flags == _RGB_JPEG else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.shape[2] == 4:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        raise FrameReadError(f"{label}: {img.shape[2]} channels; expected grey, RGB or RGBA")
    try:
        ex = _exif(io.BytesIO(data))  # the bytes already read, not the file again
    except ExifTypeError as exc:
        raise FrameReadError(f"{label}: {exc}") from None
    orientation = int(ex.get("orientation", 1))  # type: ignore[call-overload]
    return FileFrame(
        path=path,
        pixels=apply_orientation(rgb, orientation),
        exif_exposure_s=ex.get("exposure"),  # type: ignore[arg-type]
        make=ex.get("make"),  # type: ignore[arg-type]
        model=ex.get("model"),  # type: ignore[arg-type]
        serial=ex.get("serial"),  # type: ignore[arg-type]
        iso=ex.get("iso"),  # type: ignore[arg-type]
        f_number=ex.get("fnumber"),  # type: ignore[arg-type]
        grey=grey,
        jpeg=jpeg,
        orientation=orientation,
    )


def _refused(data: bytes) -> str | None:
    """Why :mod:`capture.limits` refuses to decode these bytes (a header claiming too many pixels), or None."""
    try:
        return pixels_refused(data)
    except ValueError as exc:  # HDRCAP_MAX_PIXELS itself is bad
        return str(exc)


def _read_raw_frame(path: Path) -> FileFrame:
    try:
        raw = decode_raw(path, str(path))
    except RawDecodeError as exc:
        raise FrameReadError(str(exc)) from None
    return _raw_frame(path, raw)


def _raw_frame(path: Path, raw) -> FileFrame:
    m = raw.metadata
    return FileFrame(path=path, pixels=raw.pixels, exif_exposure_s=m.exposure_s, make=m.make, model=m.model,
                     serial=m.serial, iso=m.iso, f_number=m.f_number)


def check_frame_count(paths: Sequence[object], min_frames: int = 2, max_frames: int = MAX_FRAMES) -> None:
    """FrameReadError unless a bracket of ``len(paths)`` frames is between ``min_frames`` and ``max_frames``."""
    if len(paths) > max_frames:
        raise FrameReadError(f"{len(paths)} frames given; a bracket takes at most {max_frames} frames "
                             f"(refused before reading any)")
    if len(paths) < min_frames:
        raise FrameReadError(
            f"{len(paths)} frame given; a bracket needs at least {min_frames} frames"
            if len(paths) == 1
            else f"a bracket needs at least {min_frames} frames, got {len(paths)}"
        )


def read_bracket_files(paths: Sequence[str | os.PathLike[str]], min_frames: int = 2,
                       max_frames: int = MAX_FRAMES, blobs: Sequence[bytes] | None = None,
                       labels: Sequence[str] | None = None) -> list[FileFrame]:
    """Read several frames and check they form a bracket (count, size, bit depth).

    At most ``max_frames`` (the merge's :data:`merge_cl.merge_plan.MAX_FRAMES`): the count is checked before any
    file is read, so a thousand frames cost nothing before they are refused. ``blobs``: the files' bytes
    already read (:func:`frame_from_bytes`, ``labels`` naming them in errors), decoded instead of the files.
    """
    return start_reading(paths, min_frames, max_frames, blobs, labels)()


def start_reading(paths: Sequence[str | os.PathLike[str]], min_frames: int = 2,
                  max_frames: int = MAX_FRAMES, blobs: Sequence[bytes] | None = None,
                  labels: Sequence[str] | None = None) -> Callable[[], list[FileFrame]]:
    """:func:`read_bracket_files` begun: the count is checked now, the frames decode on a thread per core
    while the caller goes on (OpenCV's and LibRaw's decoders release the GIL, so a command imports and
    starts OpenCL meanwhile); the function returned waits for them and checks the bracket, raising the
    first frame's error in the order given."""
    check_frame_count(paths, min_frames, max_frames)
    names = list(labels) if labels is not None else [None] * len(paths)

    def decode(i: int) -> FileFrame:
        return read_frame(paths[i]) if blobs is None else frame_from_bytes(paths[i], blobs[i], names[i])

    workers = min(len(paths), thread_count())
    if workers <= 1:
        frames = [decode(i) for i in range(len(paths))]
        return lambda: _check_bracket(frames)
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="hdrcap-decode")
    futures = [pool.submit(decode, i) for i in range(len(paths))]
    pool.shutdown(wait=False)  # the workers end once the last frame is decoded

    def finish() -> list[FileFrame]:
        return _check_bracket([f.result() for f in futures])

    return finish


def _check_bracket(frames: list[FileFrame]) -> list[FileFrame]:
    """The frames of a bracket, refused (FrameReadError naming a frame) when they mix grey and colour,
    orientations, sizes or bit depths."""
    first = frames[0]
    if any(f.grey for f in frames) and not all(f.grey for f in frames):
        # name the frame of the minority kind (the first frame's kind wins a tie)
        n_grey = sum(f.grey for f in frames)
        odd_grey = n_grey < len(frames) - n_grey or (2 * n_grey == len(frames) and not first.grey)
        odd = next(f for f in frames if f.grey == odd_grey)
        other = next(f for f in frames if f.grey != odd_grey)
        raise FrameReadError(
            f"{odd.path}: {'greyscale' if odd.grey else 'colour'}, but {other.path.name} is "
            f"{'greyscale' if other.grey else 'colour'}; all frames of a bracket must have the same channels"
        )
    check_orientations(frames)
    for f in frames[1:]:
        if f.pixels.shape != first.pixels.shape:
            h0, w0 = first.pixels.shape[:2]
            h, w = f.pixels.shape[:2]
            raise FrameReadError(f"{f.path}: size {w}×{h} differs from {first.path.name}'s {w0}×{h0}")
        if f.pixels.dtype != first.pixels.dtype:
            raise FrameReadError(
                f"{f.path}: {f.pixels.dtype.itemsize * 8}-bit, but {first.path.name} is "
                f"{first.pixels.dtype.itemsize * 8}-bit; all frames must have one bit depth"
            )
    return frames


def check_orientations(frames: Sequence[FileFrame]) -> None:
    """Refuse a bracket whose frames carry different EXIF orientations (one-line FrameReadError naming a frame).

    Each frame is already turned as its own tag says, so their pixels would line up; but a bracket shot
    from one position has one orientation, and frames that disagree were turned by different hands (an
    editor that rewrote some files): which way the scene is up is then a guess.
    """
    first = frames[0]
    for f in frames[1:]:
        if f.orientation != first.orientation:
            raise FrameReadError(
                f"{f.path}: EXIF orientation {f.orientation} ({ORIENTATION_NAMES[f.orientation]}), but "
                f"{first.path.name} has {first.orientation} ({ORIENTATION_NAMES[first.orientation]}); "
                "all frames of a bracket must share one orientation")


#: Exposure times a float32 merge can take (seconds): the merge divides relative exposures (which a
#: recovered response spreads over about the bracket's span) by the time, and the map must stay within
#: float32's range with room to spare -- with these bounds and :data:`MAX_SPAN_STOPS` every value lies
#: within 1e±20 (float32: 1.2e-38 .. 3.4e38).
MIN_EXPOSURE_S = 1e-8
MAX_EXPOSURE_S = 1e8
#: Widest bracket (longest / shortest time, in stops) that is merged.
MAX_SPAN_STOPS = 40


def check_times(times_s: Sequence[float], names: Sequence[str], source: str | None = None) -> np.ndarray:
    """Validate exposure times: positive, finite, no duplicates, within what a float32 merge can hold.

    Errors name the frame, and ``source`` (e.g. ``"--times"`` or ``"EXIF"``) where the times came from.
    Times outside :data:`MIN_EXPOSURE_S` .. :data:`MAX_EXPOSURE_S`, or a bracket wider than
    :data:`MAX_SPAN_STOPS`, are refused: their merge would under- or overflow float32 (a map of zeros
    or infinities).
    """
    times = np.asarray(times_s, dtype=np.float64)
    src = f" (from {source})" if source else ""
    for t, n in zip(times, names):
        if not math.isfinite(t) or t <= 0:
            raise FrameReadError(f"{n}: exposure time {t} s{src} is not positive")
        if not MIN_EXPOSURE_S <= t <= MAX_EXPOSURE_S:
            raise FrameReadError(
                f"{n}: exposure time {t:g} s{src} is outside {MIN_EXPOSURE_S:g} .. {MAX_EXPOSURE_S:g} s, "
                "beyond what a float32 radiance map can hold"
            )
    order = np.argsort(times)
    for a, b in zip(order[:-1], order[1:]):
        if math.isclose(times[a], times[b], rel_tol=1e-6):
            raise FrameReadError(
                f"{names[b]}: exposure time {times[b]:g} s{src} duplicates {names[a]}'s; "
                "a bracket needs distinct exposures"
            )
    lo, hi = (int(order[0]), int(order[-1])) if len(order) else (0, 0)
    stops = math.log2(times[hi] / times[lo]) if len(order) else 0.0
    if stops > MAX_SPAN_STOPS:
        raise FrameReadError(
            f"{names[hi]}: exposure time {times[hi]:g} s{src} is {stops:.1f} stops longer than "
            f"{names[lo]}'s {times[lo]:g} s; a bracket may span at most {MAX_SPAN_STOPS} stops "
            "(a float32 radiance map cannot hold a wider merge)"
        )
    return times
