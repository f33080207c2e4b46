"""Property tests: PTP container and dataset parsers on valid round trips and on arbitrary (hostile) bytes."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.cameras.ptp import codes as C
from capture.cameras.ptp.canon import is_eos, parse_eos_events, s_to_shutter_code, shutter_code_to_s
from capture.cameras.ptp.container import parse_container, parse_header
from capture.cameras.ptp.datasets import FORM_ENUM, FORM_RANGE, DeviceInfo, DevicePropDesc, ObjectInfo, Reader
from capture.cameras.ptp.errors import PTPProtocolError

text = st.text(st.characters(min_codepoint=32, max_codepoint=0xD7FF), max_size=40)
u16s = st.lists(st.integers(0, 0xFFFF), max_size=20).map(tuple)


@settings(max_examples=150, deadline=None)
@given(text, text, text, u16s, u16s, st.integers(0, 0xFFFFFFFF))
def test_device_info_round_trip(make, model, serial, ops, props, vendor):
    info = DeviceInfo(100, vendor, 1, "ext", 0, ops, (), props, (), (), make, model, "1.0", serial)
    assert DeviceInfo.unpack(info.pack()) == info


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 0xFFFFFFFF), st.integers(0, 0xFFFF), text, text)
def test_object_info_round_trip(size, fmt, name, date):
    info = ObjectInfo(1, fmt, 0, size, filename=name, capture_date=date)
    assert ObjectInfo.unpack(info.pack()) == info


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(0, 0xFFFFFFFF), min_size=1, max_size=60))
def test_prop_desc_enum_and_range_round_trip(values):
    d = DevicePropDesc(C.DPC_ExposureTime, C.DT_UINT32, 1, values[0], values[-1], FORM_ENUM, None, tuple(values))
    assert DevicePropDesc.unpack(d.pack()) == d
    r = DevicePropDesc(C.DPC_ExposureIndex, C.DT_UINT16, 1, 100, 200, FORM_RANGE, (100, 6400, 100))
    back = DevicePropDesc.unpack(r.pack())
    assert back == r and back.allowed()[:2] == [100, 200] and back.allowed()[-1] == 6400


def _eos_record_types(data: bytes) -> list[int]:
    """The record types of an EOS GetEvent blob, walked by their size fields (the test's own reading)."""
    types, pos = [], 0
    while pos + 8 <= len(data):
        size, rtype = struct.unpack_from("<II", data, pos)
        if size == 8 and rtype == 0:
            break
        types.append(rtype)
        pos += size
    return types


def _accepted_is_consistent(parser, data: bytes, result) -> None:
    """What a parser accepts from hostile bytes must be what those bytes say, not an invention."""
    if parser is parse_container:
        length, ctype, code, tid = struct.unpack_from("<IHHI", data)
        assert length == len(data)
        assert (result.type, result.code, result.tid, result.payload) == (ctype, code, tid, data[12:])
    elif parser is parse_eos_events:
        assert [r.type for r in result] == _eos_record_types(data)
    else:  # a dataset: it re-packs to bytes that parse to the same dataset, no longer than what was read
        packed = result.pack()
        assert type(result).unpack(packed) == result
        assert len(packed) <= len(data)


@pytest.mark.parametrize("parser", [DeviceInfo.unpack, ObjectInfo.unpack, DevicePropDesc.unpack, parse_eos_events,
                                    parse_container])
@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=300))
def test_hostile_bytes_raise_only_protocol_errors(parser, data):
    """Arbitrary bytes either raise a one-line PTPProtocolError (anything else fails the test) or parse
    into a result consistent with the bytes."""
    try:
        result = parser(data)
    except PTPProtocolError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    _accepted_is_consistent(parser, data, result)


@pytest.mark.parametrize("parser", [DeviceInfo.unpack, ObjectInfo.unpack, DevicePropDesc.unpack, parse_container])
@pytest.mark.parametrize("data", [b"", b"\x01", b"\xff" * 5, b"\x00" * 11])
def test_too_short_input_is_refused(parser, data):
    with pytest.raises(PTPProtocolError):
        parser(data)


