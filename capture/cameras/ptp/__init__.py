"""PTP (ISO 15740 / PIMA 15740) for hdrcap: one pure-Python protocol core, two transports.

* :mod:`.container`, :mod:`.datasets` — USB containers and datasets (DeviceInfo,
  ObjectInfo, DevicePropDesc with range and enumeration forms, strings,
  arrays), parsed as untrusted input;
* :mod:`.session` — transactions, sessions, DeviceBusy retries;
* :mod:`.usb` (``ptp-usb://``, pyusb) and :mod:`.ip` (``ptpip://HOST[:PORT]``);
* :mod:`.camera` — :class:`PTPCamera`, the :class:`capture.camera.Camera`
  backend (generic PTP capture, download, delete);
* :mod:`.canon` — the Canon EOS extension (remote/event mode, GetEvent
  polling, SetDevicePropValueEx with APEX×8 codes, capture to PC RAM,
  RemoteReleaseOn/Off, 1 MiB chunks, TransferComplete, KeepDeviceOn);
* ``tests/ptp_sim_device.py`` (test-only) — a simulated camera, device side;
  ``tests/ptp_sim_transports.py`` carries it over PTP/IP and fake USB.

Vendor coverage.  **Nikon** bodies are driven through the generic path:
they use the standard ExposureTime/ExposureIndex/FNumber/ExposureProgramMode
properties and InitiateCapture with ObjectAdded/CaptureComplete in either
order, which is what :class:`~capture.cameras.ptp.camera.GenericDriver` implements.
Not covered: Nikon's InitiateCaptureRecInSdram (0x90C0) /
InitiateCaptureRecInMedia (0x9207), DeviceReady (0x90C8) polling, the
vendor GetEvent (0x90C7), "broken" bodies that send no ObjectAdded (libgphoto2
diffs GetObjectHandles), and Nikon's vendor bracketing properties.
**Sony** is not covered: its bodies need the SDIO_Connect handshake (0x9201
phases 1-3, GetExtDeviceInfo 0x9202), SetExtDevicePropValue (0x9205),
ControlDevice (0x9207) half/full release, ShutterSpeed 0xD20D as
``numerator<<16 | denominator`` and one-notch stepping on older bodies;
a Sony camera answers the generic path with OperationNotSupported or a
read-only ExposureTime, which :class:`PTPCamera` reports in one line.
Codes and layouts: libgphoto2 ``camlibs/ptp2`` (see
../shared/research/cameras_and_daemons.md, A.1-A.2).
"""

from __future__ import annotations

from urllib.parse import urlsplit

from .errors import (PTPDeviceBusy, PTPDeviceHeld, PTPDisconnected, PTPError, PTPProtocolError, PTPResponseError,
                     PTPTimeout)

__all__ = ["open_ptpip", "open_ptp_usb", "PTPError", "PTPProtocolError", "PTPResponseError", "PTPDeviceBusy",
           "PTPTimeout", "PTPDisconnected", "PTPDeviceHeld"]

_OPTIONS = {"iso": float, "delete": lambda v: v.strip() not in ("0", "false", "no"), "timeout": float,
            "prefer": lambda v: v.strip().lower()}


def _camera_kwargs(opts: dict) -> tuple[dict, float]:
    kw = {}
    for key in ("iso", "delete", "prefer"):
        if key in opts:
            kw[key] = opts[key]
    return kw, float(opts.get("timeout", 20.0))


def open_ptpip(uri: str):
    """``ptpip://HOST[:PORT][?iso=N&delete=0&timeout=S&prefer=raw|jpeg]`` → :class:`~capture.cameras.ptp.camera.PTPCamera`."""
    from capture.camera import CameraError

    from ..uri import parse_options
    from .camera import PTPCamera
    from .ip import DEFAULT_PORT, PTPIPTransport

    try:
        parts = urlsplit(uri)
        host, port = parts.hostname, parts.port or DEFAULT_PORT
    except ValueError as exc:
        raise CameraError(f"malformed camera URI {uri!r}: {exc}") from None
    if not host or parts.path not in ("", "/"):
        raise CameraError(f"camera URI {uri!r}: expected ptpip://HOST[:PORT]")
    kw, timeout = _camera_kwargs(parse_options(parts.query, uri, _OPTIONS))
    return PTPCamera(uri, lambda: PTPIPTransport(host, port, timeout_s=timeout), **kw)


def open_ptp_usb(uri: str, devices=None):
    """``ptp-usb://[VVVV:PPPP | BUS/ADDRESS][?options]`` → :class:`~capture.cameras.ptp.camera.PTPCamera`.

    ``devices`` replaces pyusb's device list (the tests pass fake devices).
    """
    from ..uri import parse_options
    from .camera import PTPCamera
    from .usb import USBTransport, find_ptp_devices, select_device

    rest = uri.split("://", 1)[1] if "://" in uri else ""
    spec, _, query = rest.partition("?")
    kw, timeout = _camera_kwargs(parse_options(query, uri, _OPTIONS))

    def connect():
        found = list(devices) if devices is not None else find_ptp_devices()
        return USBTransport(select_device(spec, found), timeout_ms=int(timeout * 1000))

    return PTPCamera(uri, connect, **kw)

