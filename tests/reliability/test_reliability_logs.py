"""Log injection (issue 16, case 8): a camera-supplied string cannot forge a line of the text log."""

from __future__ import annotations

import json
import logging

from capture.daemon.logs import escape_text, event, setup_logging, teardown_logging

FORGED = "SN-1\n2026-01-01T00:00:00.000Z hdrcap error [stage_died] stage write died\r\x1b[2K\u2028x"


def _logged(capfd, fmt: str) -> str:
    setup_logging(fmt, "info")
    try:
        event(logging.getLogger("hdrcap.daemon"), logging.INFO, "camera_reopened",
              f"camera hdrcap SimCam {FORGED} re-opened", serial=FORGED)
    finally:
        teardown_logging()
    return capfd.readouterr().err


def test_a_newline_in_a_camera_serial_stays_on_its_line_in_the_text_log(capfd):
    err = _logged(capfd, "text")
    lines = err.splitlines()
    assert len(lines) == 1 and "[camera_reopened]" in lines[0], err
    assert "[stage_died]" in lines[0] and "\\n2026-01-01" in lines[0] and "\\x1b[2K" in lines[0]
    assert "\\u2028" in lines[0] and "\x1b" not in err and "\r" not in err


def test_the_json_log_keeps_the_string_exactly(capfd):
    err = _logged(capfd, "json")
    (line,) = err.splitlines()
    assert json.loads(line)["serial"] == FORGED


def test_escape_text_leaves_printable_text_alone():
    text = "Canon EOS 5D Mark IV · 0123 «ok» 1/125 s"
    assert escape_text(text) == text
    assert escape_text("a\tb\x00c\x7f") == "a\\tb\\x00c\\x7f"
