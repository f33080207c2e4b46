"""Writes the benchmarks' results into ``docs/benchmarks.md``, one section per script.

Each benchmark script runs its ``main`` inside :func:`published`: what it prints still goes to the terminal,
and when it finishes with exit status 0 the printed text replaces that script's section of the document,
headed by the command, the host (CPU, core count, OpenCL device) and the UTC date. A section is the text
between ``<!-- bench:NAME begin -->`` and ``<!-- bench:NAME end -->``; the rest of the document (the prose
saying how to read the tables) is left as it is. A run that fails, or is interrupted, leaves the document
unchanged; the document is rewritten through a temporary file and a rename, so it is never half written.
"""

from __future__ import annotations

import io
import os
import platform
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import TextIO

ROOT = Path(__file__).resolve().parents[1]
DOCUMENT = ROOT / "docs" / "benchmarks.md"

__all__ = ["DOCUMENT", "cpu_name", "host_line", "replace_section", "write_section", "published", "exit_published"]


def _markers(name: str) -> tuple[str, str]:
    if not re.fullmatch(r"[a-z0-9_-]+", name):
        raise ValueError(f"section name {name!r}: lower-case letters, digits, '-' and '_' only")
    return f"<!-- bench:{name} begin -->", f"<!-- bench:{name} end -->"


def cpu_name() -> str:
    """The CPU's model name from ``/proc/cpuinfo``, else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def host_line(command: str, when: datetime | None = None) -> str:
    """``command`` — CPU, cores, OpenCL device, UTC date: the header of a regenerated section."""
    when = when or datetime.now(timezone.utc)
    try:
        from merge_cl.context import runtime

        device = runtime().description
    except Exception as exc:  # noqa: BLE001 - the header must not hide the results of a finished run
        device = f"no OpenCL device ({type(exc).__name__})"
    return (f"`{command}` on {cpu_name()}, {os.cpu_count()} CPUs, OpenCL {device}; "
            f"{when.strftime('%Y-%m-%d %H:%M')} UTC.")


def replace_section(document: str, name: str, body: str) -> str:
    """``document`` with section ``name``'s content replaced by ``body``; appended at the end if absent."""
    begin, end = _markers(name)
    block = f"{begin}\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if len(pattern.findall(document)) > 1:
        raise ValueError(f"{DOCUMENT.name}: section {name!r} appears more than once")
    if pattern.search(document):
        return pattern.sub(lambda _m: block, document)
    return document.rstrip("\n") + "\n\n" + block + "\n"


def write_section(name: str, body: str, document: Path | None = None) -> None:
    """Replace section ``name`` of ``document`` (default :data:`DOCUMENT`) by ``body`` (atomically:
    temporary file, then rename)."""
    document = document or DOCUMENT
    text = document.read_text(encoding="utf-8") if document.exists() else "# Benchmarks\n"
    new = replace_section(text, name, body)
    tmp = document.with_name(f".{document.name}.tmp{os.getpid()}")
    tmp.write_text(new, encoding="utf-8")
    os.replace(tmp, document)


class _Tee(io.TextIOBase):
    """Writes to the terminal and keeps a copy."""

    def __init__(self, out: TextIO) -> None:
        self.out, self.copy = out, io.StringIO()

    def write(self, s: str) -> int:
        self.out.write(s)
        self.copy.write(s)
        return len(s)

    def flush(self) -> None:
        self.out.flush()


@contextmanager
def published(name: str, command: str | None = None) -> Iterator[None]:
    """Run the block with stdout copied; on normal exit write the copy as section ``name`` of the document.

    Used as ``with published("speed"): status = main()``; a non-zero ``status`` is reported by raising
    ``SystemExit(status)`` inside the block, which leaves the document unchanged. ``HDRCAP_BENCH_NO_DOC=1``
    keeps the document unchanged too (a run with non-default options, or a quick try).
    """
    command = command or " ".join(["python", os.path.relpath(sys.argv[0], ROOT), *sys.argv[1:]])
    saved, tee = sys.stdout, _Tee(sys.stdout)
    sys.stdout = tee  # type: ignore[assignment]
    try:
        yield
    finally:
        sys.stdout = saved
    if os.environ.get("HDRCAP_BENCH_NO_DOC") == "1":
        return
    write_section(name, host_line(command) + "\n\n" + tee.copy.getvalue())
    print(f"(written to {DOCUMENT}, section {name})")


def exit_published(name: str, main: Callable[[], int | None]) -> None:
    """``sys.exit(main())`` with the output published on status 0 (the scripts' ``__main__`` line)."""
    with published(name):
        status = int(main() or 0)
        if status:
            raise SystemExit(status)
    sys.exit(0)
