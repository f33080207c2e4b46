"""A PTP camera (``ptpip://``, ``ptp-usb://``) behind the :class:`capture.camera.Camera` protocol.

Generic PTP flow (ISO 15740; libgphoto2 ``library.c`` L5895-5990):
OpenSession → ExposureProgramMode set to manual (1) where settable →
ExposureTime (0x500D, UINT32 in 0.1 ms) described by GetDevicePropDesc, whose
enumeration (or small range) is the list of supported shutter speeds (Bulb
0xFFFFFFFF and Time 0xFFFFFFFD are left out) → per frame
SetDevicePropValue, InitiateCapture(0, 0), wait for ObjectAdded (an
Association, i.e. a new DCIM folder, is skipped) and CaptureComplete in
either order, GetObjectInfo, GetObject (GetPartialObject in 1 MiB chunks for
objects over 1 MiB when offered), DeleteObject.  Either way the camera's data
phases decide how long the file is; the ObjectInfo size only caps it
(:mod:`capture.cameras.ptp.session`), as cameras report wrong sizes.  Canon EOS
bodies take the :mod:`capture.cameras.ptp.canon` path instead.

RAW+JPEG (two ObjectAdded per shot, python-gphoto2's "two FILE_ADDED"; some
Nikons send one after CaptureComplete): every file's ObjectAdded is
collected until :data:`~capture.cameras.ptp.canon.GRACE_S` after CaptureComplete or
the latest file, whichever is later, or until CaptureComplete and as many
files as the last shot had.  The preferred file is downloaded — a RAW one
(:func:`~capture.cameras.ptp.datasets.is_raw_object`), which decodes to linear
data, unless ``prefer=jpeg``; among equals the last to come, as an earlier
one may be a late file of the previous shot — and with deletion on, every
file of the shot is deleted.  A file whose ObjectAdded comes later still is
found among the stale events before the next shot and deleted with that
shot's files.

The exposure the frame really had is read back from its EXIF ExposureTime
(cameras silently round the commanded value); ``FrameMeta.nominal_exposure_s``
is the table entry commanded, and ``FrameMeta.property_exposure_s`` the
camera's own ExposureTime read back with GetDevicePropValue once set (EOS:
the ShutterSpeed its event data reports), so that the three can be compared
(:mod:`capture.daemon.readback`; the property is in :data:`EXPOSURE_QUANTUM_S`
units).

Recovery (documented): a lost connection, a timeout, a malformed
container or SessionNotOpen (the camera dropped the session, e.g. after the
Device Reset Request that clears a broken transfer) during a capture makes
the camera reconnect once (transport reset, new session, exposure
re-applied) and finish that frame — re-downloading the object when its
handle was already known, else capturing again; a second failure raises.
DeviceBusy is retried inside :class:`~capture.cameras.ptp.session.PTPSession`.

URI options: ``iso=N`` (nearest ExposureIndex the camera offers),
``delete=0`` keeps the pictures on the card (default: delete after download),
``timeout=S`` (seconds, default 20), ``prefer=raw|jpeg`` (which file of a
RAW+JPEG shot becomes the frame; default raw).
"""

from __future__ import annotations

import io
import logging
import math
import time
from datetime import datetime, timezone
from typing import Callable, Sequence

import cv2
import numpy as np

from capture.camera import BadFrame, CameraBase, CameraError, CameraIdentity, Frame, FrameMeta

from . import codes as C
from .canon import GRACE_S
from .datasets import DevicePropDesc, ObjectInfo, is_raw_object
from .errors import PTPDisconnected, PTPError, PTPProtocolError, PTPResponseError, PTPTimeout
from .session import Event, PTPSession, Transport

log = logging.getLogger("hdrcap.ptp")

__all__ = ["PTPCamera", "decode_image", "CHUNK", "EXPOSURE_QUANTUM_S"]

CHUNK = 1 << 20  # 1 MiB partial-object reads ("the EOS R does not like 5MB", library.c L4600-4623)
MAX_OBJECT = 1 << 30
_SPECIAL_TIMES = (0, 0xFFFFFFFF, 0xFFFFFFFD)
_RECOVERABLE = (PTPDisconnected, PTPTimeout, PTPProtocolError)
#: The device unit of ExposureTime (0x500D): 0.1 ms (ISO 15740 §13.5.3; libgphoto2 ptp.h).
EXPOSURE_QUANTUM_S = C.EXPOSURE_TIME_UNIT_S


