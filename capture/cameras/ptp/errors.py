"""Errors of the PTP stack; all are :class:`capture.camera.CameraError` subclasses (one-line messages)."""

from __future__ import annotations

from capture.camera import CameraError

__all__ = ["PTPError", "PTPProtocolError", "PTPResponseError", "PTPTimeout", "PTPDisconnected",
           "PTPDeviceBusy", "PTPDeviceHeld"]


class PTPError(CameraError):
    """Any failure talking PTP to a camera."""


class PTPProtocolError(PTPError):
    """The device sent bytes that violate ISO 15740 / CIPA DC-X005 framing or dataset layout."""


class PTPResponseError(PTPError):
    """The device answered an operation with a response code other than OK (0x2001)."""

    def __init__(self, message: str, code: int, op: int) -> None:
        super().__init__(message)
        self.code = int(code)
        self.op = int(op)


class PTPDeviceBusy(PTPResponseError):
    """DeviceBusy (0x2019) persisted through every retry."""


class PTPTimeout(PTPError):
    """The device did not answer within the transport's timeout."""


class PTPDisconnected(PTPError):
    """The connection to the device closed (cable pulled, Wi-Fi lost, device crashed)."""


class PTPDeviceHeld(PTPError):
    """Another process (gvfs, gphoto2, a file manager) has claimed the camera's interface."""
