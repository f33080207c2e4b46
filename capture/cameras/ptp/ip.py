"""``ptpip://HOST[:PORT]``: PTP over TCP/IP (CIPA DC-X005, "PTP/IP"; default port 15740).

Two TCP connections to the same port: the command/data connection
(Init_Command_Request with a 16-byte GUID, UTF-16LE friendly name and
protocol version 0x00010000 → Init_Command_Ack with a connection number, or
Init_Fail), then the event connection (Init_Event_Request with that number →
Init_Event_Ack).  Every packet is ``u32 length (incl. the 8-byte header),
u32 type``; a transaction is Operation_Request (type 6, DataPhaseInfo 1 = no
data or data-in, 2 = data-out), optionally Start_Data (9, u64 total) →
Data (10)* → End_Data (12), then Operation_Response (7).  Events (8) and
Probe request/response (13/14, "ping/pong") travel on the event connection.
Field layouts: libgphoto2 ``camlibs/ptp2/ptpip.c`` L60-800 and ``PTPIP.TXT``,
wireshark ``packet-ptpip.c`` (see ../shared/research/cameras_and_daemons.md A.2).

Untrusted input: every packet length is checked against the packet type's
layout and against the transaction's ``max_data`` before anything is read
into memory; the data phase must add up to Start_Data's total; packets for
another transaction are refused.  Violations raise
:class:`~capture.cameras.ptp.errors.PTPProtocolError`; a closed socket,
:class:`~capture.cameras.ptp.errors.PTPDisconnected`; silence beyond the timeout,
:class:`~capture.cameras.ptp.errors.PTPTimeout`.
"""

from __future__ import annotations

import select
import socket
import struct
import time
import uuid

from .errors import PTPDisconnected, PTPError, PTPProtocolError, PTPTimeout
from .session import Event, Response

__all__ = ["PTPIPTransport", "DEFAULT_PORT", "read_packet", "send_packet", "PKT", "encode_name", "decode_name",
           "MAX_CONTROL_PACKET"]

DEFAULT_PORT = 15740
PROTOCOL_VERSION = 0x00010000
DATA_CHUNK = 64 * 1024  # data-out packet size, as libgphoto2 (ptpip.c L232-300)
MAX_CONTROL_PACKET = 1024  # any packet but Data/End_Data is small
UNKNOWN_TOTAL = 0xFFFFFFFFFFFFFFFF


class PKT:
    InitCommandRequest, InitCommandAck, InitEventRequest, InitEventAck, InitFail = 1, 2, 3, 4, 5
    OperationRequest, OperationResponse, Event, StartData, Data, Cancel, EndData = 6, 7, 8, 9, 10, 11, 12
    ProbeRequest, ProbeResponse = 13, 14


_HDR = struct.Struct("<II")
_FAIL_REASONS = {1: "initiator rejected (pair the camera with this computer first)", 2: "device busy",
                 3: "unspecified"}


def _recv_exact(sock: socket.socket, n: int, what: str) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(min(n - len(buf), 1 << 20))
        except socket.timeout:
            raise PTPTimeout(f"PTP/IP: timed out waiting for {what}") from None
        except OSError as exc:
            raise PTPDisconnected(f"PTP/IP: connection lost while reading {what}: {exc}") from None
        if not chunk:
            raise PTPDisconnected(f"PTP/IP: connection closed by the device while reading {what}")
        buf += chunk
    return bytes(buf)


def read_packet(sock: socket.socket, max_payload: int = MAX_CONTROL_PACKET) -> tuple[int, bytes]:
    """One packet ``(type, payload)``; Data/End_Data payloads may be up to ``max_payload`` + 4 bytes."""
    length, ptype = _HDR.unpack(_recv_exact(sock, 8, "a packet header"))
    if length < 8:
        raise PTPProtocolError(f"malformed PTP/IP packet: length {length} < 8 (type {ptype})")
    limit = max_payload + 4 if ptype in (PKT.Data, PKT.EndData) else MAX_CONTROL_PACKET
    if length - 8 > limit:
        raise PTPProtocolError(
            f"malformed PTP/IP packet: type {ptype} claims {length - 8} payload bytes, limit {limit}")
    return ptype, _recv_exact(sock, length - 8, f"a type-{ptype} packet")


def send_packet(sock: socket.socket, ptype: int, payload: bytes = b"") -> None:
    try:
        sock.sendall(_HDR.pack(8 + len(payload), ptype) + payload)
    except OSError as exc:
        raise PTPDisconnected(f"PTP/IP: connection lost while sending: {exc}") from None


def encode_name(name: str) -> bytes:
    return name.encode("utf-16-le") + b"\x00\x00"