def _recoverable(exc: PTPError) -> bool:
    """Worth one reconnect: a lost link, a timeout, a malformed container, or SessionNotOpen (the camera dropped
    the session: a Device Reset Request after a failed transfer, an auto power-off)."""
    return isinstance(exc, _RECOVERABLE) or (isinstance(exc, PTPResponseError) and exc.code == C.RC_SessionNotOpen)


def decode_image(data: bytes, name: str) -> tuple[np.ndarray, dict[str, float | str | None], int]:
    """Decode a downloaded object: ``(H×W×3 RGB pixels, EXIF fields, bit depth)``.

    JPEG/TIFF through OpenCV, RAW (DNG, CR2, NEF …) through :mod:`capture.raw`;
    EXIF ExposureTime/ISO/FNumber through Pillow.
    """
    from capture.exif import ExifTypeError, exposure_time
    from capture.frames import EXIF_EXPOSURE_TIME, EXIF_FNUMBER, EXIF_IFD, EXIF_ISO

    from capture.limits import pixels_refused

    refused = pixels_refused(data)  # a damaged header claiming a huge image: refused before decoding
    if refused is not None:
        raise BadFrame(f"{name}: {refused}")
    arr = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED) if len(arr) else None
    except cv2.error as exc:  # OpenCV's own limits
        raise BadFrame(f"{name}: not decodable ({str(exc).strip().splitlines()[-1]})") from None
    exif: dict[str, float | str | None] = {"exposure": None, "iso": None, "fnumber": None}
    if img is None:
        from capture.raw import RawDecodeError, decode_raw

        try:
            raw = decode_raw(data, name)
        except RawDecodeError as exc:
            raise CameraError(f"{name}: downloaded object is neither an image nor a RAW file ({exc})") from None
        exif.update(raw.exif)
        return raw.pixels, exif, raw.bit_depth
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    rgb = np.ascontiguousarray(cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB))
    try:
        from PIL import Image

        with Image.open(io.BytesIO(data)) as im:
            sub = im.getexif().get_ifd(EXIF_IFD)
        exif["exposure"] = exposure_time(sub.get(EXIF_EXPOSURE_TIME))  # ExifTypeError: not one RATIONAL
        for key, tag in (("iso", EXIF_ISO), ("fnumber", EXIF_FNUMBER)):
            v = sub.get(tag)
            if isinstance(v, (tuple, list)):
                v = v[0] if v else None
            try:
                f = float(v) if v is not None else None
            except (TypeError, ValueError, ZeroDivisionError):
                f = None
            exif[key] = f if f is not None and math.isfinite(f) and f > 0 else None
    except ExifTypeError as exc:  # metadata of the wrong type is an error, never a wrong number
        raise BadFrame(f"{name}: {exc}") from None
    except Exception:  # no or unreadable EXIF: the nominal exposure is used
        pass
    return rgb, exif, 8 if rgb.dtype == np.uint8 else 16


