"""PTP transactions and sessions over any transport (ISO 15740 §9; libgphoto2 ``ptp.c``).

A :class:`Transport` moves one transaction (operation request, optional data
phase, response) and delivers events; :class:`PTPSession` numbers
transactions, opens the session (SessionID 1 sent with TransactionID 0, the
first real transaction then uses 1 — ``ptp_opensession`` L1955-1979) and maps
response codes to errors.

Recovery policy (the documented behaviour):

* **DeviceBusy (0x2019)**: the same operation is re-sent after 20, 40, 80 …
  ms (capped at 0.5 s) up to ``busy_retries`` times (default 10, about 3 s
  in all), then :class:`PTPDeviceBusy`.
* **OpenSession**: SessionAlreadyOpened counts as success (as libgphoto2);
  InvalidTransactionID makes it try session ids 2…4, then ask the transport
  for a device reset (USB class request 0x66 + port reset; PTP/IP reconnect)
  and try once more.
* **Close**: no CloseSession is sent into a transport whose ``dirty``
  attribute says a failed transaction left bytes in its pipe (the command
  would be answered by those bytes); the transport is closed either way.
* **GetObject**: the data container's own length is trusted (as libgphoto2
  ``ptp_getobject`` does); the ObjectInfo size only caps it, with slack
  (:func:`object_limit`), so an ObjectInfo a few bytes off does not fail a
  download half-way through its data phase.
* **GetPartialObject** (0x101B; Canon EOS 0x9107) in chunks
  (:meth:`PTPSession.get_partial_chunks`): each data phase's own length
  decides, as for GetObject — a full chunk is asked for every time; a chunk
  that comes back short ends the object once the announced size has arrived,
  before that the next read decides (a camera may cap its chunks) and an
  empty one ends it, so an ObjectInfo size that is too small does not cut the
  file short and one that is too large costs one read, not a failure.  The same
  :func:`object_limit` caps the total; an object that ends exactly on a chunk
  boundary costs one more read at its end, and an error answer to that read
  (some bodies refuse an offset at the end instead of sending nothing) is
  taken as the end once the announced size has arrived.  A total that
  differs from the announced size is logged as a warning.
"""

from __future__ import annotations

import logging
import struct
import time
from dataclasses import dataclass
from typing import Callable, Protocol

from . import codes as C
from .container import MAX_CONTAINER
from .datasets import DeviceInfo, DevicePropDesc, ObjectInfo, Reader, pack_value
from .errors import PTPDeviceBusy, PTPError, PTPProtocolError, PTPResponseError

log = logging.getLogger("hdrcap.ptp")

__all__ = ["Transport", "Response", "Event", "PTPSession", "object_limit"]


