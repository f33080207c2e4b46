"""Camera interface shared by every capture backend.

A backend is anything that satisfies the :class:`Camera` protocol; the backends live in
:mod:`capture.cameras`, whose :func:`~capture.cameras.open_camera` opens one from a URI
(``sim://…`` is the physically based simulator in :mod:`capture.cameras.sim`).

Exposure times follow the photographic convention: cameras *report* marked
("nominal") shutter speeds such as 1/60 s, while the shutter actually runs
the power-of-two time behind the marking (1/64 s, see
:func:`capture.shutter.true_time_for_nominal`).  :class:`FrameMeta` keeps
both; radiometric code must use :attr:`FrameMeta.exposure_s`.

A frame's time is known up to three ways: the time commanded (``nominal_exposure_s``), the time the
camera's own exposure property reports once set (``property_exposure_s``: PTP ExposureTime 0x500D read
back with GetDevicePropValue, V4L2 ``exposure_time_absolute`` read back with VIDIOC_G_CTRL) and the time
the frame's metadata reports (``true_exposure_s``: EXIF ExposureTime, CIPA DC-008 tag 0x829A). The merge
uses the most direct one known (:attr:`FrameMeta.exposure_source`); :mod:`capture.daemon.readback`
checks that they agree.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass
from datetime import datetime
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "CameraError",
    "CameraDisconnected",
    "CameraTimeout",
    "BadFrame",
    "CameraIdentity",
    "FrameMeta",
    "Frame",
    "Camera",
    "CameraBase",
]


_SLUG_BAD = re.compile(r"[^A-Za-z0-9._-]+")
_SLUG_DOTS = re.compile(r"\.{2,}")
_SLUG_PART_MAX = 64


class CameraError(Exception):
    """A user-facing camera failure; the message is a single line."""


class CameraDisconnected(CameraError):
    """The device went away; it must be re-opened before the next capture."""


class CameraTimeout(CameraError):
    """A capture did not complete in time; the device may still be usable."""


class BadFrame(CameraError):
    """A frame arrived damaged (truncated, wrong size or depth); the bracket it belongs to is unusable."""


def _slug_part(text: str) -> str:
    """One filesystem-safe component: ``[A-Za-z0-9._-]``, no ``..``, no leading dot/dash."""
    part = _SLUG_BAD.sub("-", text.strip())
    part = _SLUG_DOTS.sub(".", part)
    part = part.strip("._-")[:_SLUG_PART_MAX].strip("._-")
    return part or "unknown"


@dataclass(frozen=True)
class CameraIdentity:
    """Who took a frame: make, model and serial number as the camera reports them."""

    make: str
    model: str
    serial: str

    def slug(self) -> str:
        """Filesystem-safe ``make_model_serial``.

        Only ``[A-Za-z0-9._-]`` survives (other runs become ``-``), runs of dots
        collapse to one, leading/trailing ``._-`` are stripped and empty parts
        become ``unknown``, so the result is never empty, never contains a path
        separator or ``..`` and never starts with a dot.
        """
        return "_".join(_slug_part(p) for p in (self.make, self.model, self.serial))


@dataclass(frozen=True)
class FrameMeta:
    """Capture metadata of one frame."""

    camera: CameraIdentity
    nominal_exposure_s: float
    true_exposure_s: float | None
    iso: float | None
    f_number: float | None
    captured_at: datetime
    sequence: int
    bit_depth: int
    jpeg: bool = False  # decoded from a JPEG (a recovered curve then samples per exposure pair)
    property_exposure_s: float | None = None  # the camera's exposure property read back (module docstring)

    @property
    def exposure_source(self) -> str:
        """Which report :attr:`exposure_s` is: ``exif`` (the frame's metadata), ``property`` (the camera's
        exposure property read back) or ``commanded`` (neither known)."""
        if self.true_exposure_s is not None:
            return "exif"
        return "property" if self.property_exposure_s is not None else "commanded"

    @property
    def exposure_s(self) -> float:
        """The physical exposure time: the frame's metadata, else the camera's property, else the nominal one."""
        if self.true_exposure_s is not None:
            return float(self.true_exposure_s)
        if self.property_exposure_s is not None:
            return float(self.property_exposure_s)
        return float(self.nominal_exposure_s)


@dataclass
class Frame:
    """Pixels plus metadata.

    ``pixels`` is H×W×3 RGB: ``uint8`` codes when ``meta.bit_depth == 8``,
    otherwise linear ``uint16`` values in ``0 … 2**bit_depth - 1``.
    """

    pixels: np.ndarray
    meta: FrameMeta


@runtime_checkable
class Camera(Protocol):
    """What every capture backend provides."""

    uri: str
    identity: CameraIdentity

    def supported_exposures_s(self) -> list[float]:
        """Nominal exposure times the camera offers, ascending."""
        ...

    def set_exposure(self, nominal_s: float) -> float:
        """Select the supported time nearest (in log2) to ``nominal_s``; return it."""
        ...

    def capture(self) -> Frame:
        """Take one frame at the current settings."""
        ...

    def close(self) -> None:
        """Release the device; further captures raise :class:`CameraError`."""
        ...


class CameraBase(ABC):
    """Context-manager behaviour for backends: ``with capture.cameras.open_camera(uri) as cam: …``."""

    @abstractmethod
    def close(self) -> None:
        """Release the device (each backend its own)."""

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
