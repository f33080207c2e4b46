"""PTP datasets: strings, arrays, DeviceInfo, ObjectInfo, DevicePropDesc (ISO 15740 §5.5, §5.3).

Layouts follow libgphoto2 ``ptp-pack.c`` (strings L114-165, DeviceInfo
L276-330, ObjectInfo L401-421, DevicePropDesc L655-735); everything is little
endian.  Parsing treats the bytes as untrusted: :class:`Reader` checks every
length and count against the bytes actually present before it slices or
allocates, so a malformed dataset raises :class:`PTPProtocolError` naming the
dataset and field, and an array count can never allocate more than the
payload could hold.  Each ``unpack`` has a matching ``pack`` (used by the
simulated device and by the round-trip property tests).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from . import codes as C
from .errors import PTPProtocolError

__all__ = ["Reader", "pack_string", "pack_array", "pack_value", "DeviceInfo", "ObjectInfo", "DevicePropDesc",
           "INT_FORMATS", "is_raw_object"]

#: struct format of every integer data type up to 64 bits.
INT_FORMATS: dict[int, str] = {
    C.DT_INT8: "b", C.DT_UINT8: "B", C.DT_INT16: "h", C.DT_UINT16: "H",
    C.DT_INT32: "i", C.DT_UINT32: "I", C.DT_INT64: "q", C.DT_UINT64: "Q",
}
_INT128 = (C.DT_INT128, C.DT_UINT128)


class Reader:
    """A bounds-checked little-endian cursor over one dataset; errors name ``what``."""

    def __init__(self, data: bytes, what: str) -> None:
        self.data = bytes(data)
        self.pos = 0
        self.what = what

    def remaining(self) -> int:
        return len(self.data) - self.pos

    def _need(self, n: int, name: str) -> None:
        if n > self.remaining():
            raise PTPProtocolError(
                f"malformed {self.what}: field {name} needs {n} bytes at offset {self.pos}, "
                f"only {self.remaining()} left"
            )

    def take(self, n: int, name: str) -> bytes:
        self._need(n, name)
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def int(self, fmt: str, name: str) -> int:
        size = struct.calcsize("<" + fmt)
        return struct.unpack("<" + fmt, self.take(size, name))[0]

    def u8(self, name: str) -> int:
        return self.int("B", name)

    def u16(self, name: str) -> int:
        return self.int("H", name)

    def u32(self, name: str) -> int:
        return self.int("I", name)

    def string(self, name: str) -> str:
        """u8 count of UCS-2 units including the NUL, then UTF-16LE; count 0 is the empty string."""
        n = self.u8(name + ".length")
        if n == 0:
            return ""
        raw = self.take(2 * n, name)
        text = raw.decode("utf-16-le", errors="replace")
        return text.split("\x00", 1)[0]

    def array(self, fmt: str, name: str) -> list[int]:
        """u32 count then ``count`` elements; the count is checked against the bytes present first."""
        n = self.u32(name + ".count")
        size = struct.calcsize("<" + fmt)
        if n * size > self.remaining():
            raise PTPProtocolError(
                f"malformed {self.what}: {name} claims {n} elements ({n * size} bytes), "
                f"only {self.remaining()} bytes left"
            )
        return list(struct.unpack(f"<{n}{fmt}", self.take(n * size, name)))

    def value(self, datatype: int, name: str) -> int | str | list[int]:
        """One value of PTP ``datatype`` (integers, 128-bit integers, arrays, strings)."""
        if datatype in INT_FORMATS:
            return self.int(INT_FORMATS[datatype], name)
        if datatype in _INT128:
            raw = self.take(16, name)
            return int.from_bytes(raw, "little", signed=datatype == C.DT_INT128)
        if datatype == C.DT_STR:
            return self.string(name)
        if datatype & C.DT_ARRAY and (datatype & ~C.DT_ARRAY) in INT_FORMATS:
            return self.array(INT_FORMATS[datatype & ~C.DT_ARRAY], name)
        raise PTPProtocolError(f"malformed {self.what}: unknown data type 0x{datatype:04X} for {name}")


def pack_string(text: str) -> bytes:
    """PTP string: empty → one 0 byte; else u8 (chars + NUL) and UTF-16LE with the NUL (≤ 255 units)."""
    if not text:
        return b"\x00"
    units = text.encode("utf-16-le")[: 2 * 254]
    n = len(units) // 2 + 1
    return struct.pack("<B", n) + units + b"\x00\x00"


def pack_array(fmt: str, values: list[int]) -> bytes:
    return struct.pack(f"<I{len(values)}{fmt}", len(values), *values)


def pack_value(datatype: int, value: int | str | list[int]) -> bytes:
    if datatype in INT_FORMATS:
        return struct.pack("<" + INT_FORMATS[datatype], int(value))  # type: ignore[arg-type]
    if datatype in _INT128:
        return int(value).to_bytes(16, "little", signed=datatype == C.DT_INT128)  # type: ignore[arg-type]
    if datatype == C.DT_STR:
        return pack_string(str(value))
    if datatype & C.DT_ARRAY and (datatype & ~C.DT_ARRAY) in INT_FORMATS:
        return pack_array(INT_FORMATS[datatype & ~C.DT_ARRAY], list(value))  # type: ignore[arg-type]
    raise ValueError(f"unknown PTP data type 0x{datatype:04X}")


@dataclass(frozen=True)
class DeviceInfo:
    """The DeviceInfo dataset (ISO 15740 §5.5.1)."""

    standard_version: int = 100
    vendor_extension_id: int = 0
    vendor_extension_version: int = 0
    vendor_extension_desc: str = ""
    functional_mode: int = 0
    operations: tuple[int, ...] = ()
    events: tuple[int, ...] = ()
    properties: tuple[int, ...] = ()
    capture_formats: tuple[int, ...] = ()
    image_formats: tuple[int, ...] = ()
    manufacturer: str = ""
    model: str = ""
    device_version: str = ""
    serial_number: str = ""

    @classmethod
    def unpack(cls, data: bytes) -> "DeviceInfo":
        r = Reader(data, "DeviceInfo")
        return cls(
            standard_version=r.u16("StandardVersion"),
            vendor_extension_id=r.u32("VendorExtensionID"),
            vendor_extension_version=r.u16("VendorExtensionVersion"),
            vendor_extension_desc=r.string("VendorExtensionDesc"),
            functional_mode=r.u16("FunctionalMode"),
            operations=tuple(r.array("H", "OperationsSupported")),
            events=tuple(r.array("H", "EventsSupported")),
            properties=tuple(r.array("H", "DevicePropertiesSupported")),
            capture_formats=tuple(r.array("H", "CaptureFormats")),
            image_formats=tuple(r.array("H", "ImageFormats")),
            manufacturer=r.string("Manufacturer"),
            model=r.string("Model"),
            device_version=r.string("DeviceVersion"),
            serial_number=r.string("SerialNumber"),
        )

    def pack(self) -> bytes:
        return b"".join([
            struct.pack("<HIH", self.standard_version, self.vendor_extension_id, self.vendor_extension_version),
            pack_string(self.vendor_extension_desc), struct.pack("<H", self.functional_mode),
            pack_array("H", list(self.operations)), pack_array("H", list(self.events)),
            pack_array("H", list(self.properties)), pack_array("H", list(self.capture_formats)),
            pack_array("H", list(self.image_formats)), pack_string(self.manufacturer), pack_string(self.model),
            pack_string(self.device_version), pack_string(self.serial_number),
        ])


_OI_HEAD = struct.Struct("<IHHIHIIIIIIIHII")  # 52 bytes, offsets as ptp-pack.c L401-421


@dataclass(frozen=True)
class ObjectInfo:
    """The ObjectInfo dataset (ISO 15740 §5.5.2)."""

    storage_id: int = 0
    object_format: int = 0
    protection_status: int = 0
    compressed_size: int = 0
    thumb_format: int = 0
    thumb_compressed_size: int = 0
    thumb_width: int = 0
    thumb_height: int = 0
    image_width: int = 0
    image_height: int = 0
    image_bit_depth: int = 0
    parent_object: int = 0
    association_type: int = 0
    association_desc: int = 0
    sequence_number: int = 0
    filename: str = ""
    capture_date: str = ""
    modification_date: str = ""
    keywords: str = ""

    @classmethod
    def unpack(cls, data: bytes) -> "ObjectInfo":
        r = Reader(data, "ObjectInfo")
        head = _OI_HEAD.unpack(r.take(_OI_HEAD.size, "fixed fields"))
        return cls(*head, filename=r.string("Filename"), capture_date=r.string("CaptureDate"),
                   modification_date=r.string("ModificationDate"), keywords=r.string("Keywords"))

    def pack(self) -> bytes:
        return _OI_HEAD.pack(
            self.storage_id, self.object_format, self.protection_status, self.compressed_size, self.thumb_format,
            self.thumb_compressed_size, self.thumb_width, self.thumb_height, self.image_width, self.image_height,
            self.image_bit_depth, self.parent_object, self.association_type, self.association_desc,
            self.sequence_number,
        ) + b"".join(pack_string(s) for s in (self.filename, self.capture_date, self.modification_date,
                                              self.keywords))


def is_raw_object(object_format: int, filename: str) -> bool:
    """Whether an object is a RAW file: a RAW format code (:data:`~capture.cameras.ptp.codes.RAW_FORMATS`) or, for the
    vendor and Undefined codes other bodies use, a RAW file name (:data:`capture.raw.RAW_SUFFIXES`)."""
    from capture.raw import RAW_SUFFIXES

    return object_format in C.RAW_FORMATS or filename.lower().endswith(RAW_SUFFIXES)


FORM_NONE, FORM_RANGE, FORM_ENUM = 0, 1, 2


@dataclass(frozen=True)
class DevicePropDesc:
    """The DevicePropDesc dataset (ISO 15740 §5.5.3) with its range or enumeration form."""

    code: int
    datatype: int
    get_set: int
    default: int | str | list[int]
    current: int | str | list[int]
    form: int = FORM_NONE
    range: tuple[int, int, int] | None = None  # min, max, step
    enum: tuple = field(default=())

    @classmethod
    def unpack(cls, data: bytes) -> "DevicePropDesc":
        r = Reader(data, "DevicePropDesc")
        code = r.u16("DevicePropCode")
        r.what = f"DevicePropDesc 0x{code:04X}"
        dt = r.u16("DataType")
        gs = r.u8("GetSet")
        default = r.value(dt, "DefaultValue")
        current = r.value(dt, "CurrentValue")
        if r.remaining() == 0 and dt == C.DT_STR:  # strings may end right after the values
            return cls(code, dt, gs, default, current)
        form = r.u8("FormFlag")
        if form == FORM_NONE:
            return cls(code, dt, gs, default, current)
        if form == FORM_RANGE:
            rng = (r.value(dt, "MinimumValue"), r.value(dt, "MaximumValue"), r.value(dt, "StepSize"))
            return cls(code, dt, gs, default, current, form, rng)  # type: ignore[arg-type]
        if form == FORM_ENUM:
            n = r.u16("NumberOfValues")
            # every value takes at least one byte: a count beyond the bytes present is malformed
            if n > r.remaining():
                raise PTPProtocolError(
                    f"malformed {r.what}: enumeration claims {n} values, only {r.remaining()} bytes left")
            values = tuple(r.value(dt, f"SupportedValue[{i}]") for i in range(n))
            return cls(code, dt, gs, default, current, form, None, values)
        raise PTPProtocolError(f"malformed {r.what}: unknown FormFlag {form}")

    def pack(self) -> bytes:
        out = struct.pack("<HHB", self.code, self.datatype, self.get_set)
        out += pack_value(self.datatype, self.default) + pack_value(self.datatype, self.current)
        out += struct.pack("<B", self.form)
        if self.form == FORM_RANGE:
            assert self.range is not None
            out += b"".join(pack_value(self.datatype, v) for v in self.range)
        elif self.form == FORM_ENUM:
            out += struct.pack("<H", len(self.enum)) + b"".join(pack_value(self.datatype, v) for v in self.enum)
        return out

    def allowed(self) -> list:
        """Values the device accepts: the enumeration, or the range expanded when its step makes that small."""
        if self.form == FORM_ENUM:
            return list(self.enum)
        if self.form == FORM_RANGE and self.range is not None:
            lo, hi, step = self.range  # type: ignore[misc]
            if step > 0 and hi >= lo and (hi - lo) // step < 4096:
                return list(range(lo, hi + 1, step))
        return []
