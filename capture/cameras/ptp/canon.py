"""Canon EOS PTP extension (VendorExtensionID 0xB; libgphoto2 ``ptp.h`` L366-556, ``config.c``, ``library.c``).

Detection (:func:`is_eos`): VendorExtensionID Canon (0xB), or Microsoft (6)
— newer bodies in their MTP personality — when the manufacturer string
names Canon or the USB vendor id is 0x04A9 (libgphoto2 rewrites that to
Canon), and in both cases GetEvent and RemoteReleaseOn among the operations.

Sequence (libgphoto2 ``camera_prepare_canon_eos_capture``, config.c L373-500):
SetRemoteMode(1), SetEventMode(1), poll GetEvent (0x9116) until the property
snapshot (PropValueChanged 0xC189 / AvailListChanged 0xC18A records) arrives;
CaptureDestination (0xD11C) := 4 (PC RAM) with SetDevicePropValueEx (0x9110,
data ``[u32 12][u32 prop][u32 value]``), PCHDDCapacity(0x0fffffff, 0x1000, 1)
and poll until AvailableShots (0xD11B) > 0.  Shutter (0xD102) and ISO
(0xD103) are APEX × 8 codes: shutter code = 0x38 + 8·Tv (0x38 = 1 s,
0x60 = 1/30, 0x88 = 1/1000; third stops at +3/+5, half stops at +4), ISO
code 0x48 = 100, +8 per stop.  Release: RemoteReleaseOn(3, 1) (full press,
manual focus), RemoteReleaseOff(3); poll GetEvent for
RequestObjectTransfer (0xC186: @8 handle, @0x0C format, @0x14 size, @0x1C
name); download with GetPartialObject (0x9107) in 1 MiB chunks until one
comes back short at or past the record's size, or empty (the size only caps it, as the ObjectInfo size
does on the generic path: :meth:`~capture.cameras.ptp.session.PTPSession.get_partial_chunks`),
then TransferComplete(handle), which frees the camera's RAM.  KeepDeviceOn
(0x911D) is sent before an operation when the camera was idle for 10 s.

RAW+JPEG: one release gives a RequestObjectTransfer per file.  Every one
is collected (polling goes on until :data:`GRACE_S` after the latest, or
until as many files as the last shot had have come); the preferred one (a
RAW file unless ``prefer_raw`` is off; among equals the last to come) is
downloaded and every other one is released with TransferComplete unread, so
the camera's RAM does not fill (a full RAM answers the release with
DeviceBusy).  A transfer request that comes later still is released before
the next release.

EOS GetEvent data is a list of records ``u32 size, u32 type, payload``
terminated by a record of size 8 and type 0 (``ptp_unpack_EOS_events``,
ptp-pack.c L1860-2110).  Every size and count is checked against the bytes
present.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass

from capture.shutter import nominal_shutter_speeds, snap_to_supported
from capture.camera import CameraError

from . import codes as C
from .datasets import DeviceInfo, is_raw_object
from .errors import PTPProtocolError, PTPResponseError, PTPTimeout
from .session import PTPSession

__all__ = ["is_eos", "GRACE_S", "shutter_code_to_s", "s_to_shutter_code", "iso_code_to_iso", "iso_to_code",
           "EOSRecord", "parse_eos_events", "pack_eos_record", "EOSDriver", "KEEPALIVE_S"]

log = logging.getLogger("hdrcap.ptp")

KEEPALIVE_S = 10.0
CHUNK = 1 << 20  # 0x9107 reads ("the EOS R does not like 5MB", library.c L4600-4623)
#: How long further files of one shot (RAW+JPEG) are awaited after the latest one (on the generic path: and after
#: CaptureComplete) while the number of files per shot is not known yet.
GRACE_S = 1.0
_FRACTION = {0: 0.0, 3: 1 / 3, 4: 0.5, 5: 2 / 3}
_BULB_OR_AUTO = (0x00, 0x04, 0x0C)
_MARKS = nominal_shutter_speeds(1 / 8000, 30.0, 3) + [m for m in nominal_shutter_speeds(1 / 8000, 30.0, 2)]


def is_eos(info: DeviceInfo, usb_vendor: int | None = None) -> bool:
    """A Canon EOS body (see the module docstring); ``usb_vendor`` is the USB idVendor where known."""
    vendor = info.vendor_extension_id
    canon = vendor == C.VENDOR_CANON or (vendor == C.VENDOR_MICROSOFT and (
        "canon" in (info.manufacturer or "").lower() or usb_vendor == C.USB_VENDOR_CANON))
    return canon and C.OC_EOS_GetEvent in info.operations and C.OC_EOS_RemoteReleaseOn in info.operations


def shutter_code_to_s(code: int) -> float:
    """Marked shutter speed of an EOS code (0x38 = 1 s, 0x60 = 1/30, 0x10 = 30 s)."""
    k = int(code) - 0x38
    full, rem = divmod(k, 8)
    tv = full + _FRACTION.get(rem, rem / 8)
    return snap_to_supported(2.0 ** -tv, _MARKS)


def s_to_shutter_code(t: float) -> int:
    """EOS code nearest to time ``t``: 0x38 + 8·(full stops) + 0, 3 or 5 (thirds)."""
    tv = -math.log2(t)
    cands = [(f + _FRACTION[r], 0x38 + 8 * f + r) for f in (math.floor(tv), math.floor(tv) + 1) for r in (0, 3, 5)]
    return min(cands, key=lambda c: abs(c[0] - tv))[1]


def iso_code_to_iso(code: int) -> float:
    return 100.0 * 2.0 ** ((int(code) - 0x48) / 8)


def iso_to_code(iso: float) -> int:
    return int(round(0x48 + 8 * math.log2(iso / 100.0)))


@dataclass(frozen=True)
class EOSRecord:
    type: int
    prop: int = 0
    value: int = 0
    values: tuple[int, ...] = ()
    handle: int = 0
    size: int = 0
    name: str = ""
    format: int = 0


def pack_eos_record(rtype: int, body: bytes) -> bytes:
    return struct.pack("<II", 8 + len(body), rtype) + body


def parse_eos_events(data: bytes) -> list[EOSRecord]:
    """Records of a GetEvent data phase (untrusted: sizes and counts are checked)."""
    out: list[EOSRecord] = []
    pos = 0
    while pos + 8 <= len(data):
        size, rtype = struct.unpack_from("<II", data, pos)
        if size == 8 and rtype == 0:
            return out
        if size < 8 or size > len(data) - pos:
            raise PTPProtocolError(f"malformed EOS event record at offset {pos}: size {size}, "
                                   f"{len(data) - pos} bytes left")
        rec = data[pos:pos + size]
        if rtype == C.EOS_EC_PropValueChanged and size >= 16:
            prop, value = struct.unpack_from("<II", rec, 8)
            out.append(EOSRecord(rtype, prop=prop, value=value))
        elif rtype == C.EOS_EC_AvailListChanged and size >= 20:
            prop, _dt, n = struct.unpack_from("<III", rec, 8)
            if n * 4 > size - 20:
                raise PTPProtocolError(f"malformed EOS AvailListChanged for 0x{prop:04X}: {n} values in "
                                       f"{size - 20} bytes")
            out.append(EOSRecord(rtype, prop=prop, values=struct.unpack_from(f"<{n}I", rec, 20)))
        elif rtype == C.EOS_EC_RequestObjectTransfer and size >= 0x1C:
            handle, ofc = struct.unpack_from("<II", rec, 8)
            osize = struct.unpack_from("<I", rec, 0x14)[0]
            name = rec[0x1C:].split(b"\x00", 1)[0].decode("ascii", errors="replace")
            out.append(EOSRecord(rtype, handle=handle, size=osize, name=name, format=ofc & 0xFFFF))
        else:
            out.append(EOSRecord(rtype))
        pos += size
    if pos != len(data):
        raise PTPProtocolError(f"malformed EOS event data: {len(data) - pos} trailing bytes at offset {pos}")
    raise PTPProtocolError("malformed EOS event data: no terminating record")


class EOSDriver:
    """The EOS remote-capture path to PC RAM (see the module docstring)."""

    handles_survive_reconnect = False  # a RAM capture is gone once the session is

    def __init__(self, session: PTPSession, uri: str, prefer_raw: bool = True) -> None:
        self.s, self.uri = session, uri
        self.prefer_raw = bool(prefer_raw)
        self.speeds: list[tuple[float, int]] = []
        self.props: dict[int, int] = {}
        self.avail: dict[int, tuple[int, ...]] = {}
        self.pending: list[EOSRecord] = []
        self.files_per_shot: int | None = None  # learnt from the last shot; None: wait GRACE_S
        self.others: list[int] = []  # the last shot's files that were not chosen (released unread)
        self.last_io = time.monotonic()
        self.keepalives = 0

    def _op(self, op: int, *params: int, data_out: bytes | None = None, max_data: int = 1 << 20):
        if time.monotonic() - self.last_io > KEEPALIVE_S and self.s.supports(C.OC_EOS_KeepDeviceOn):
            self.s.request(C.OC_EOS_KeepDeviceOn)
            self.keepalives += 1
        resp = self.s.request(op, *params, data_out=data_out, max_data=max_data)
        self.last_io = time.monotonic()
        return resp

    def poll(self) -> list[EOSRecord]:
        recs = parse_eos_events(self._op(C.OC_EOS_GetEvent, max_data=1 << 22).data)
        for r in recs:
            if r.type == C.EOS_EC_PropValueChanged:
                self.props[r.prop] = r.value
            elif r.type == C.EOS_EC_AvailListChanged:
                self.avail[r.prop] = r.values
            elif r.type == C.EOS_EC_RequestObjectTransfer:
                self.pending.append(r)
        return recs

    def prepare(self, iso: float | None) -> None:
        self._op(C.OC_EOS_SetRemoteMode, 1)
        self._op(C.OC_EOS_SetEventMode, 1)
        for _ in range(10):
            self.poll()
            if C.EOS_DPC_ShutterSpeed in self.avail:
                break
            time.sleep(0.05)
        codes = [c for c in self.avail.get(C.EOS_DPC_ShutterSpeed, ()) if c not in _BULB_OR_AUTO]
        if not codes:
            raise CameraError(f"{self.uri}: the camera lists no shutter speeds (is the mode dial on M?)")
        self.speeds = sorted((shutter_code_to_s(c), c) for c in set(codes))
        self.s.eos_set_prop(C.EOS_DPC_CaptureDestination, C.EOS_CAPTUREDEST_PC)
        self._op(C.OC_EOS_PCHDDCapacity, 0x0FFFFFFF, 0x1000, 1)
        for _ in range(20):
            self.poll()
            if self.props.get(C.EOS_DPC_AvailableShots, 0) > 0:
                break
            time.sleep(0.05)
        if iso is not None:
            isos = [c for c in self.avail.get(C.EOS_DPC_ISOSpeed, ()) if c]
            if not isos:
                raise CameraError(f"{self.uri}: the camera lists no ISO values")
            best = min(isos, key=lambda c: abs(math.log2(iso_code_to_iso(c)) - math.log2(iso)))
            self.s.eos_set_prop(C.EOS_DPC_ISOSpeed, best)
            self.poll()

    def set_code(self, code: int) -> None:
        self.s.eos_set_prop(C.EOS_DPC_ShutterSpeed, code)
        self.last_io = time.monotonic()
        self.poll()  # lets the camera's cached values update (libgphoto2 does the same)

    def exposure_property_s(self) -> float | None:
        """ShutterSpeed as the camera's event data last reported it, seconds; None when unknown, Bulb or Auto."""
        code = self.props.get(C.EOS_DPC_ShutterSpeed)
        return shutter_code_to_s(code) if code is not None and code not in _BULB_OR_AUTO else None

    def trigger(self, timeout_s: float) -> int:
        """Release, collect the shot's RequestObjectTransfers (module docstring), return the preferred handle."""
        self._release_stragglers()
        self._op(C.OC_EOS_RemoteReleaseOn, 3, 1)
        self._op(C.OC_EOS_RemoteReleaseOff, 3)
        deadline = time.monotonic() + timeout_s
        seen, last = 0, 0.0  # last: when the latest transfer request came
        while True:
            now = time.monotonic()
            if len(self.pending) != seen:
                seen, last = len(self.pending), now
            if seen and (seen >= (self.files_per_shot or math.inf) or now >= last + GRACE_S):
                break
            if not seen and now > deadline:
                raise PTPTimeout(f"{self.uri}: no RequestObjectTransfer within {timeout_s:g} s of the release")
            if not self.poll():
                time.sleep(0.02)
        # among equals the latest: an earlier one may be a late request of the last shot
        files = sorted(reversed(self.pending), key=lambda r: is_raw_object(r.format, r.name) != self.prefer_raw)
        self.pending = []
        self.files_per_shot = len(files)
        rec, self.others = files[0], [r.handle for r in files[1:]]
        self._sizes = {rec.handle: (rec.size, rec.name)}
        return rec.handle

    def _release(self, handle: int) -> None:
        """TransferComplete for a RAM capture that is not downloaded (it frees the camera's RAM)."""
        try:
            self._op(C.OC_EOS_TransferComplete, handle)
        except PTPResponseError as exc:  # already gone: nothing left to free
            log.info("%s: releasing object 0x%08X: %s", self.uri, handle, exc)

    def _release_stragglers(self) -> None:
        """Release transfer requests that came after the last shot was collected; the count is learnt anew."""
        if self.pending:
            log.info("%s: %d late RequestObjectTransfer(s); releasing them", self.uri, len(self.pending))
            self.files_per_shot = None
        for rec in self.pending:
            self._release(rec.handle)
        self.pending = []

    def download(self, handle: int) -> tuple[bytes, str]:
        size, name = self._sizes[handle]
        if size <= 0 or size > (1 << 30):
            raise PTPProtocolError(f"{self.uri}: object 0x{handle:08X} has implausible size {size}")
        data = self.s.get_partial_chunks(C.OC_EOS_GetPartialObject, handle, size, CHUNK,
                                         source="RequestObjectTransfer", request=self._op)
        self._op(C.OC_EOS_TransferComplete, handle)
        for other in self.others:
            self._release(other)
        return data, name or f"IMG_{handle:04X}.JPG"

    def dispose(self, handle: int, others: Sequence[int] = ()) -> list[int]:
        """Nothing left to delete: TransferComplete released the RAM captures (all of them are returned)."""
        return [handle, *others]
