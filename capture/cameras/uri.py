"""Camera URI options: ``scheme://where?key=value&…``, parsed the same way for every backend.

A query is split by :func:`urllib.parse.parse_qsl` (strict: a malformed query is an error); every
key must be one the backend knows, given once, and its value must convert (surrounding spaces
stripped; ``nan`` and ``inf`` are not numbers a camera takes). Every failure is a
:class:`~capture.camera.CameraError` naming the URI and the option.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from urllib.parse import parse_qsl

from ..camera import CameraError

__all__ = ["parse_options", "parse_bool"]


def parse_bool(text: str) -> bool:
    """``1/true/yes/on`` or ``0/false/no/off`` (any case)."""
    v = text.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise ValueError(text)


def parse_options(query: str, uri: str, known: Mapping[str, Callable[[str], object]]) -> dict[str, object]:
    """The options of a URI's ``query``, each converted by ``known[key]``; CameraError names what is wrong."""
    out: dict[str, object] = {}
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise CameraError(f"malformed query in camera URI {uri!r}") from None
    for k, v in pairs:
        if k not in known:
            raise CameraError(f"unknown option {k!r} in camera URI {uri!r} (known: {', '.join(known)})")
        if k in out:
            raise CameraError(f"option {k!r} given twice in camera URI {uri!r}")
        try:
            value = known[k](v.strip())
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError
        except ValueError:
            raise CameraError(f"invalid value {v!r} for option {k!r} in camera URI {uri!r}") from None
        out[k] = value
    return out
