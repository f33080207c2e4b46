"""Where a batch run's frames are read from: a path every worker sees, or an fsspec URL.

A frame location with a protocol (``file:///archive/a.png``, ``s3://bucket/a.jpg``, a chain such as
``simplecache::s3://bucket/a.jpg``) is opened with `fsspec <https://filesystem-spec.readthedocs.io>`_
by the worker that merges it, where the user has fsspec and the protocol's own package (``s3fs``,
``gcsfs``, ``adlfs`` …); any other location is a local path. The driver checks each protocol once
(:func:`check_locations`), before a cluster starts, so a missing package is one line, not a failed
bracket per row. Each frame's bytes are read once per task: the input digest and the decode read the
same bytes (:mod:`.task`).
"""

from __future__ import annotations

from collections.abc import Iterable

from ..errors import UserError
from ..frames import FrameReadError

__all__ = ["check_locations", "is_url", "read_location"]


def is_url(location: str) -> bool:
    """Whether ``location`` names an fsspec URL (``PROTOCOL://…`` or a ``::`` chain) rather than a path."""
    return "://" in location or "::" in location


def _protocol(location: str) -> str:
    return location.split("::", 1)[0].split("://", 1)[0]


def check_locations(locations: Iterable[str], where: str) -> None:
    """UserError naming ``where`` (a source) when a URL's protocol has no fsspec filesystem here."""
    protocols = sorted({_protocol(loc) for loc in locations if is_url(loc)})
    if not protocols:
        return
    try:
        import fsspec
    except ImportError:
        raise UserError(f"{where}: frame URLs ({protocols[0]}://) need the fsspec package") from None
    for p in protocols:
        try:
            fsspec.get_filesystem_class(p)
        except ValueError:
            raise UserError(f"{where}: {p}:// is not a filesystem fsspec knows") from None
        except ImportError as exc:
            raise UserError(f"{where}: {p}:// needs a package that is not installed ({exc})") from None


def read_location(location: str) -> bytes:
    """The bytes of one frame file or URL; FrameReadError naming it when it cannot be read."""
    try:
        if not is_url(location):
            with open(location, "rb") as f:
                return f.read()
        import fsspec

        with fsspec.open(location, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise FrameReadError(f"{location}: no such file") from None
    except IsADirectoryError:
        raise FrameReadError(f"{location}: not a regular file") from None
    except OSError as exc:
        raise FrameReadError(f"{location}: cannot read: {exc.strerror or exc}") from None