def object_limit(size: int) -> int:
    """Largest GetObject data phase accepted for an ObjectInfo size: ``size`` + max(25 %, 1 MiB), ≤ 1 GiB."""
    return min(max(int(size), 0) + max(int(size) // 4, 1 << 20), MAX_CONTAINER)


@dataclass(frozen=True)
class Response:
    code: int
    params: tuple[int, ...]
    data: bytes


@dataclass(frozen=True)
class Event:
    code: int
    tid: int
    params: tuple[int, ...]


class Transport(Protocol):
    """What :class:`PTPSession` needs from USB or PTP/IP.

    A transport may also have ``dirty`` (bool): True when a failed transaction
    left bytes in its pipe that could not be cleared, so that no further
    request (CloseSession included) should go through it.
    """

    description: str

    def transaction(self, op: int, params: tuple[int, ...], tid: int, data_out: bytes | None,
                    max_data: int) -> Response:
        """Send the request (and data-out), read data-in (≤ ``max_data`` bytes) and the response."""
        ...

    def event(self, timeout_s: float) -> Event | None:
        """The next event, or None after ``timeout_s``."""
        ...

    def reset(self) -> None:
        """Transport-level recovery of a stuck device (USB device reset, PTP/IP reconnect)."""
        ...

    def close(self) -> None:
        ...


class PTPSession:
    """One PTP session on a transport; the typed operations hdrcap uses."""

    def __init__(self, transport: Transport, busy_retries: int = 10, busy_delay_s: float = 0.02) -> None:
        self.t = transport
        self.busy_retries = int(busy_retries)
        self.busy_delay_s = float(busy_delay_s)
        self.tid = 0
        self.session_id = 0
        self.info: DeviceInfo | None = None
        self.busy_retried = 0  # how many DeviceBusy answers were absorbed (for logs and tests)

    # -- transactions ----------------------------------------------------
    def _next_tid(self) -> int:
        tid = self.tid
        self.tid = (self.tid + 1) & 0xFFFFFFFF
        if self.tid == 0xFFFFFFFF:  # 0xFFFFFFFF is reserved for "no transaction"
            self.tid = 1
        return tid

    def request(self, op: int, *params: int, data_out: bytes | None = None, max_data: int = 1 << 30,
                ok: tuple[int, ...] = (C.RC_OK,)) -> Response:
        """Run one operation; retries DeviceBusy, raises :class:`PTPResponseError` for other failures."""
        delay = self.busy_delay_s
        for attempt in range(self.busy_retries + 1):
            resp = self.t.transaction(op, tuple(params), self._next_tid(), data_out, max_data)
            if resp.code != C.RC_DeviceBusy:
                break
            if attempt == self.busy_retries:
                raise PTPDeviceBusy(
                    f"{self.t.description}: operation 0x{op:04X} still DeviceBusy after "
                    f"{self.busy_retries} retries", resp.code, op)
            self.busy_retried += 1
            log.info("operation 0x%04X: DeviceBusy, retrying in %.0f ms", op, delay * 1e3)
            time.sleep(delay)
            delay = min(delay * 2, 0.5)
        if resp.code not in ok:
            raise PTPResponseError(
                f"{self.t.description}: operation 0x{op:04X} failed: {C.response_name(resp.code)}", resp.code, op)
        return resp

    # -- session -----------------------------------------------------------
    def open(self) -> DeviceInfo:
        """GetDeviceInfo, then OpenSession with the recovery described in the module docstring."""
        self.tid = 0
        self.info = DeviceInfo.unpack(self.request(C.OC_GetDeviceInfo).data)
        for reset_done in (False, True):
            for sid in (1, 2, 3, 4):
                self.tid = 0
                resp = self.request(C.OC_OpenSession, sid,
                                    ok=(C.RC_OK, C.RC_SessionAlreadyOpened, C.RC_InvalidTransactionID))
                if resp.code != C.RC_InvalidTransactionID:
                    self.session_id = sid
                    self.tid = 1
                    return self.info
                log.info("OpenSession(%d): InvalidTransactionID", sid)
            if not reset_done:
                log.warning("%s: session stuck, resetting the device", self.t.description)
                self.t.reset()
        raise PTPError(f"{self.t.description}: cannot open a PTP session (InvalidTransactionID after a reset)")

    def close(self) -> None:
        try:
            if self.session_id and not getattr(self.t, "dirty", False):
                self.request(C.OC_CloseSession)
        except PTPError:
            pass
        finally:
            self.session_id = 0
            self.t.close()

    # -- typed operations --------------------------------------------------
    def supports(self, op: int) -> bool:
        return self.info is not None and op in self.info.operations

    def get_prop_desc(self, prop: int) -> DevicePropDesc:
        desc = DevicePropDesc.unpack(self.request(C.OC_GetDevicePropDesc, prop, max_data=1 << 20).data)
        if desc.code != prop:
            raise PTPError(f"{self.t.description}: asked for property 0x{prop:04X}, got 0x{desc.code:04X}")
        return desc

    def get_prop_value(self, prop: int, datatype: int) -> int | str | list[int]:
        data = self.request(C.OC_GetDevicePropValue, prop, max_data=1 << 20).data
        return Reader(data, f"property 0x{prop:04X} value").value(datatype, "value")

    def set_prop_value(self, prop: int, datatype: int, value: int) -> None:
        self.request(C.OC_SetDevicePropValue, prop, data_out=pack_value(datatype, value))

    def initiate_capture(self) -> None:
        self.request(C.OC_InitiateCapture, 0, 0)

    def object_info(self, handle: int) -> ObjectInfo:
        return ObjectInfo.unpack(self.request(C.OC_GetObjectInfo, handle, max_data=1 << 16).data)

    def get_object(self, handle: int, size: int) -> bytes:
        """GetObject; the data container's length decides, ``size`` (ObjectInfo) caps it with :func:`object_limit`."""
        data = self.request(C.OC_GetObject, handle, max_data=object_limit(size)).data
        if not data:
            raise PTPError(f"{self.t.description}: object 0x{handle:08X}: empty data phase, ObjectInfo said {size}")
        if len(data) != size:
            log.info("%s: object 0x%08X: %d bytes, ObjectInfo said %d; keeping what the camera sent",
                     self.t.description, handle, len(data), size)
        return data

    def get_partial_object(self, op: int, handle: int, offset: int, count: int) -> bytes:
        return self.request(op, handle, offset, count, max_data=count).data

    def get_partial_chunks(self, op: int, handle: int, size: int, chunk: int, source: str = "ObjectInfo",
                           request: Callable[..., Response] | None = None) -> bytes:
        """A whole object by GetPartialObject-style reads (``op`` 0x101B or EOS 0x9107; params handle, offset,
        max bytes) of ``chunk`` bytes, until one comes back short once the announced size is reached, or
        empty (a camera may cap its chunks below ``chunk``; module docstring).

        ``size`` is what ``source`` (ObjectInfo, an EOS RequestObjectTransfer) announced; it only caps the total,
        with :func:`object_limit`.  ``request`` replaces :meth:`request` (the EOS driver's keep-alive wrapper).
        """
        req = request or self.request
        where = f"{self.t.description}: object 0x{handle:08X}"
        limit = object_limit(size)
        data = bytearray()
        while True:
            offset = len(data)
            n = min(int(chunk), limit + 1 - offset)  # one byte past the cap: more than the cap is an error
            try:
                resp = req(op, handle, offset, n, max_data=n)
            except PTPResponseError as exc:
                # the read at the end of an object of whole chunks, refused rather than answered empty
                if offset == 0 or offset != size or exc.code in (C.RC_SessionNotOpen, C.RC_DeviceBusy):
                    raise
                log.info("%s: read at its end (offset %d) answered %s; taking the %d bytes as the object",
                         where, offset, C.response_name(exc.code), offset)
                break
            part = resp.data
            if len(part) > n:  # the transports refuse this already; never accept more than was asked for
                raise PTPProtocolError(f"{where}: partial read at {offset} gave {len(part)} bytes, asked for {n}")
            if resp.params and resp.params[0] != len(part):  # param 1: the bytes the camera says it sent
                log.info("%s: partial read at %d: response says %d bytes, data phase has %d; keeping the data",
                         where, offset, resp.params[0], len(part))
            data += part
            if len(data) > limit:
                raise PTPProtocolError(f"{where}: the partial reads' data exceeds {limit} bytes, {source} said {size}")
            # a short chunk ends the object once the announced size is reached; before that it may be a
            # camera that caps its chunks, so the next read decides (an empty one ends it)
            if not part or (len(part) < n and len(data) >= size):
                break
        if not data:
            raise PTPProtocolError(f"{where}: empty partial read at offset 0, {source} said {size}")
        if len(data) != size:
            log.warning("%s: %d bytes, %s said %d; keeping what the camera sent", where, len(data), source, size)
        return bytes(data)

    def delete_object(self, handle: int) -> None:
        self.request(C.OC_DeleteObject, handle, 0)

    def eos_set_prop(self, prop: int, value: int) -> None:
        """Canon EOS SetDevicePropValueEx: ``[u32 size=12][u32 prop][u32 value]`` (ptp.c L3918-3980)."""
        self.request(C.OC_EOS_SetDevicePropValueEx, data_out=struct.pack("<III", 12, prop, value & 0xFFFFFFFF))