class PTPCamera(CameraBase):
    """A camera driven over a PTP :class:`~capture.cameras.ptp.session.Transport` (see the module docstring)."""

    def __init__(self, uri: str, connect: Callable[[], Transport], iso: float | None = None, delete: bool = True,
                 capture_timeout_s: float = 100.0, busy_retries: int = 10, prefer: str = "raw") -> None:
        if prefer not in ("raw", "jpeg"):
            raise CameraError(f"{uri}: prefer must be raw or jpeg, got {prefer!r}")
        self.uri = uri
        self._connect = connect
        self.delete = bool(delete)
        self.prefer_raw = prefer == "raw"
        self.capture_timeout_s = float(capture_timeout_s)
        self.busy_retries = int(busy_retries)
        self._iso = iso
        self._closed = False
        self._sequence = 0
        self.recoveries = 0
        self.deleted: list[int] = []
        self._code: int | None = None
        self._property_s: float | None = None
        self.exposure_quantum_s = EXPOSURE_QUANTUM_S
        self._open_session()

    # -- session set-up ---------------------------------------------------------
    def _open_session(self) -> None:
        self.session = PTPSession(self._connect(), busy_retries=self.busy_retries)
        try:
            info = self.session.open()
            self.identity = CameraIdentity(info.manufacturer or "unknown", info.model or "PTP camera",
                                           info.serial_number or "unknown")
            from .canon import EOSDriver, is_eos

            driver = EOSDriver if is_eos(info, getattr(self.session.t, "usb_vendor", None)) else GenericDriver
            self.driver = driver(self.session, self.uri, prefer_raw=self.prefer_raw)
            self.driver.prepare(self._iso)
            if self._code is not None:
                self.driver.set_code(self._code)
        except BaseException:
            self.session.close()
            raise

    def _recover(self, exc: Exception) -> None:
        log.warning("%s: %s; reconnecting", self.uri, exc)
        self.recoveries += 1
        try:
            self.session.close()
        except PTPError:
            pass
        self._open_session()

    # -- Camera protocol ------------------------------------------------------------
    def supported_exposures_s(self) -> list[float]:
        return [t for t, _ in self.driver.speeds]

    def set_exposure(self, nominal_s: float) -> float:
        self._check_open()
        if not math.isfinite(nominal_s) or nominal_s <= 0:
            raise CameraError(f"{self.uri}: invalid exposure time {nominal_s!r}")
        target = math.log2(nominal_s)
        t, code = min(self.driver.speeds, key=lambda tc: abs(math.log2(tc[0]) - target))
        try:
            self.driver.set_code(code)
        except PTPError as exc:
            if not _recoverable(exc):
                raise
            self._recover(exc)
            self.driver.set_code(code)
        self._code, self._nominal = code, t
        try:
            self._property_s = self.driver.exposure_property_s()
        except PTPResponseError as exc:  # a camera that cannot read the property back: nothing to compare
            log.info("%s: ExposureTime not read back: %s", self.uri, exc)
            self._property_s = None
        return t

    def capture(self) -> Frame:
        self._check_open()
        if self._code is None:
            self.set_exposure(self.driver.speeds[len(self.driver.speeds) // 2][0])
        handle: int | None = None
        others: list[int] = []
        for attempt in (0, 1):
            try:
                if handle is None:
                    handle = self.driver.trigger(self.capture_timeout_s)
                    others = list(self.driver.others)  # the shot's other files (RAW+JPEG), kept across a reconnect
                data, name = self.driver.download(handle)
                break
            except PTPError as exc:
                if attempt == 1 or not _recoverable(exc):
                    raise
                self._recover(exc)
                if not self.driver.handles_survive_reconnect:
                    handle = None
        pixels, exif, bits = decode_image(data, name)
        if self.delete:
            self.deleted += self.driver.dispose(handle, others)
        seq = self._sequence
        self._sequence += 1
        meta = FrameMeta(
            camera=self.identity, nominal_exposure_s=float(self._nominal),
            true_exposure_s=exif.get("exposure"),  # type: ignore[arg-type]
            iso=exif.get("iso"), f_number=exif.get("fnumber"),  # type: ignore[arg-type]
            captured_at=datetime.now(timezone.utc), sequence=seq, bit_depth=bits,
            jpeg=bytes(data[:2]) == b"\xff\xd8", property_exposure_s=self._property_s,
        )
        return Frame(pixels=pixels, meta=meta)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.session.close()

    def _check_open(self) -> None:
        if self._closed:
            raise CameraError(f"camera {self.uri!r} is closed")


class GenericDriver:
    """Standard PTP properties and InitiateCapture (Nikon bodies and most others take this path)."""

    handles_survive_reconnect = True

    def __init__(self, session: PTPSession, uri: str, prefer_raw: bool = True) -> None:
        self.s, self.uri = session, uri
        self.prefer_raw = bool(prefer_raw)
        self.speeds: list[tuple[float, int]] = []
        self.files_per_shot: int | None = None  # learnt from the last shot; None: wait GRACE_S after CaptureComplete
        self.others: list[int] = []  # the last shot's files that were not chosen (deleted with it)

    def prepare(self, iso: float | None) -> None:
        s = self.s
        if C.DPC_ExposureTime not in (s.info.properties if s.info else ()):
            raise CameraError(f"{self.uri}: the camera does not offer ExposureTime (0x500D) over PTP")
        if C.DPC_ExposureProgramMode in s.info.properties:  # type: ignore[union-attr]
            mode = s.get_prop_desc(C.DPC_ExposureProgramMode)
            if mode.current != C.PROGRAM_MANUAL:
                if not mode.get_set:
                    raise CameraError(f"{self.uri}: the camera is in exposure program {mode.current}, not manual; "
                                      "turn the mode dial to M")
                s.set_prop_value(C.DPC_ExposureProgramMode, mode.datatype, C.PROGRAM_MANUAL)
        desc = s.get_prop_desc(C.DPC_ExposureTime)
        self.desc = desc
        if not desc.get_set:
            raise CameraError(f"{self.uri}: ExposureTime is read-only on this camera (is it in manual mode?)")
        values = [v for v in desc.allowed() if isinstance(v, int) and v not in _SPECIAL_TIMES]
        if not values:
            raise CameraError(f"{self.uri}: the camera lists no settable shutter speeds")
        self.speeds = sorted((v * C.EXPOSURE_TIME_UNIT_S, v) for v in set(values))
        if iso is not None:
            self._set_nearest(C.DPC_ExposureIndex, iso, "ISO")

    def _set_nearest(self, prop: int, value: float, what: str) -> None:
        if C.DPC_ExposureIndex not in self.s.info.properties:  # type: ignore[union-attr]
            raise CameraError(f"{self.uri}: the camera does not offer {what} over PTP")
        d: DevicePropDesc = self.s.get_prop_desc(prop)
        allowed = [v for v in d.allowed() if isinstance(v, int) and 0 < v < 0xFFFF]
        if not allowed:
            raise CameraError(f"{self.uri}: the camera lists no {what} values")
        best = min(allowed, key=lambda v: abs(math.log2(v) - math.log2(value)))
        self.s.set_prop_value(prop, d.datatype, best)

    def set_code(self, code: int) -> None:
        self.s.set_prop_value(C.DPC_ExposureTime, self.desc.datatype, code)

    def exposure_property_s(self) -> float | None:
        """ExposureTime as the camera reports it now (GetDevicePropValue), seconds; None for Bulb/Time."""
        v = self.s.get_prop_value(C.DPC_ExposureTime, self.desc.datatype)
        return v * C.EXPOSURE_TIME_UNIT_S if isinstance(v, int) and v not in _SPECIAL_TIMES else None

    def _file_added(self, ev: Event) -> tuple[int, ObjectInfo] | None:
        """``(handle, ObjectInfo)`` when ``ev`` is ObjectAdded for a file; None otherwise (an Association is a
        new DCIM folder, not a picture)."""
        if ev.code != C.EC_ObjectAdded or not ev.params:
            return None
        info = self.s.object_info(ev.params[0])
        return None if info.object_format == C.OFC_Association else (ev.params[0], info)

    def _stale_files(self) -> list[int]:
        """Drop stale events; the files among them came late from the last shot (the count is learnt anew)."""
        late = []
        while (ev := self.s.t.event(0.0)) is not None:
            added = self._file_added(ev)
            if added is not None:
                late.append(added[0])
        if late:
            log.info("%s: %d file(s) of the last shot announced late", self.uri, len(late))
            self.files_per_shot = None
        return late

    def trigger(self, timeout_s: float) -> int:
        """InitiateCapture, collect the shot's files (module docstring), return the preferred one's handle."""
        t = self.s.t
        late = self._stale_files()
        self.s.initiate_capture()
        deadline = time.monotonic() + timeout_s
        files: list[tuple[int, ObjectInfo]] = []
        complete, last = False, 0.0  # last: when CaptureComplete or the latest file came
        while True:
            now = time.monotonic()
            settled = bool(complete and files) and (len(files) >= (self.files_per_shot or math.inf)
                                                    or now >= last + GRACE_S)
            if settled or now >= deadline:
                break
            ev = t.event(max(min(0.5, deadline - now, last + GRACE_S - now if complete and files else 0.5), 0.0))
            if ev is None:
                continue
            if ev.code == C.EC_CaptureComplete:
                complete, last = True, time.monotonic()
            elif (added := self._file_added(ev)) is not None:
                files.append(added)
                last = time.monotonic()
        if not files:
            raise PTPTimeout(f"{self.uri}: no ObjectAdded event within {timeout_s:g} s of InitiateCapture")
        files.reverse()  # among equals the latest: an earlier one may be a late file of the last shot
        files.sort(key=lambda f: is_raw_object(f[1].object_format, f[1].filename) != self.prefer_raw)
        self.files_per_shot = len(files)
        self.others = [h for h, _ in files[1:]] + late
        return files[0][0]

    def download(self, handle: int) -> tuple[bytes, str]:
        info = self.s.object_info(handle)
        size = info.compressed_size
        if size <= 0 or size > MAX_OBJECT:
            raise PTPProtocolError(f"{self.uri}: object 0x{handle:08X} has implausible size {size}")
        if size > CHUNK and self.s.supports(C.OC_GetPartialObject):
            data = self.s.get_partial_chunks(C.OC_GetPartialObject, handle, size, CHUNK)
        else:
            data = self.s.get_object(handle, size)
        return data, info.filename or f"object-{handle:08X}"

    def dispose(self, handle: int, others: Sequence[int] = ()) -> list[int]:
        """DeleteObject for the frame's file, then for the shot's other files; the handles deleted."""
        self.s.delete_object(handle)
        done = [handle]
        for other in others:
            try:
                self.s.delete_object(other)
                done.append(other)
            except PTPResponseError as exc:  # already gone (deleted on the camera, or a duplicate event)
                log.info("%s: deleting object 0x%08X: %s", self.uri, other, exc)
        return done
