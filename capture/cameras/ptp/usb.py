"""``ptp-usb://``: PTP over USB bulk pipes (USB Still Image Capture Device Definition 1.0) on pyusb.

The camera's interface of class 6 (Still Image) gives one bulk-IN, one
bulk-OUT and one interrupt-IN endpoint; a device lacking any of them is
refused (as ptpy's ``__setup_device``).  A kernel driver bound to the
interface is detached before claiming.  Containers are
:mod:`capture.cameras.ptp.container`; a data phase whose length is a multiple of
wMaxPacketSize is terminated by a zero-length packet, and a stray ZLP at the
start of a read is skipped (libgphoto2 ``usb.c`` L189-191, L216-219).  A
data container with length 0xFFFFFFFF is read until a short packet.  Reads
follow libusb: a bulk read ends when its buffer is full or a short packet
(a ZLP included) arrives, and the ZLP that ends a short read is consumed by
it, so a read that returns less than it asked for ended the transfer; a ZLP
is only seen as a read of its own after a read that exactly filled its
buffer.

Recovery (documented behaviour): a stalled endpoint (EPIPE) is cleared with
CLEAR_FEATURE(HALT) and the transfer retried once (``usb.c`` L87-93,
L224-230); :meth:`USBTransport.reset` sends the class Device Reset Request
(0x66) and resets the port — :class:`~capture.cameras.ptp.session.PTPSession` uses it
when OpenSession keeps failing.  A transaction that fails half-way (a
protocol error or a timeout) leaves the rest of its data phase and its
response in the pipe; :meth:`USBTransport.transaction` then follows the Still
Image class's cancellation (USB Still Image Capture Device Definition §5.2.1,
§5.2.4; libgphoto2 ``usb.c`` L628-688): Cancel Request (0x64, data u16 0x4001
CancelTransaction + u32 TransactionID), Get Device Status (0x67) polled until
OK (clearing the endpoints it reports as stalled), then the bulk-IN pipe
drained until a read times out.  A camera that refuses the cancel or stays
busy gets the Device Reset Request (0x66) and a second drain; a pipe that is
still not quiet after that is marked :attr:`USBTransport.dirty`, and
:meth:`~capture.cameras.ptp.session.PTPSession.close` then sends no CloseSession into
it.  Claiming the interface drains the pipe the same way (until a read times
out, not a fixed count).  When another process has claimed the interface
(EBUSY), :class:`~capture.cameras.ptp.errors.PTPDeviceHeld` names it, found by
scanning ``/proc/*/fd`` for the device node ``/dev/bus/usb/BBB/DDD``.

URIs: ``ptp-usb://`` (the first PTP device), ``ptp-usb://VVVV:PPPP`` (USB
vendor:product in hex), ``ptp-usb://BUS/ADDRESS`` (decimal).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import struct
import time
from pathlib import Path
from typing import Any

from . import codes as C
from .container import HEADER, UNKNOWN_LENGTH, pack_container, params_of, parse_header, unpack_params
from .errors import PTPDeviceHeld, PTPDisconnected, PTPError, PTPProtocolError, PTPTimeout
from .session import Event, Response

log = logging.getLogger("hdrcap.ptp")

__all__ = ["USBTransport", "find_ptp_devices", "processes_holding", "device_node", "select_device",
           "PTP_INTERFACE_CLASS"]

PTP_INTERFACE_CLASS = 6
READLEN = 512 * 1024  # bulk read size (libgphoto2 usb.c L239)
NORMAL_TIMEOUT_MS = 20_000  # library.c L56
CAPTURE_TIMEOUT_MS = 100_000  # library.c L58
REQ_CANCEL, REQ_DEVICE_RESET, REQ_GET_DEVICE_STATUS = 0x64, 0x66, 0x67
DRAIN_QUIET_MS = 100  # a drain ends at the first read that waits this long for nothing
DRAIN_BUDGET_S = 10.0  # … or gives up after this long (a camera that keeps sending)
STATUS_WAIT_S = 3.0  # Get Device Status is polled this long for OK after a cancel or reset
_CLASS_INTERFACE_OUT, _CLASS_INTERFACE_IN = 0x21, 0xA1
_SLOW_OPS = {C.OC_InitiateCapture, C.OC_GetObject, C.OC_GetPartialObject, C.OC_EOS_GetPartialObject,
             C.OC_EOS_RemoteReleaseOn}


def _usb():
    import usb.core
    import usb.util

    return usb


def find_ptp_devices() -> list[Any]:
    """USB devices with a class-6 interface (pyusb; raises :class:`PTPError` when libusb is missing)."""
    usb = _usb()
    try:
        return list(usb.core.find(find_all=True, custom_match=_has_ptp_interface) or [])
    except usb.core.NoBackendError:
        raise PTPError("ptp-usb: pyusb found no libusb backend (install libusb-1.0)") from None


def _has_ptp_interface(dev: Any) -> bool:
    try:
        return any(intf.bInterfaceClass == PTP_INTERFACE_CLASS for cfg in dev for intf in cfg)
    except Exception:  # a device we may not even read descriptors of
        return False


def device_node(dev: Any) -> str:
    return f"/dev/bus/usb/{int(dev.bus):03d}/{int(dev.address):03d}"


def processes_holding(path: str, proc_root: str = "/proc") -> list[tuple[int, str]]:
    """(pid, command name) of every process with an open file descriptor on ``path``."""
    try:
        target = os.path.realpath(path)
    except OSError:
        return []
    out = []
    for entry in Path(proc_root).iterdir() if Path(proc_root).is_dir() else []:
        if not entry.name.isdigit():
            continue
        try:
            fds = list((entry / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(fd) == target:
                    name = (entry / "comm").read_text().strip() or "?"
                    out.append((int(entry.name), name))
                    break
            except OSError:
                continue
    return out


def select_device(spec: str, devices: list[Any]) -> Any:
    """Pick the device a ``ptp-usb://`` URI names from ``devices``."""
    spec = spec.strip().strip("/")
    if not devices:
        raise PTPError("ptp-usb: no USB camera with a PTP (class 6) interface is connected")
    if not spec:
        return devices[0]
    if ":" in spec:
        vid_s, _, pid_s = spec.partition(":")
        try:
            vid, pid = int(vid_s, 16), int(pid_s, 16)
        except ValueError:
            raise PTPError(f"ptp-usb://{spec}: expected VVVV:PPPP in hex") from None
        match = [d for d in devices if d.idVendor == vid and d.idProduct == pid]
    elif "/" in spec:
        bus_s, _, addr_s = spec.partition("/")
        try:
            bus, addr = int(bus_s), int(addr_s)
        except ValueError:
            raise PTPError(f"ptp-usb://{spec}: expected BUS/ADDRESS in decimal") from None
        match = [d for d in devices if d.bus == bus and d.address == addr]
    else:
        raise PTPError(f"ptp-usb://{spec}: expected VVVV:PPPP or BUS/ADDRESS")
    if not match:
        raise PTPError(f"ptp-usb://{spec}: no such PTP device connected")
    return match[0]


