"""USB bulk containers (ISO 15740 Annex D / USB Still Image Capture Device Definition §7).

``u32 ContainerLength, u16 ContainerType, u16 Code, u32 TransactionID, payload``
(libgphoto2 ``ptp.h`` L86-165).  Command and response containers carry 0..5
u32 parameters, event containers 0..3.  :func:`parse_header` is the single
place where a device-supplied length is trusted, and it is checked against
the container type's limits and :data:`MAX_CONTAINER` first.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from . import codes as C
from .errors import PTPProtocolError

__all__ = ["HEADER", "MAX_CONTAINER", "UNKNOWN_LENGTH", "Container", "pack_container", "parse_header",
           "parse_container", "params_of"]

HEADER = struct.Struct("<IHHI")  # 12 bytes
#: Largest data container accepted (a RAW file of a 100 MP body is ~ 200 MB).
MAX_CONTAINER = 1 << 30
#: Length field meaning "read until a short packet" (libgphoto2 usb.c L385-440).
UNKNOWN_LENGTH = 0xFFFFFFFF
_MAX_PARAMS = {C.CT_COMMAND: 5, C.CT_RESPONSE: 5, C.CT_EVENT: 3}
_TYPE_NAMES = {C.CT_COMMAND: "command", C.CT_DATA: "data", C.CT_RESPONSE: "response", C.CT_EVENT: "event"}


@dataclass(frozen=True)
class Container:
    type: int
    code: int
    tid: int
    payload: bytes


def pack_container(ctype: int, code: int, tid: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), ctype, code, tid & 0xFFFFFFFF) + payload


def params_of(*params: int) -> bytes:
    if len(params) > 5:
        raise ValueError(f"PTP allows at most 5 parameters, got {len(params)}")
    return struct.pack(f"<{len(params)}I", *(p & 0xFFFFFFFF for p in params))


def parse_header(head: bytes, max_length: int = MAX_CONTAINER) -> tuple[int, int, int, int]:
    """``(length, type, code, tid)`` of a container header; length may be :data:`UNKNOWN_LENGTH` for data."""
    if len(head) < HEADER.size:
        raise PTPProtocolError(f"malformed PTP container: {len(head)} bytes, shorter than the 12-byte header")
    length, ctype, code, tid = HEADER.unpack_from(head)
    if ctype not in _TYPE_NAMES:
        raise PTPProtocolError(f"malformed PTP container: unknown container type {ctype}")
    if length == UNKNOWN_LENGTH and ctype == C.CT_DATA:
        return length, ctype, code, tid
    if length < HEADER.size:
        raise PTPProtocolError(f"malformed PTP {_TYPE_NAMES[ctype]} container: length {length} < 12")
    if ctype in _MAX_PARAMS:
        extra = length - HEADER.size
        if extra % 4 or extra // 4 > _MAX_PARAMS[ctype]:
            raise PTPProtocolError(
                f"malformed PTP {_TYPE_NAMES[ctype]} container: length {length} is not 12 + 4·n "
                f"with n <= {_MAX_PARAMS[ctype]}")
    elif length > max_length:
        raise PTPProtocolError(
            f"PTP data container of {length} bytes exceeds the {max_length}-byte limit")
    return length, ctype, code, tid


def parse_container(data: bytes) -> Container:
    """A complete container whose bytes are all in ``data`` (length field must match exactly)."""
    length, ctype, code, tid = parse_header(data)
    if length != len(data):
        raise PTPProtocolError(
            f"malformed PTP {_TYPE_NAMES[ctype]} container: length field {length}, {len(data)} bytes received")
    return Container(ctype, code, tid, bytes(data[HEADER.size:]))


def unpack_params(payload: bytes) -> tuple[int, ...]:
    return struct.unpack(f"<{len(payload) // 4}I", payload[: len(payload) // 4 * 4])
