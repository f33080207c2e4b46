"""A simulated PTP camera (device side) for tests: real protocol bytes over PTP/IP and fake USB endpoints.

:class:`SimResponder` is the camera's PTP logic: DeviceInfo, sessions and
transaction ids, the ExposureTime (0x500D, enumeration of the marked third
stops 1/2000 s … 30 s in 0.1 ms units), ExposureIndex, FNumber and
ExposureProgramMode properties, InitiateCapture producing an Association
(new DCIM folder, first capture only) then ObjectAdded + CaptureComplete,
GetObjectInfo / GetObject / GetPartialObject / DeleteObject.  With
``personality="eos"`` it is a Canon EOS body instead (remote/event mode,
GetEvent records, SetDevicePropValueEx with APEX×8 codes, capture to PC RAM,
RemoteReleaseOn/Off, 1 MiB partial reads, TransferComplete, KeepDeviceOn);
``mtp=True`` gives it the MTP personality of newer bodies (VendorExtensionID
6, Microsoft, with ``canon.com/EOS`` in the extension description).
Each picture is rendered by :class:`capture.cameras.sim.SimCamera` at the commanded
speed (the marked speed nearest to the property value, shot at its true
power-of-two time), JPEG-encoded by ``cv2.imencode`` with an EXIF block from
Pillow whose ExposureTime is the time the shutter really ran.

RAW+JPEG mode (``raw_writer``): every shot also stores a RAW file (format
DNG, the JPEG's name with ``.DNG``) rendered by a raw-mode (12-bit) twin of
the sim camera and encoded by ``raw_writer(frame) -> bytes`` — product code
writes no RAW, so tests pass a DNG writer.  Its ObjectAdded comes
:data:`RAW_LATE_S` after the JPEG's ObjectAdded and CaptureComplete (the
larger file reaches the card later, as on bodies that send ObjectAdded
after CaptureComplete); on an EOS its RequestObjectTransfer shows in the
GetEvent polled :data:`RAW_LATE_S` or more after the release.  An EOS holds
its captures in RAM (``ram_slots`` files) until TransferComplete; a release
that would not fit is answered DeviceBusy, and a new session starts with an
empty RAM.

:class:`Misbehaviour` switches, each a count of occurrences left: ``busy``
(answer DeviceBusy), ``disconnect`` (drop the link half-way through the next
object download), ``malformed`` (a response container with a broken length),
``wrong_length`` (a data phase whose bytes disagree with its announced
length), ``stall`` (USB: halt the bulk-IN endpoint once), ``stuck_session``
(OpenSession answers InvalidTransactionID until a device reset). Two factors
(1 = honest) make the camera misreport its exposure: ``property_factor``
scales the ExposureTime value GetDevicePropValue returns (a body whose
property says something else than it was set to), ``exif_factor`` the EXIF
ExposureTime written into each picture (a firmware that writes the tag wrong).

Transports (:class:`ptp_sim_transports.SimPTPIPServer` over PTP/IP,
:class:`ptp_sim_transports.FakeUSBDevice` for USB) carry its transactions.
"""

from __future__ import annotations

import queue
import struct
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from fractions import Fraction
from typing import Callable

import cv2
import numpy as np

from capture.camera import Frame
from capture.cameras.ptp import codes as C
from capture.cameras.ptp.canon import iso_code_to_iso, pack_eos_record, s_to_shutter_code, shutter_code_to_s
from capture.cameras.ptp.datasets import FORM_ENUM, DeviceInfo, DevicePropDesc, ObjectInfo, Reader, pack_value
from capture.cameras.sim.camera import SimCamera
from capture.shutter import nominal_shutter_speeds, snap_to_supported, true_time_for_nominal

__all__ = ["Misbehaviour", "SimResponder", "jpeg_with_exif"]

STORAGE_ID = 0x00010001
#: How long after the JPEG the RAW of a RAW+JPEG shot is announced.
RAW_LATE_S = 0.1