def decode_name(raw: bytes, what: str) -> tuple[str, int]:
    """A NUL-terminated UTF-16LE name at the start of ``raw``: (text, bytes used)."""
    for i in range(0, len(raw) - 1, 2):
        if raw[i] == 0 and raw[i + 1] == 0:
            return raw[:i].decode("utf-16-le", errors="replace"), i + 2
    raise PTPProtocolError(f"malformed PTP/IP {what}: friendly name is not NUL-terminated")


class PTPIPTransport:
    """Client side of PTP/IP; ``reset()`` reconnects both connections."""

    def __init__(self, host: str, port: int = DEFAULT_PORT, name: str = "hdrcap", guid: bytes | None = None,
                 timeout_s: float = 20.0, capture_timeout_s: float = 100.0) -> None:
        self.host, self.port, self.name = host, int(port), name
        self.guid = guid if guid is not None else uuid.uuid5(uuid.NAMESPACE_DNS, "hdrcap.ptpip").bytes
        self.timeout_s, self.capture_timeout_s = float(timeout_s), float(capture_timeout_s)
        self.description = f"ptpip://{host}:{port}"
        self.cmd: socket.socket | None = None
        self.evt: socket.socket | None = None
        self.device_name = ""
        self.pongs = 0
        self._pending: list[Event] = []  # events read while waiting for a pong
        self._connect()

    # -- connection --------------------------------------------------------
    def _open_socket(self) -> socket.socket:
        try:
            s = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as exc:
            raise PTPDisconnected(f"{self.description}: cannot connect: {exc.strerror or exc}") from None
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        s.settimeout(self.timeout_s)
        return s

    def _connect(self) -> None:
        self.cmd = self._open_socket()
        try:
            send_packet(self.cmd, PKT.InitCommandRequest,
                        self.guid + encode_name(self.name) + struct.pack("<I", PROTOCOL_VERSION))
            ptype, payload = read_packet(self.cmd)
            if ptype == PKT.InitFail:
                reason = struct.unpack("<I", payload[:4])[0] if len(payload) >= 4 else 3
                raise PTPError(f"{self.description}: camera refused the connection: "
                               f"{_FAIL_REASONS.get(reason, f'reason {reason}')}")
            if ptype != PKT.InitCommandAck or len(payload) < 4 + 16 + 2 + 4:
                raise PTPProtocolError(f"{self.description}: expected Init_Command_Ack, got packet type {ptype} "
                                       f"with {len(payload)} bytes")
            conn = struct.unpack_from("<I", payload)[0]
            self.device_name, used = decode_name(payload[20:], "Init_Command_Ack")
            if len(payload) - 20 - used < 4:
                raise PTPProtocolError(f"{self.description}: Init_Command_Ack lacks the protocol version")
            self.evt = self._open_socket()
            send_packet(self.evt, PKT.InitEventRequest, struct.pack("<I", conn))
            ptype, payload = read_packet(self.evt)
            if ptype == PKT.InitFail:
                raise PTPError(f"{self.description}: camera refused the event connection")
            if ptype != PKT.InitEventAck:
                raise PTPProtocolError(f"{self.description}: expected Init_Event_Ack, got packet type {ptype}")
        except BaseException:
            self._close_sockets()
            raise

    def _close_sockets(self) -> None:
        for s in (self.cmd, self.evt):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self.cmd = self.evt = None

    def reset(self) -> None:
        self._close_sockets()
        self._connect()

    def close(self) -> None:
        self._close_sockets()

    # -- transactions ------------------------------------------------------
    def transaction(self, op: int, params: tuple[int, ...], tid: int, data_out: bytes | None,
                    max_data: int) -> Response:
        if self.cmd is None:
            raise PTPDisconnected(f"{self.description}: not connected")
        sock = self.cmd
        sock.settimeout(self.capture_timeout_s if op in _SLOW_OPS else self.timeout_s)
        send_packet(sock, PKT.OperationRequest, struct.pack(f"<IHI{len(params)}I", 2 if data_out is not None else 1,
                                                            op, tid, *params))
        if data_out is not None:
            send_packet(sock, PKT.StartData, struct.pack("<IQ", tid, len(data_out)))
            chunks = [data_out[i:i + DATA_CHUNK] for i in range(0, len(data_out), DATA_CHUNK)] or [b""]
            for chunk in chunks[:-1]:
                send_packet(sock, PKT.Data, struct.pack("<I", tid) + chunk)
            send_packet(sock, PKT.EndData, struct.pack("<I", tid) + chunks[-1])
        data = bytearray()
        total: int | None = None
        in_data = False
        while True:
            ptype, payload = read_packet(sock, max_payload=max_data)
            if ptype == PKT.OperationResponse:
                if len(payload) < 6 or (len(payload) - 6) % 4 or (len(payload) - 6) // 4 > 5:
                    raise PTPProtocolError(f"{self.description}: malformed Operation_Response of "
                                           f"{len(payload)} bytes for operation 0x{op:04X}")
                code, rtid = struct.unpack_from("<HI", payload)
                if rtid != tid:
                    raise PTPProtocolError(f"{self.description}: response for transaction {rtid}, "
                                           f"expected {tid} (operation 0x{op:04X})")
                if in_data:
                    raise PTPProtocolError(f"{self.description}: operation 0x{op:04X}: response arrived before "
                                           "End_Data")
                if total is not None and total != UNKNOWN_TOTAL and len(data) != total:
                    raise PTPProtocolError(f"{self.description}: operation 0x{op:04X}: data phase gave "
                                           f"{len(data)} bytes, Start_Data announced {total}")
                n = (len(payload) - 6) // 4
                return Response(code, struct.unpack_from(f"<{n}I", payload, 6), bytes(data))
            if ptype == PKT.StartData:
                if len(payload) != 12 or in_data or total is not None:
                    raise PTPProtocolError(f"{self.description}: unexpected or malformed Start_Data "
                                           f"for operation 0x{op:04X}")
                stid, total = struct.unpack("<IQ", payload)
                self._check_tid(stid, tid, op, "Start_Data")
                if total != UNKNOWN_TOTAL and total > max_data:
                    raise PTPProtocolError(f"{self.description}: operation 0x{op:04X} announces {total} bytes, "
                                           f"more than the {max_data} expected")
                in_data = True
            elif ptype in (PKT.Data, PKT.EndData):
                if not in_data or len(payload) < 4:
                    raise PTPProtocolError(f"{self.description}: data packet outside a data phase "
                                           f"(operation 0x{op:04X})")
                self._check_tid(struct.unpack_from("<I", payload)[0], tid, op, "Data")
                data += payload[4:]
                limit = max_data if total in (None, UNKNOWN_TOTAL) else min(total, max_data)
                if len(data) > limit:
                    raise PTPProtocolError(f"{self.description}: operation 0x{op:04X}: data phase exceeds the "
                                           f"announced {limit} bytes")
                if ptype == PKT.EndData:
                    in_data = False
            else:
                raise PTPProtocolError(f"{self.description}: unexpected packet type {ptype} on the command "
                                       f"connection during operation 0x{op:04X}")

    def _check_tid(self, got: int, want: int, op: int, what: str) -> None:
        if got != want:
            raise PTPProtocolError(f"{self.description}: {what} for transaction {got}, expected {want} "
                                   f"(operation 0x{op:04X})")

    # -- events and probes ---------------------------------------------------
    def event(self, timeout_s: float) -> Event | None:
        """Next Event packet; answers the device's Probe requests and counts Probe responses."""
        if self._pending:
            return self._pending.pop(0)
        if self.evt is None:
            raise PTPDisconnected(f"{self.description}: not connected")
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            left = deadline - time.monotonic()
            ready, _, _ = select.select([self.evt], [], [], max(left, 0.0))
            if not ready:
                return None
            ptype, payload = read_packet(self.evt)
            if ptype == PKT.ProbeRequest:
                send_packet(self.evt, PKT.ProbeResponse)
                continue
            if ptype == PKT.ProbeResponse:
                self.pongs += 1
                continue
            if ptype != PKT.Event or len(payload) < 6 or (len(payload) - 6) % 4 or (len(payload) - 6) // 4 > 3:
                raise PTPProtocolError(f"{self.description}: malformed packet type {ptype} of {len(payload)} bytes "
                                       "on the event connection")
            code, etid = struct.unpack_from("<HI", payload)
            n = (len(payload) - 6) // 4
            return Event(code, etid, struct.unpack_from(f"<{n}I", payload, 6))

    def ping(self, timeout_s: float = 2.0) -> bool:
        """Send a Probe request on the event connection; True once the Probe response arrived."""
        if self.evt is None:
            raise PTPDisconnected(f"{self.description}: not connected")
        before = self.pongs
        send_packet(self.evt, PKT.ProbeRequest)
        deadline = time.monotonic() + timeout_s
        while self.pongs == before and time.monotonic() < deadline:
            pending, self._pending = self._pending, []
            ev = self.event(min(0.05, max(deadline - time.monotonic(), 0)))
            self._pending = pending + ([ev] if ev is not None else [])
        return self.pongs > before


_SLOW_OPS = {0x100E, 0x1009, 0x101B, 0x9107, 0x9128}