class USBTransport:
    """Bulk/interrupt transport on one pyusb device (or an object with the same methods)."""

    def __init__(self, dev: Any, timeout_ms: int = NORMAL_TIMEOUT_MS, capture_timeout_ms: int = CAPTURE_TIMEOUT_MS):
        self.usb = _usb()
        self.dev = dev
        self.timeout_ms, self.capture_timeout_ms = int(timeout_ms), int(capture_timeout_ms)
        self.description = f"ptp-usb://{int(dev.bus)}/{int(dev.address)}"
        self.usb_vendor = int(getattr(dev, "idVendor", 0) or 0)
        self.halts_cleared = 0
        self.resets = 0
        self.cancels = 0
        #: True when a failed transaction left bytes in the pipe that neither a cancel nor a reset cleared.
        self.dirty = False
        self._setup()

    # -- setup ---------------------------------------------------------------
    def _setup(self) -> None:
        u = self.usb.util
        try:
            cfg = self.dev.get_active_configuration()
        except self.usb.core.USBError:
            self.dev.set_configuration()
            cfg = self.dev.get_active_configuration()
        intf = next((i for i in cfg if i.bInterfaceClass == PTP_INTERFACE_CLASS), None)
        if intf is None:
            raise PTPError(f"{self.description}: no PTP (class 6) interface")
        self.intf = int(intf.bInterfaceNumber)
        eps = list(intf)

        def pick(direction: int, etype: int):
            return next((e for e in eps if u.endpoint_direction(e.bEndpointAddress) == direction
                         and u.endpoint_type(e.bmAttributes) == etype), None)

        self.ep_in = pick(u.ENDPOINT_IN, u.ENDPOINT_TYPE_BULK)
        self.ep_out = pick(u.ENDPOINT_OUT, u.ENDPOINT_TYPE_BULK)
        self.ep_int = pick(u.ENDPOINT_IN, u.ENDPOINT_TYPE_INTR)
        missing = [n for n, e in (("bulk-IN", self.ep_in), ("bulk-OUT", self.ep_out),
                                  ("interrupt-IN", self.ep_int)) if e is None]
        if missing:
            raise PTPError(f"{self.description}: PTP interface lacks the {', '.join(missing)} endpoint")
        self.packet = int(self.ep_in.wMaxPacketSize) or 512
        try:
            with contextlib.suppress(NotImplementedError):  # backends without the call (not Linux)
                if self.dev.is_kernel_driver_active(self.intf):
                    self.dev.detach_kernel_driver(self.intf)
        except self.usb.core.USBError as exc:
            self._raise_claim(exc)
        try:
            u.claim_interface(self.dev, self.intf)
        except self.usb.core.USBError as exc:
            self._raise_claim(exc)
        if not self._drain():
            log.warning("%s: bulk-IN pipe still busy after %g s of draining; sending Device Reset Request",
                        self.description, DRAIN_BUDGET_S)
            self._class_out(REQ_DEVICE_RESET)
            if not (self._wait_idle() and self._drain()):
                raise PTPDisconnected(f"{self.description}: the camera stays busy or keeps sending on bulk-IN after "
                                      "a Device Reset Request (unplug it or switch it off and on)")

    def _drain(self) -> bool:
        """Read and drop bulk-IN until a read times out (True), or False after :data:`DRAIN_BUDGET_S`.

        What a broken transaction left behind (the rest of a data phase, its
        response) is dropped; a stall is cleared on the way; other USB errors
        raise :class:`PTPDisconnected`.
        """
        deadline = time.monotonic() + DRAIN_BUDGET_S
        dropped = 0
        while time.monotonic() < deadline:
            try:
                dropped += len(self.dev.read(self.ep_in.bEndpointAddress, READLEN, DRAIN_QUIET_MS))
            except self.usb.core.USBTimeoutError:
                if dropped:
                    log.info("%s: dropped %d stale bytes from bulk-IN", self.description, dropped)
                return True
            except self.usb.core.USBError as exc:
                if exc.errno != errno.EPIPE:
                    raise PTPDisconnected(f"{self.description}: USB transfer failed while draining: {exc}") from None
                self.dev.clear_halt(self.ep_in.bEndpointAddress)
                self.halts_cleared += 1
        return False

    # -- class requests (USB Still Image Capture Device Definition §5.2) -----------
    def _class_out(self, request: int, data: bytes | None = None) -> bool:
        """A class request to the interface (Cancel 0x64, Device Reset 0x66); False where the camera refuses it."""
        try:
            self.dev.ctrl_transfer(_CLASS_INTERFACE_OUT, request, 0, self.intf, data, self.timeout_ms)
            return True
        except self.usb.core.USBError:
            return False

    def device_status(self) -> tuple[int, tuple[int, ...]] | None:
        """Get Device Status (0x67): ``(code, stalled endpoint addresses)``, None where it is not offered.

        Data: u16 wLength, u16 Code (a PTP response code: OK, DeviceBusy …),
        then u32 endpoint addresses the host must clear a halt on (§5.2.4).
        """
        try:
            raw = bytes(self.dev.ctrl_transfer(_CLASS_INTERFACE_IN, REQ_GET_DEVICE_STATUS, 0, self.intf, 64,
                                               self.timeout_ms))
        except self.usb.core.USBError:
            return None
        if len(raw) < 4:
            return None
        length, code = struct.unpack_from("<HH", raw)
        n = max(min(length, len(raw)) - 4, 0) // 4
        return code, struct.unpack_from(f"<{n}I", raw, 4)

    def _wait_idle(self) -> bool:
        """Poll Get Device Status until OK with no stalled endpoint (clearing those it names); False on timeout."""
        deadline = time.monotonic() + STATUS_WAIT_S
        while True:
            status = self.device_status()
            if status is None:  # not offered: the drain alone has to tell
                return True
            code, stalled = status
            for ep in stalled:
                try:
                    self.dev.clear_halt(ep & 0xFF)
                    self.halts_cleared += 1
                except self.usb.core.USBError:
                    return False
            if code == C.RC_OK and not stalled:
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)

    def _abort(self, tid: int, exc: Exception) -> None:
        """Return the pipes to idle after transaction ``tid`` failed half-way (module docstring, Recovery).

        Never raises: the error that led here is the one to report.
        """
        self.cancels += 1
        log.warning("%s: %s; cancelling transaction %d", self.description, exc, tid)
        try:
            if (self._class_out(REQ_CANCEL, struct.pack("<HI", C.EC_CancelTransaction, tid))
                    and self._wait_idle() and self._drain()):
                self.dirty = False
                return
            log.warning("%s: cancel did not clear the pipe; sending Device Reset Request", self.description)
            self._class_out(REQ_DEVICE_RESET)
            self.dirty = not (self._wait_idle() and self._drain())
        except Exception:  # a camera that drops off the bus now: the next call reports that
            self.dirty = True

    def _raise_claim(self, exc: Exception) -> None:
        if getattr(exc, "errno", None) in (errno.EBUSY, errno.EACCES, errno.EPERM):
            node = device_node(self.dev)
            holders = [p for p in processes_holding(node) if p[0] != os.getpid()]
            if getattr(exc, "errno", None) == errno.EBUSY:
                who = (", ".join(f"{name} (pid {pid})" for pid, name in holders)
                       if holders else "another program (e.g. gvfs-gphoto2-volume-monitor)")
                raise PTPDeviceHeld(f"{self.description}: the camera ({node}) is in use by {who}; "
                                    "quit it or unmount the camera, then retry") from None
            raise PTPDeviceHeld(f"{self.description}: no permission to open {node} "
                                "(add a udev rule or run as a member of the plugdev group)") from None
        raise PTPDisconnected(f"{self.description}: cannot claim the PTP interface: {exc}") from None

    # -- raw transfers --------------------------------------------------------
    def _io(self, fn, ep, arg, timeout_ms: int):
        """One transfer; EPIPE → clear-halt and retry once; timeouts and unplugging mapped to PTP errors."""
        usb = self.usb
        for attempt in (0, 1):
            try:
                return fn(ep.bEndpointAddress, arg, timeout_ms)
            except usb.core.USBTimeoutError:
                raise PTPTimeout(f"{self.description}: no answer within {timeout_ms / 1000:g} s") from None
            except usb.core.USBError as exc:
                if exc.errno == errno.EPIPE and attempt == 0:
                    self.dev.clear_halt(ep.bEndpointAddress)
                    self.halts_cleared += 1
                    continue
                if exc.errno in (errno.ENODEV, errno.EIO, errno.ENOENT, None) or attempt == 1:
                    raise PTPDisconnected(f"{self.description}: USB transfer failed: {exc}") from None
                raise PTPError(f"{self.description}: USB transfer failed: {exc}") from None
        raise AssertionError("unreachable")

    def _write(self, data: bytes, timeout_ms: int) -> None:
        self._io(self.dev.write, self.ep_out, data, timeout_ms)
        if len(data) % int(self.ep_out.wMaxPacketSize or 512) == 0:
            self._io(self.dev.write, self.ep_out, b"", timeout_ms)  # zero-length packet ends the transfer

    def _read(self, size: int, timeout_ms: int) -> bytes:
        return bytes(self._io(self.dev.read, self.ep_in, size, timeout_ms))

    def _read_container(self, max_data: int, timeout_ms: int) -> tuple[int, int, int, bytes]:
        """One container from bulk-IN; a read that returns less than it asked for ended the transfer (libusb)."""
        buf = self._read(READLEN, timeout_ms)
        if not buf:  # the ZLP after a previous transfer that exactly filled its last read
            buf = self._read(READLEN, timeout_ms)
        length, ctype, code, tid = parse_header(buf, max_length=max_data + HEADER.size)
        out = bytearray(buf)
        ended = len(buf) < READLEN
        if length == UNKNOWN_LENGTH:
            while not ended:
                chunk = self._read(READLEN, timeout_ms)
                ended = len(chunk) < READLEN
                out += chunk
                if len(out) > max_data + HEADER.size:
                    raise PTPProtocolError(f"{self.description}: open-ended data phase exceeds {max_data} bytes")
        else:
            while len(out) < length:
                if ended:
                    raise PTPProtocolError(f"{self.description}: container announced {length} bytes, transfer "
                                           f"ended after {len(out)}")
                want = -(-min(READLEN, length - len(out)) // self.packet) * self.packet
                chunk = self._read(want, timeout_ms)
                ended = len(chunk) < want
                out += chunk
            if len(out) != length:
                raise PTPProtocolError(f"{self.description}: container length field {length}, "
                                       f"{len(out)} bytes received")
        return ctype, code, tid, bytes(out[HEADER.size:])

    # -- Transport -------------------------------------------------------------
    def transaction(self, op: int, params: tuple[int, ...], tid: int, data_out: bytes | None,
                    max_data: int) -> Response:
        """One transaction; a protocol error or timeout half-way cancels it (:meth:`_abort`) before it is raised."""
        try:
            return self._transaction(op, params, tid, data_out, max_data)
        except (PTPProtocolError, PTPTimeout) as exc:
            self._abort(tid, exc)
            raise

    def _transaction(self, op: int, params: tuple[int, ...], tid: int, data_out: bytes | None,
                     max_data: int) -> Response:
        timeout = self.capture_timeout_ms if op in _SLOW_OPS else self.timeout_ms
        self._write(pack_container(C.CT_COMMAND, op, tid, params_of(*params)), timeout)
        if data_out is not None:
            self._write(pack_container(C.CT_DATA, op, tid, data_out), timeout)
        data = b""
        ctype, code, rtid, payload = self._read_container(max_data, timeout)
        if ctype == C.CT_DATA:
            if code != op or rtid != tid:
                raise PTPProtocolError(f"{self.description}: data container for 0x{code:04X}/transaction {rtid}, "
                                       f"expected 0x{op:04X}/{tid}")
            data = payload
            ctype, code, rtid, payload = self._read_container(0, timeout)
        if ctype != C.CT_RESPONSE:
            raise PTPProtocolError(f"{self.description}: expected a response container for 0x{op:04X}, "
                                   f"got container type {ctype}")
        if rtid != tid:
            raise PTPProtocolError(f"{self.description}: response for transaction {rtid}, expected {tid}")
        return Response(code, unpack_params(payload), data)

    def event(self, timeout_s: float) -> Event | None:
        """One event container from the interrupt pipe (Canon may split it over several reads)."""
        try:
            buf = bytes(self.dev.read(self.ep_int.bEndpointAddress, 64, max(int(timeout_s * 1000), 1)))
        except self.usb.core.USBTimeoutError:
            return None
        except self.usb.core.USBError as exc:
            raise PTPDisconnected(f"{self.description}: interrupt pipe failed: {exc}") from None
        if not buf:
            return None
        length, ctype, code, tid = parse_header(buf)
        while len(buf) < length:
            more = self._io(self.dev.read, self.ep_int, 64, self.timeout_ms)
            if not len(more):
                break
            buf += bytes(more)
        if ctype != C.CT_EVENT or len(buf) != length:
            raise PTPProtocolError(f"{self.description}: malformed event container (type {ctype}, "
                                   f"length field {length}, {len(buf)} bytes)")
        return Event(code, tid, unpack_params(buf[HEADER.size:]))

    def reset(self) -> None:
        """Class Device Reset Request (0x66), then a USB port reset and a fresh claim."""
        self.resets += 1
        self._class_out(REQ_DEVICE_RESET)
        self.dirty = False
        try:
            self.dev.reset()
        except self.usb.core.USBError as exc:
            raise PTPDisconnected(f"{self.description}: USB reset failed: {exc}") from None
        self._setup()

    def close(self) -> None:
        try:
            self.usb.util.release_interface(self.dev, self.intf)
            self.usb.util.dispose_resources(self.dev)
        except Exception:  # closing must never mask the error that led here
            pass