def jpeg_with_exif(rgb: np.ndarray, exposure_s: float, iso: float, f_number: float, make: str, model: str,
                   serial: str, when: datetime | None = None, quality: int = 95) -> bytes:
    """``cv2.imencode`` JPEG with an APP1 EXIF segment built by Pillow (ExposureTime, ISO, FNumber …)."""
    from PIL import Image
    from PIL.TiffImagePlugin import IFDRational

    ok, enc = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    ex = Image.Exif()
    ex[0x010F], ex[0x0110] = make, model
    ifd = ex.get_ifd(0x8769)
    fr = Fraction(exposure_s).limit_denominator(1 << 24)
    ifd[0x829A] = IFDRational(fr.numerator, fr.denominator)
    ifd[0x8827] = int(round(iso))
    fn = Fraction(f_number).limit_denominator(100)
    ifd[0x829D] = IFDRational(fn.numerator, fn.denominator)
    ifd[0xA431] = serial
    ifd[0x9003] = (when or datetime.now()).strftime("%Y:%m:%d %H:%M:%S")
    app1 = ex.tobytes()
    body = enc.tobytes()
    return body[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + body[2:]


@dataclass
class Misbehaviour:
    busy: int = 0
    disconnect: int = 0
    malformed: int = 0
    wrong_length: int = 0
    stall: int = 0
    stuck_session: int = 0
    property_factor: float = 1.0
    exif_factor: float = 1.0


class SimResponder:
    """The device-side PTP state machine (transport independent)."""

    def __init__(self, personality: str = "generic", misbehave: Misbehaviour | None = None, width: int = 160,
                 height: int = 120, scene: str = "window", curve: str = "filmic", seed: int = 0,
                 serial: str = "SIMPTP-0001", raw_writer: Callable[[Frame], bytes] | None = None,
                 ram_slots: int = 4, mtp: bool = False) -> None:
        if personality not in ("generic", "eos"):
            raise ValueError(f"unknown personality {personality!r}")
        self.personality = personality
        self.mis = misbehave or Misbehaviour()
        self.sim = SimCamera(scene=scene, width=width, height=height, curve=curve, seed=seed)
        self.raw_writer = raw_writer
        self.raw_sim = SimCamera(scene=scene, width=width, height=height, curve=curve, seed=seed,
                                 raw_bits=12) if raw_writer else None
        self.ram_slots = int(ram_slots)
        self.mtp = bool(mtp)
        self.serial = serial
        self.marks = nominal_shutter_speeds(1 / 2000, 30.0, 3)
        self.exp_values = [int(round(m * 1e4)) for m in self.marks]
        self.exposure = self.exp_values[self.marks.index(snap_to_supported(1 / 60, self.marks))]
        self.iso, self.program, self.fnumber = 100, 1, 800
        self.eos_codes = sorted({s_to_shutter_code(m) for m in self.marks})
        self.eos_shutter = s_to_shutter_code(1 / 60)
        self.eos_iso = 0x48
        self.session = 0
        self.objects: dict[int, tuple[ObjectInfo, bytes]] = {}
        self.next_handle = 0x1000
        self.events: queue.Queue[tuple[int, tuple[int, ...]]] = queue.Queue()
        self.eos_queue: list[bytes] = []
        self.eos_later: list[tuple[float, bytes]] = []  # (due time, GetEvent record)
        self.folder_made = False
        self.deleted: list[int] = []
        self.captured: list[tuple[float, float]] = []  # (commanded marked speed, true time) per picture
        self.ops: list[int] = []
        self.remote_mode = self.event_mode = 0
        self.keepalives = 0
        self.capture_dest = 2
        self.lock = threading.Lock()

    # -- datasets -------------------------------------------------------------------
    def device_info(self) -> DeviceInfo:
        ops = [C.OC_GetDeviceInfo, C.OC_OpenSession, C.OC_CloseSession, C.OC_GetObjectInfo, C.OC_GetObject,
               C.OC_DeleteObject, C.OC_InitiateCapture, C.OC_GetDevicePropDesc, C.OC_GetDevicePropValue,
               C.OC_SetDevicePropValue, C.OC_GetPartialObject]
        if self.personality == "eos":
            ops += [C.OC_EOS_GetPartialObject, C.OC_EOS_SetDevicePropValueEx, C.OC_EOS_SetRemoteMode,
                    C.OC_EOS_SetEventMode, C.OC_EOS_GetEvent, C.OC_EOS_TransferComplete, C.OC_EOS_PCHDDCapacity,
                    C.OC_EOS_KeepDeviceOn, C.OC_EOS_RemoteReleaseOn, C.OC_EOS_RemoteReleaseOff]
            vendor, desc = ((C.VENDOR_MICROSOFT, "microsoft.com: 1.0; microsoft.com/WMPPD: 11.0; canon.com/EOS: 1.0")
                            if self.mtp else (C.VENDOR_CANON, ""))
            return DeviceInfo(100, vendor, 100, desc, 0, tuple(ops), (), (), (C.OFC_EXIF_JPEG,),
                              self._formats(), "Canon Inc.", "Canon EOS SimPTP", "1.0", self.serial)
        props = (C.DPC_FNumber, C.DPC_ExposureTime, C.DPC_ExposureProgramMode, C.DPC_ExposureIndex)
        return DeviceInfo(100, 0, 0, "", 0, tuple(ops), (C.EC_ObjectAdded, C.EC_CaptureComplete), props,
                          (C.OFC_EXIF_JPEG,), self._formats() + (C.OFC_Association,), "hdrcap", "SimPTP",
                          "1.0", self.serial)

    def _formats(self) -> tuple[int, ...]:
        return (C.OFC_EXIF_JPEG, C.OFC_DNG) if self.raw_writer else (C.OFC_EXIF_JPEG,)

    def prop_desc(self, prop: int) -> DevicePropDesc | None:
        if prop == C.DPC_ExposureTime:
            return DevicePropDesc(prop, C.DT_UINT32, 1, self.exp_values[0], self.exposure, FORM_ENUM, None,
                                  tuple(self.exp_values))
        if prop == C.DPC_ExposureIndex:
            return DevicePropDesc(prop, C.DT_UINT16, 1, 100, self.iso, FORM_ENUM, None, (100, 200, 400, 800))
        if prop == C.DPC_ExposureProgramMode:
            return DevicePropDesc(prop, C.DT_UINT16, 1, 2, self.program, FORM_ENUM, None, (1, 2, 3, 4))
        if prop == C.DPC_FNumber:
            return DevicePropDesc(prop, C.DT_UINT16, 1, 800, self.fnumber, FORM_ENUM, None, (400, 560, 800))
        return None

    # -- capture ------------------------------------------------------------------------
    def _shoot(self, nominal_s: float, iso: float) -> list[int]:
        """Take one picture: the handles of its files (the JPEG, then in RAW+JPEG mode the RAW)."""
        marked = snap_to_supported(nominal_s, self.marks)
        self.sim.set_exposure(marked)
        frame = self.sim.capture()
        t_true = true_time_for_nominal(marked)
        data = jpeg_with_exif(frame.pixels, t_true * self.mis.exif_factor, iso, self.fnumber / 100, "hdrcap", "SimPTP", self.serial)
        self.captured.append((marked, t_true))
        handle = self._store(C.OFC_EXIF_JPEG, "JPG", data, frame, 24)
        if self.raw_sim is None or self.raw_writer is None:
            return [handle]
        self.raw_sim.set_exposure(marked)
        raw = self.raw_sim.capture()
        return [handle, self._store(C.OFC_DNG, "DNG", self.raw_writer(raw), raw, self.raw_sim.raw_bits,
                                    name=f"IMG_{handle:04X}")]

    def _store(self, fmt: int, ext: str, data: bytes, frame: Frame, bits: int, name: str = "") -> int:
        handle = self.next_handle
        self.next_handle += 1
        h, w = frame.pixels.shape[:2]
        info = ObjectInfo(STORAGE_ID, fmt, 0, len(data), image_width=w, image_height=h,
                          image_bit_depth=bits, parent_object=0x100, filename=f"{name or f'IMG_{handle:04X}'}.{ext}",
                          capture_date=datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S"))
        self.objects[handle] = (info, data)
        return handle

    def _post_later(self, code: int, params: tuple[int, ...]) -> None:
        """Queue an event :data:`RAW_LATE_S` from now."""
        timer = threading.Timer(RAW_LATE_S, self.events.put, args=((code, params),))
        timer.daemon = True
        timer.start()

    def _eos_snapshot(self) -> None:
        rec = lambda prop, v: pack_eos_record(C.EOS_EC_PropValueChanged, struct.pack("<II", prop, v))  # noqa: E731
        avail = lambda prop, vals: pack_eos_record(  # noqa: E731
            C.EOS_EC_AvailListChanged, struct.pack(f"<III{len(vals)}I", prop, C.DT_UINT32, len(vals), *vals))
        self.eos_queue += [rec(C.EOS_DPC_ShutterSpeed, self.eos_shutter), rec(C.EOS_DPC_ISOSpeed, self.eos_iso),
                           avail(C.EOS_DPC_ShutterSpeed, [0x0C] + self.eos_codes),
                           avail(C.EOS_DPC_ISOSpeed, [0x48, 0x50, 0x58, 0x60])]

    # -- transactions -----------------------------------------------------------------------
    def handle(self, op: int, params: tuple[int, ...], tid: int, data: bytes | None) -> tuple[int, tuple, bytes | None]:
        """``(response code, response params, data-in bytes or None)`` for one operation."""
        with self.lock:
            self.ops.append(op)
            if self.mis.busy and op not in (C.OC_GetDeviceInfo, C.OC_OpenSession):
                self.mis.busy -= 1
                return C.RC_DeviceBusy, (), None
            return self._handle(op, params, data)

    def _handle(self, op: int, p: tuple[int, ...], data: bytes | None) -> tuple[int, tuple, bytes | None]:
        OK = C.RC_OK
        if op == C.OC_GetDeviceInfo:
            return OK, (), self.device_info().pack()
        if op == C.OC_OpenSession:
            if self.mis.stuck_session:
                return C.RC_InvalidTransactionID, (), None
            if not p or p[0] == 0:
                return C.RC_InvalidParameter, (), None
            self.session = p[0]
            if self.personality == "eos":  # captures in RAM do not outlive the session
                self.objects.clear()
                self.eos_later.clear()
            return OK, (), None
        if not self.session:
            return C.RC_SessionNotOpen, (), None
        if op == C.OC_CloseSession:
            self.session = 0
            return OK, (), None
        if op == C.OC_GetDevicePropDesc:
            d = self.prop_desc(p[0] if p else 0)
            return (OK, (), d.pack()) if d else (C.RC_DevicePropNotSupported, (), None)
        if op == C.OC_GetDevicePropValue:
            d = self.prop_desc(p[0] if p else 0)
            if d is None:
                return C.RC_DevicePropNotSupported, (), None
            value = int(round(d.current * self.mis.property_factor)) if d.code == C.DPC_ExposureTime else d.current
            return OK, (), pack_value(d.datatype, value)
        if op == C.OC_SetDevicePropValue:
            d = self.prop_desc(p[0] if p else 0)
            if d is None:
                return C.RC_DevicePropNotSupported, (), None
            try:
                v = Reader(data or b"", "value").value(d.datatype, "value")
            except Exception:
                return C.RC_InvalidDevicePropFormat, (), None
            if v not in d.enum:
                return C.RC_InvalidDevicePropValue, (), None
            attr = {C.DPC_ExposureTime: "exposure", C.DPC_ExposureIndex: "iso", C.DPC_ExposureProgramMode: "program",
                    C.DPC_FNumber: "fnumber"}[d.code]
            setattr(self, attr, v)
            return OK, (), None
        if op == C.OC_InitiateCapture:
            if self.program != 1:
                return C.RC_AccessDenied, (), None
            if not self.folder_made:
                self.folder_made = True
                fh = self.next_handle
                self.next_handle += 1
                self.objects[fh] = (ObjectInfo(STORAGE_ID, C.OFC_Association, filename="100SIMPT"), b"")
                self.events.put((C.EC_ObjectAdded, (fh,)))
            first, *later = self._shoot(self.exposure * 1e-4, self.iso)
            self.events.put((C.EC_ObjectAdded, (first,)))
            self.events.put((C.EC_CaptureComplete, ()))
            for h in later:
                self._post_later(C.EC_ObjectAdded, (h,))
            return OK, (), None
        if op in (C.OC_GetObjectInfo, C.OC_GetObject, C.OC_DeleteObject, C.OC_GetPartialObject,
                  C.OC_EOS_GetPartialObject, C.OC_EOS_TransferComplete):
            h = p[0] if p else 0
            if h not in self.objects:
                return C.RC_InvalidObjectHandle, (), None
            info, blob = self.objects[h]
            if op == C.OC_GetObjectInfo:
                return OK, (), info.pack()
            if op == C.OC_GetObject:
                return OK, (), blob
            if op in (C.OC_GetPartialObject, C.OC_EOS_GetPartialObject):
                off, n = (p[1], p[2]) if len(p) >= 3 else (0, 0)
                part = blob[off:off + n]
                return OK, (len(part),), part
            self.objects.pop(h)
            self.deleted.append(h)
            return OK, (), None
        if self.personality == "eos":
            return self._handle_eos(op, p, data)
        return C.RC_OperationNotSupported, (), None

    def _handle_eos(self, op: int, p: tuple[int, ...], data: bytes | None) -> tuple[int, tuple, bytes | None]:
        OK = C.RC_OK
        if op == C.OC_EOS_SetRemoteMode:
            self.remote_mode = p[0] if p else 0
            return OK, (), None
        if op == C.OC_EOS_SetEventMode:
            self.event_mode = p[0] if p else 0
            self._eos_snapshot()
            return OK, (), None
        if op == C.OC_EOS_GetEvent:
            now = time.monotonic()
            self.eos_queue += [rec for due, rec in self.eos_later if due <= now]
            self.eos_later = [(due, rec) for due, rec in self.eos_later if due > now]
            out = b"".join(self.eos_queue) + struct.pack("<II", 8, 0)
            self.eos_queue.clear()
            return OK, (), out
        if op == C.OC_EOS_SetDevicePropValueEx:
            if not data or len(data) < 12:
                return C.RC_InvalidDevicePropFormat, (), None
            size, prop, value = struct.unpack_from("<III", data)
            if prop == C.EOS_DPC_ShutterSpeed:
                if value not in self.eos_codes:
                    return C.RC_InvalidDevicePropValue, (), None
                self.eos_shutter = value
            elif prop == C.EOS_DPC_ISOSpeed:
                self.eos_iso = value
            elif prop == C.EOS_DPC_CaptureDestination:
                self.capture_dest = value
            else:
                return C.RC_DevicePropNotSupported, (), None
            self.eos_queue.append(pack_eos_record(C.EOS_EC_PropValueChanged, struct.pack("<II", prop, value)))
            return OK, (), None
        if op == C.OC_EOS_PCHDDCapacity:
            self.eos_queue.append(pack_eos_record(C.EOS_EC_PropValueChanged,
                                                  struct.pack("<II", C.EOS_DPC_AvailableShots, 999)))
            return OK, (), None
        if op == C.OC_EOS_KeepDeviceOn:
            self.keepalives += 1
            return OK, (), None
        if op == C.OC_EOS_RemoteReleaseOn:
            if self.remote_mode != 1 or self.capture_dest != C.EOS_CAPTUREDEST_PC:
                return C.RC_GeneralError, (), None
            if len(self.objects) + (2 if self.raw_writer else 1) > self.ram_slots:
                return C.RC_DeviceBusy, (), None  # RAM full: captures not yet released by TransferComplete
            first, *later = self._shoot(shutter_code_to_s(self.eos_shutter), iso_code_to_iso(self.eos_iso))
            self.eos_queue.append(self._transfer_request(first))
            self.eos_later += [(time.monotonic() + RAW_LATE_S, self._transfer_request(h)) for h in later]
            return OK, (), None
        if op == C.OC_EOS_RemoteReleaseOff:
            return OK, (), None
        return C.RC_OperationNotSupported, (), None

    def _transfer_request(self, h: int) -> bytes:
        """RequestObjectTransfer record: @8 handle, @0x0C format, @0x14 size, @0x1C name."""
        info = self.objects[h][0]
        name = info.filename.encode("ascii") + b"\x00"
        body = struct.pack("<IIIII", h, info.object_format, 0, info.compressed_size, 0) + name
        return pack_eos_record(C.EOS_EC_RequestObjectTransfer, body)

    def take_event(self, timeout_s: float) -> tuple[int, tuple[int, ...]] | None:
        try:
            return self.events.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def reset(self) -> None:
        """Device reset: the session ends, a stuck session clears, pending events are dropped."""
        with self.lock:
            self.session = 0
            self.mis.stuck_session = 0
            while not self.events.empty():
                self.events.get_nowait()

    def is_download(self, op: int) -> bool:
        return op in (C.OC_GetObject, C.OC_GetPartialObject, C.OC_EOS_GetPartialObject)
