"""The simulated PTP camera's transports, for tests: real protocol bytes over PTP/IP and fake USB endpoints.

Both carry the transactions of a :class:`ptp_sim_device.SimResponder` (the camera's PTP logic) and
apply its :class:`ptp_sim_device.Misbehaviour` switches that belong to the link (``disconnect``,
``malformed``, ``wrong_length``, ``stall``); ISO 15740 (PTP) and CIPA DC-005 (PTP/IP) frame the bytes,
the USB Still Image Capture Device Definition the class requests.

Transports: :class:`SimPTPIPServer` (127.0.0.1, an ephemeral port, threads
with socket timeouts; it stops by itself after ``idle_s`` without a client)
and :class:`FakeUSBDevice` (the subset of ``usb.core.Device`` the USB
transport calls, with bulk-IN/OUT and interrupt endpoints and ZLPs).  Its
bulk-IN reads follow libusb: a read ends when its buffer is full or a short
packet arrives, and a ZLP that ends a short read is consumed by it — a ZLP
is a read of its own only after a read that exactly filled its buffer.  It
answers the Still Image class requests: Cancel (0x64; the camera stops the
data phase, what its FIFO already holds still arrives, the response is
dropped, bulk-IN stalls, and Get Device Status says DeviceBusy twice, then
TransactionCanceled naming the stalled endpoint until its halt is cleared,
then OK), Device Reset (0x66; pipes flushed, session closed) and Get Device
Status (0x67); any other control request stalls (``class_cancel=False``: the
Cancel Request too, as on a camera that does not offer it).
``unknown_length=True`` sends every data-in container with length
0xFFFFFFFF (read until a short packet), as some bodies do; ``vendor`` and
``product`` are the USB ids.
"""

from __future__ import annotations

import errno
import socket
import struct
import threading
import time

from capture.cameras.ptp import codes as C
from capture.cameras.ptp.container import HEADER, UNKNOWN_LENGTH, pack_container, params_of, parse_container, unpack_params
from capture.cameras.ptp.errors import PTPDisconnected
from capture.cameras.ptp.ip import PKT, decode_name, encode_name, read_packet, send_packet
from ptp_sim_device import SimResponder

__all__ = ["SimPTPIPServer", "FakeUSBDevice"]

_DATA_OUT_OPS = {C.OC_SetDevicePropValue, C.OC_EOS_SetDevicePropValueEx}


class _Drop(Exception):
    """Internal: the simulated link goes down now."""