def test_garbage_containers_are_refused():
    good = struct.pack("<IHHI", 16, C.CT_RESPONSE, C.RC_OK, 7) + struct.pack("<I", 42)
    c = parse_container(good)
    assert (c.type, c.code, c.tid, c.payload) == (C.CT_RESPONSE, C.RC_OK, 7, struct.pack("<I", 42))
    for bad, match in ((good[:-1], "length field 16"), (good + b"\0", "length field 16"),
                       (struct.pack("<IHHI", 16, 9, C.RC_OK, 7) + b"\0" * 4, "unknown container type"),
                       (struct.pack("<IHHI", 8, C.CT_DATA, 1, 1), "< 12")):
        with pytest.raises(PTPProtocolError, match=match):
            parse_container(bad)


def test_eos_events_with_a_bad_record_size_are_refused():
    prop = struct.pack("<IIII", 16, C.EOS_EC_PropValueChanged, C.DPC_ExposureTime, 0x60)
    end = struct.pack("<II", 8, 0)
    recs = parse_eos_events(prop + end)
    assert [(r.type, r.prop, r.value) for r in recs] == [(C.EOS_EC_PropValueChanged, C.DPC_ExposureTime, 0x60)]
    for bad in (struct.pack("<II", 4, 1) + end, struct.pack("<II", 400, 1) + end, prop + b"\0\0\0"):
        with pytest.raises(PTPProtocolError, match="malformed EOS"):
            parse_eos_events(bad)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 200))
def test_truncated_dataset_is_a_protocol_error(cut):
    blob = DeviceInfo(100, 0, 0, "", 0, (1, 2, 3), (), (0x500D,), (), (), "Make", "Model", "1", "SN").pack()
    cut = min(cut, len(blob) - 1)
    with pytest.raises(PTPProtocolError, match="DeviceInfo"):
        DeviceInfo.unpack(blob[:cut])


def test_huge_counts_are_refused_before_allocating():
    with pytest.raises(PTPProtocolError, match="claims 4294967295 elements"):
        Reader(struct.pack("<I", 0xFFFFFFFF) + b"\0" * 8, "test").array("I", "values")
    enum = struct.pack("<HHBIIBH", C.DPC_ExposureTime, C.DT_UINT32, 1, 1, 1, FORM_ENUM, 0xFFFF) + b"\0" * 8
    with pytest.raises(PTPProtocolError, match="enumeration claims 65535 values"):
        DevicePropDesc.unpack(enum)
    with pytest.raises(PTPProtocolError, match="exceeds"):
        parse_header(struct.pack("<IHHI", (1 << 30) + 100, C.CT_DATA, 0x1009, 1))
    with pytest.raises(PTPProtocolError, match="12 \\+ 4·n"):
        parse_header(struct.pack("<IHHI", 12 + 4 * 6, C.CT_RESPONSE, C.RC_OK, 1))


def test_eos_shutter_codes_match_libgphoto2_table():
    # config.c L2556-2636: 0x10 = 30 s, 0x38 = 1 s, 0x40 = 1/2, 0x60 = 1/30, 0x88 = 1/1000, 0xA0 = 1/8000
    for code, t in ((0x10, 30.0), (0x38, 1.0), (0x40, 0.5), (0x60, 1 / 30), (0x88, 1 / 1000), (0xA0, 1 / 8000)):
        assert shutter_code_to_s(code) == pytest.approx(t)
        assert s_to_shutter_code(t) == code
    assert shutter_code_to_s(0x63) == pytest.approx(1 / 40)  # third stop between 1/30 and 1/60


def test_eos_is_recognised_by_vendor_extension_or_as_a_canon_mtp_device():
    eos_ops = (C.OC_GetDeviceInfo, C.OC_EOS_GetEvent, C.OC_EOS_RemoteReleaseOn)

    def info(vendor: int, make: str, ops=eos_ops) -> DeviceInfo:
        return DeviceInfo(100, vendor, 100, "", 0, ops, (), (), (), (), make, "Canon EOS R6", "1.0", "SN")

    assert is_eos(info(C.VENDOR_CANON, "Canon Inc."))
    assert is_eos(info(C.VENDOR_MICROSOFT, "Canon Inc."))  # newer bodies in their MTP personality
    assert is_eos(info(C.VENDOR_MICROSOFT, ""), usb_vendor=C.USB_VENDOR_CANON)
    assert not is_eos(info(C.VENDOR_MICROSOFT, ""), usb_vendor=0x045E)  # an MTP device that is no Canon
    assert not is_eos(info(C.VENDOR_MICROSOFT, "Canon Inc.", ops=(C.OC_GetDeviceInfo,)))  # no EOS operations
    assert not is_eos(info(C.VENDOR_NIKON, "Canon Inc."))
