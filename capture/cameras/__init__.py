"""The cameras: URI dispatch and every backend.

``open_camera(uri)`` opens a :class:`~capture.camera.Camera` by its scheme — ``sim://`` the
simulator (:mod:`.sim`), ``ptpip://`` / ``ptp-usb://`` a PTP camera (:mod:`.ptp`), ``v4l2://`` a
webcam (:mod:`.v4l2`); ``open_source(uri)`` gives the daemon a bracket source (:mod:`.sources`): any
of those cameras, or ``folder://`` a watched folder (:mod:`.folder`). Every backend parses its URI
options with :func:`.uri.parse_options` and takes its shutter speeds from :mod:`capture.shutter`;
the types they share are in :mod:`capture.camera`.
"""

from __future__ import annotations

from urllib.parse import urlsplit

from ..camera import Camera, CameraError

__all__ = ["open_camera", "open_source", "SUPPORTED_SCHEMES"]

SUPPORTED_SCHEMES: tuple[str, ...] = ("sim", "ptpip", "ptp-usb", "v4l2")


def open_camera(uri: str) -> Camera:
    """Open the camera named by ``uri``, dispatching on its scheme.

    Raises :class:`CameraError` (naming the URI) for an empty URI, an unknown
    scheme, or options the backend rejects.
    """
    if not isinstance(uri, str) or not uri.strip():
        raise CameraError(f"empty camera URI {uri!r}; expected e.g. 'sim://?scene=window'")
    try:
        scheme = urlsplit(uri.strip()).scheme.lower()
    except ValueError as exc:
        raise CameraError(f"malformed camera URI {uri!r}: {exc}") from None
    if scheme == "sim":
        from .sim.camera import SimCamera

        return SimCamera.from_uri(uri.strip())
    if scheme in ("ptpip", "ptp-usb"):
        from .ptp import open_ptp_usb, open_ptpip

        return (open_ptpip if scheme == "ptpip" else open_ptp_usb)(uri.strip())
    if scheme == "v4l2":
        from .v4l2 import V4L2Camera

        return V4L2Camera.from_uri(uri.strip())
    raise CameraError(
        f"unsupported camera URI {uri!r}: unknown scheme {scheme or '(none)'!r} "
        f"(supported: {', '.join(s + '://' for s in (*SUPPORTED_SCHEMES, 'folder'))})"
    )


def open_source(uri: str):
    """The daemon's bracket source named by ``uri`` (a :class:`.sources.BracketSource`): ``folder://``
    watches a folder, every other scheme opens a camera.

    Raises :class:`~capture.camera.CameraError` when it cannot be opened (the CLI's exit code 3).
    """
    from .sources import CameraSource, FolderBracketSource

    try:
        scheme = urlsplit(uri.strip()).scheme.lower()
    except (AttributeError, ValueError):
        scheme = ""
    if scheme == "folder":
        return FolderBracketSource(uri.strip())
    return CameraSource(open_camera(uri))