class SimPTPIPServer:
    """PTP/IP responder on 127.0.0.1 (ephemeral port); ``with SimPTPIPServer(...) as srv: srv.uri``."""

    def __init__(self, responder: SimResponder, idle_s: float = 30.0, ping_every_s: float | None = None) -> None:
        self.r = responder
        self.idle_s = float(idle_s)
        self.ping_every_s = ping_every_s
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.uri = f"ptpip://127.0.0.1:{self.port}"
        self.stop_flag = threading.Event()
        self.connections = 0
        self.client_name = ""
        self.client_guid = b""
        self.pongs = 0
        self._cmd: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        t = threading.Thread(target=self._accept_loop, name="sim-ptpip-accept", daemon=True)
        t.start()
        self._threads.append(t)

    def __enter__(self) -> "SimPTPIPServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        self.stop_flag.set()
        try:
            self.sock.close()
        except OSError:
            pass
        for t in self._threads:
            t.join(timeout=2.0)

    def _accept_loop(self) -> None:
        last = time.monotonic()
        pending_cmd: dict[int, socket.socket] = {}
        while not self.stop_flag.is_set() and time.monotonic() - last < self.idle_s:
            try:
                conn, _ = self.sock.accept()
            except (socket.timeout, OSError):
                continue
            last = time.monotonic()
            conn.settimeout(5.0)
            try:
                ptype, payload = read_packet(conn)
            except Exception:
                conn.close()
                continue
            if ptype == PKT.InitCommandRequest:
                self.connections += 1
                self.client_guid = payload[:16]
                self.client_name = decode_name(payload[16:], "Init_Command_Request")[0]
                number = self.connections
                send_packet(conn, PKT.InitCommandAck, struct.pack("<I", number) + b"S" * 16 + encode_name("SimPTP")
                            + struct.pack("<I", 0x00010000))
                pending_cmd[number] = conn
            elif ptype == PKT.InitEventRequest and len(payload) == 4:
                number = struct.unpack("<I", payload)[0]
                cmd = pending_cmd.pop(number, None)
                if cmd is None:
                    send_packet(conn, PKT.InitFail, struct.pack("<I", 3))
                    conn.close()
                    continue
                send_packet(conn, PKT.InitEventAck)
                self.r.reset()
                stop = threading.Event()
                for target, s in ((self._serve_cmd, cmd), (self._serve_events, conn)):
                    t = threading.Thread(target=target, args=(s, stop, cmd, conn), daemon=True)
                    t.start()
                    self._threads.append(t)
            else:
                conn.close()

    def _serve_cmd(self, sock: socket.socket, stop: threading.Event, cmd: socket.socket, evt: socket.socket) -> None:
        sock.settimeout(0.2)
        try:
            while not self.stop_flag.is_set() and not stop.is_set():
                try:
                    ptype, payload = read_packet(sock, max_payload=1 << 20)
                except Exception as exc:  # timeout: keep waiting; anything else: the client went away
                    if "timed out" in str(exc):
                        continue
                    return
                if ptype != PKT.OperationRequest or len(payload) < 10:
                    return
                phase, op, tid = struct.unpack_from("<IHI", payload)
                params = struct.unpack_from(f"<{(len(payload) - 10) // 4}I", payload, 10)
                data = None
                if phase == 2:
                    sock.settimeout(5.0)
                    ptype, sd = read_packet(sock)
                    total = struct.unpack_from("<IQ", sd)[1]
                    buf = bytearray()
                    while True:
                        ptype, pl = read_packet(sock, max_payload=1 << 20)
                        buf += pl[4:]
                        if ptype == PKT.EndData:
                            break
                    data = bytes(buf[:total])
                    sock.settimeout(0.2)
                code, rparams, out = self.r.handle(op, params, tid, data)
                self._reply(sock, op, tid, code, rparams, out)
        except (_Drop, PTPDisconnected, OSError):
            # a simulated drop, or the client closed/reset the connection mid-exchange: end quietly
            return
        finally:
            stop.set()
            for s in (cmd, evt):
                try:
                    s.close()
                except OSError:
                    pass

    def _reply(self, sock: socket.socket, op: int, tid: int, code: int, rparams: tuple, out: bytes | None) -> None:
        m = self.r.mis
        if out is not None:
            total = len(out)
            if m.wrong_length and self.r.is_download(op):
                m.wrong_length -= 1
                total += 100  # announce more than is sent
            send_packet(sock, PKT.StartData, struct.pack("<IQ", tid, total))
            if m.disconnect and self.r.is_download(op):
                m.disconnect -= 1
                send_packet(sock, PKT.Data, struct.pack("<I", tid) + out[: len(out) // 2])
                raise _Drop()
            chunk = 64 * 1024
            pieces = [out[i:i + chunk] for i in range(0, len(out), chunk)] or [b""]
            for piece in pieces[:-1]:
                send_packet(sock, PKT.Data, struct.pack("<I", tid) + piece)
            send_packet(sock, PKT.EndData, struct.pack("<I", tid) + pieces[-1])
        if m.malformed and op != C.OC_GetDeviceInfo:
            m.malformed -= 1
            # 3 bytes of parameter: not a whole u32
            sock.sendall(struct.pack("<II", 8 + 6 + 3, PKT.OperationResponse) + struct.pack("<HI", code, tid) + b"\0\0\0")
            return
        send_packet(sock, PKT.OperationResponse, struct.pack(f"<HI{len(rparams)}I", code, tid, *rparams))

    def _serve_events(self, sock: socket.socket, stop: threading.Event, cmd: socket.socket, evt: socket.socket) -> None:
        last_ping = time.monotonic()
        try:
            while not self.stop_flag.is_set() and not stop.is_set():
                ev = self.r.take_event(0.02)
                if ev is not None:
                    code, params = ev
                    send_packet(sock, PKT.Event, struct.pack(f"<HI{len(params)}I", code, 0xFFFFFFFF, *params))
                if self.ping_every_s and time.monotonic() - last_ping > self.ping_every_s:
                    send_packet(sock, PKT.ProbeRequest)
                    last_ping = time.monotonic()
                import select

                ready, _, _ = select.select([sock], [], [], 0)
                if ready:
                    ptype, _ = read_packet(sock)
                    if ptype == PKT.ProbeRequest:
                        send_packet(sock, PKT.ProbeResponse)
                    elif ptype == PKT.ProbeResponse:
                        self.pongs += 1
        except Exception:  # the client closed the event connection
            return
        finally:
            stop.set()


# ---------------------------------------------------------------------------------------------
class _Endpoint:
    def __init__(self, address: int, attributes: int, packet: int) -> None:
        self.bEndpointAddress, self.bmAttributes, self.wMaxPacketSize = address, attributes, packet


class _Interface(list):
    def __init__(self, number: int, cls: int, eps: list[_Endpoint]) -> None:
        super().__init__(eps)
        self.bInterfaceNumber, self.bInterfaceClass = number, cls


class _Ctx:
    def __init__(self, dev: "FakeUSBDevice") -> None:
        self.dev = dev

    def managed_claim_interface(self, device, interface) -> None:
        from usb.core import USBError

        if self.dev.held_by_other:
            raise USBError("Resource busy", errno=errno.EBUSY)
        self.dev.claimed = True
        if self.dev.dead:  # claiming after a drop stands for the camera re-enumerating
            self.dev.dead = False
            self.dev.in_q.clear()
            self.dev.out_buf.clear()

    def managed_release_interface(self, device, interface) -> None:
        self.dev.claimed = False

    def dispose(self, device, close_handle: bool = True) -> None:
        self.dev.claimed = False


class FakeUSBDevice:
    """Stands where a ``usb.core.Device`` would: class-6 interface, EP 0x81 bulk-IN, 0x02 bulk-OUT, 0x83 interrupt."""

    EP_IN, EP_OUT, EP_INT = 0x81, 0x02, 0x83
    #: Bytes of a data phase already in the camera's USB FIFO when a Cancel Request comes (they still arrive).
    FIFO = 16 * 1024

    def __init__(self, responder: SimResponder, packet: int = 512, bus: int = 1, address: int = 7,
                 kernel_driver: bool = True, vendor: int = 0x1D6B, product: int = 0x0104,
                 unknown_length: bool = False, class_cancel: bool = True) -> None:
        self.r = responder
        self.packet = packet
        self.bus, self.address, self.idVendor, self.idProduct = bus, address, vendor, product
        self.unknown_length = unknown_length  # data-in containers say length 0xFFFFFFFF (read to a short packet)
        self.class_cancel = class_cancel  # False: the camera stalls the Cancel Request (offers no cancel)
        self.iManufacturer = self.iProduct = 0
        self.cfg = [_Interface(0, 6, [_Endpoint(self.EP_IN, 2, packet), _Endpoint(self.EP_OUT, 2, packet),
                                      _Endpoint(self.EP_INT, 3, 64)])]
        self._ctx = _Ctx(self)
        self.kernel_driver = kernel_driver
        self.detached = False
        self.held_by_other = False
        self.claimed = False
        self.halted = False
        self.halts_cleared = 0
        self.resets = 0
        self.class_resets = 0
        self.cancelled: list[int] = []  # TransactionIDs of the Cancel Requests received
        self.cancel_polls = 0  # Get Device Status answers of DeviceBusy still to give after a cancel
        self.cancel_stall = False  # bulk-IN stalled by a cancel (Get Device Status names it)
        self.out_buf = bytearray()
        self.pending_cmd: tuple[int, tuple, int] | None = None
        self.in_q: list[bytes] = []
        self.zlps_received = 0
        self.dead = False

    # descriptors
    def __iter__(self):
        return iter([self.cfg])

    def get_active_configuration(self):
        return self.cfg

    def set_configuration(self, *a) -> None:
        return None

    def is_kernel_driver_active(self, n: int) -> bool:
        return self.kernel_driver and not self.detached

    def detach_kernel_driver(self, n: int) -> None:
        self.detached = True

    # control: the Still Image class requests (see the module docstring)
    def ctrl_transfer(self, bm, req, value, index, data=None, timeout=None):
        from usb.core import USBError

        if bm == 0x21 and req == 0x64 and self.class_cancel and data is not None and len(data) == 6 \
                and struct.unpack_from("<H", bytes(data))[0] == C.EC_CancelTransaction:
            self.cancelled.append(struct.unpack_from("<I", bytes(data), 2)[0])
            self._cancel()
            return 6
        if bm == 0x21 and req == 0x66:
            self.class_resets += 1
            self._flush()
            self.r.reset()
            return 0
        if bm == 0xA1 and req == 0x67:
            return bytearray(self._device_status())
        raise USBError("Pipe error", errno=errno.EPIPE)  # a request the camera does not know stalls ep 0

    def _cancel(self) -> None:
        """The camera stops the data phase: its FIFO still drains, the rest and the response are dropped."""
        head = self.in_q[0] if self.in_q and self.in_q[0] else b""
        self._flush()
        if head:
            self.in_q.append(head[: self.FIFO])
        self.cancel_polls = 2
        self.halted = self.cancel_stall = True

    def _device_status(self) -> bytes:
        """Get Device Status data: u16 wLength, u16 code, u32 stalled endpoint addresses."""
        if self.cancel_polls:
            self.cancel_polls -= 1
            return struct.pack("<HH", 4, C.RC_DeviceBusy)
        if self.cancel_stall and self.halted:
            return struct.pack("<HHI", 8, C.RC_TransactionCanceled, self.EP_IN)
        self.cancel_stall = False
        return struct.pack("<HH", 4, C.RC_OK)

    def _flush(self) -> None:
        self.in_q.clear()
        self.out_buf.clear()
        self.pending_cmd = None
        self.halted = self.cancel_stall = False
        self.cancel_polls = 0

    def clear_halt(self, ep: int) -> None:
        self.halted = False
        self.halts_cleared += 1

    def reset(self) -> None:
        self.resets += 1
        self.dead = False
        self._flush()
        self.r.reset()

    # bulk/interrupt
    def write(self, ep: int, data, timeout=None) -> int:
        from usb.core import USBError

        if self.dead:
            raise USBError("No such device", errno=errno.ENODEV)
        data = bytes(data)
        if not data:
            self.zlps_received += 1
            return 0
        self.out_buf += data
        while len(self.out_buf) >= HEADER.size:
            length = struct.unpack_from("<I", self.out_buf)[0]
            if len(self.out_buf) < length:
                break
            c = parse_container(bytes(self.out_buf[:length]))
            del self.out_buf[:length]
            if c.type == C.CT_COMMAND:
                if c.code in _DATA_OUT_OPS:
                    self.pending_cmd = (c.code, unpack_params(c.payload), c.tid)
                else:
                    self._run(c.code, unpack_params(c.payload), c.tid, None)
            elif c.type == C.CT_DATA and self.pending_cmd is not None:
                op, params, tid = self.pending_cmd
                self.pending_cmd = None
                self._run(op, params, tid, c.payload)
        return len(data)

    def _queue(self, blob: bytes) -> None:
        self.in_q.append(blob)
        if len(blob) % self.packet == 0:
            self.in_q.append(b"")  # ZLP

    def _run(self, op: int, params: tuple, tid: int, data: bytes | None) -> None:
        code, rparams, out = self.r.handle(op, params, tid, data)
        m = self.r.mis
        if out is not None:
            blob = pack_container(C.CT_DATA, op, tid, out)
            if self.unknown_length:
                blob = struct.pack("<I", UNKNOWN_LENGTH) + blob[4:]
            if m.wrong_length and self.r.is_download(op):
                m.wrong_length -= 1
                blob = struct.pack("<I", len(blob) + 100) + blob[4:]  # claims 100 bytes that never come
            if m.disconnect and self.r.is_download(op):
                m.disconnect -= 1
                self.in_q.append(blob[: len(blob) // 2])
                self.in_q.append(None)  # type: ignore[arg-type]  # the link dies here
                return
            self._queue(blob)
        resp = pack_container(C.CT_RESPONSE, code, tid, params_of(*rparams))
        if m.malformed and op != C.OC_GetDeviceInfo:
            m.malformed -= 1
            resp = struct.pack("<I", len(resp) + 2) + resp[4:] + b"\0\0"  # 12 + 4n + 2 bytes
        if m.stall:
            m.stall -= 1
            self.halted = True
        self._queue(resp)

    def read(self, ep: int, size: int, timeout=None):
        from usb.core import USBError, USBTimeoutError

        if self.dead:
            raise USBError("No such device", errno=errno.ENODEV)
        if ep == self.EP_INT:
            ev = self.r.take_event(min((timeout or 0) / 1000.0, 0.05))
            if ev is None:
                raise USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
            code, params = ev
            return bytearray(pack_container(C.CT_EVENT, code, 0xFFFFFFFF, params_of(*params)))
        if self.halted:
            raise USBError("Pipe error", errno=errno.EPIPE)
        if not self.in_q:
            raise USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
        head = self.in_q[0]
        if head is None:
            self.in_q.clear()
            self.dead = True
            raise USBError("Input/Output Error", errno=errno.EIO)
        n = min(size, len(head))
        out, rest = head[:n], head[n:]
        if rest:
            self.in_q[0] = rest
        else:
            self.in_q.pop(0)
            if head and n < size and self.in_q and self.in_q[0] == b"":
                self.in_q.pop(0)  # libusb: the ZLP that ends a short read belongs to that read
        return bytearray(out)


