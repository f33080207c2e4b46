"""Structured logs: one line per event, plain text or JSON (``[log] format = "json"``).

Events are logged with :func:`event` (a short snake-case name plus fields);
the JSON form is ``{"ts": ISO-8601 UTC, "level": "warning", "logger": …,
"event": "camera_reopened", "msg": …, <fields>}``, one object per line on
stderr, so ``journalctl -o cat | jq`` works. An event logged with an exception
(``stage_died``, ``capture_failed``) carries its ``exception`` (last line) and
``traceback`` as fields; in text form the traceback follows the event's line.

Text lines escape control characters of the message (``\n`` → ``\\n``,
ESC → ``\\x1b``, and the Unicode line and paragraph separators), so a string a
camera supplies — a serial number, a file name — cannot end a line and forge
the next one, nor move a terminal's cursor (CWE-117); the JSON form is
escaped by JSON itself.
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import datetime, timezone
from typing import Any

__all__ = ["event", "setup_logging", "teardown_logging"]


def event(log: logging.Logger, level: int, name: str, msg: str, exc_info: BaseException | None = None,
          **fields: Any) -> None:
    """Log event ``name`` with a human message and structured ``fields`` (``exc_info``: its traceback too)."""
    log.log(level, msg, exc_info=exc_info, extra={"event": name, "fields": fields})


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "event": getattr(record, "event", "log"),
            "msg": record.getMessage(),
        }
        for k, v in (getattr(record, "fields", None) or {}).items():
            out.setdefault(k, v)
        if record.exc_info:
            tb = self.formatException(record.exc_info)
            out["exception"] = tb.splitlines()[-1]
            out["traceback"] = tb
        return json.dumps(out, default=str)


_CONTROL = {c: f"\\x{c:02x}" for c in (*range(0x20), 0x7F)} | {0x0A: "\\n", 0x0D: "\\r", 0x09: "\\t",
                                                            0x85: "\\x85", 0x2028: "\\u2028", 0x2029: "\\u2029"}


def escape_text(text: str) -> str:
    """``text`` with its control and line-separator characters written as escapes (one line, always)."""
    return text.translate(_CONTROL)


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        ts = datetime.fromtimestamp(record.created, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        ev = getattr(record, "event", None)
        head = f"{ts[:-4]}Z hdrcap {record.levelname.lower()}"
        msg = escape_text(record.getMessage())
        line = f"{head} [{ev}] {msg}" if ev else f"{head} {msg}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


class _PythonWarning(logging.Filter):
    """Names a Python warning's record (``warnings.warn`` from a library, e.g. pyopencl's compiler log)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.event = "python_warning"
        record.msg = " ".join(str(record.msg).split())  # warnings.formatwarning spans lines
        return True


#: The loggers the daemon's handler serves: its own tree, and Python warnings (``logging.captureWarnings``).
_LOGGERS = ("hdrcap", "py.warnings")


def _remove_daemon_handlers(log: logging.Logger) -> None:
    for h in list(log.handlers):
        if getattr(h, "_hdrcap_daemon", False):
            log.removeHandler(h)


def setup_logging(fmt: str, level: str) -> None:
    """(Re)configure the ``hdrcap`` logger tree; called at start and on SIGHUP.

    Python warnings are routed into the same handler (``logging.captureWarnings``), so
    with ``format = "json"`` every stderr line stays one JSON object.
    """
    handler = logging.StreamHandler(sys.stderr)
    handler._hdrcap_daemon = True  # type: ignore[attr-defined]
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    for name in _LOGGERS:
        log = logging.getLogger(name)
        _remove_daemon_handlers(log)
        log.addHandler(handler)
        log.propagate = False
    logging.getLogger("hdrcap").setLevel(getattr(logging, level.upper()))
    warn_log = logging.getLogger("py.warnings")
    if not any(isinstance(f, _PythonWarning) for f in warn_log.filters):
        warn_log.addFilter(_PythonWarning())
    logging.captureWarnings(True)


def teardown_logging() -> None:
    """Undo :func:`setup_logging` when the daemon returns (a process that goes on, e.g. one that called
    ``hdrcap daemon --brackets N`` in-process, logs as before, not to the daemon's stderr)."""
    logging.captureWarnings(False)
    for name in _LOGGERS:
        log = logging.getLogger(name)
        _remove_daemon_handlers(log)
        log.propagate = True
    logging.getLogger("hdrcap").setLevel(logging.NOTSET)
