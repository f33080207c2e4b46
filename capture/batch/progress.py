"""What a batch run shows: a progress line (done / failed / skipped, rate, time left) and a closing table."""

from __future__ import annotations

import sys
import time
from collections import Counter
from typing import TextIO

__all__ = ["Progress", "closing_table"]

STATUSES = ("written", "skipped", "failed")


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """Counts outcomes and redraws one line on ``stream`` (a terminal: on every bracket; else a line every
    ``every_s`` seconds, for logs); the rate counts brackets merged or failed, not skipped ones, so the
    time left is that of the work left."""

    def __init__(self, total: int, stream: TextIO = sys.stderr, enabled: bool = True, every_s: float = 10.0,
                 label: str = "brackets") -> None:
        self.total, self.stream, self.enabled, self.every_s, self.label = total, stream, enabled, every_s, label
        self.counts: Counter[str] = Counter()
        self.t0 = time.monotonic()
        self._last = 0.0
        self._tty = enabled and getattr(stream, "isatty", lambda: False)()

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.t0

    def rate(self) -> float:
        worked = self.counts["written"] + self.counts["failed"] + self.counts["reduced"]
        return worked / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def line(self) -> str:
        done = sum(self.counts.values())
        rate = self.rate()
        left = self.total - done
        eta = _clock(left / rate) if rate > 0 and left else ("0:00" if not left else "?")
        parts = [f"{n} {s}" for s, n in sorted(self.counts.items())]
        return (f"{done}/{self.total} {self.label} ({', '.join(parts) or 'none yet'}) · {rate:.2f}/s · "
                f"{_clock(self.elapsed_s)} elapsed, {eta} left")

    def update(self, status: str) -> None:
        self.counts[status] += 1
        if not self.enabled:
            return
        now = time.monotonic()
        if self._tty:
            self.stream.write("\r\033[K" + self.line())
            self.stream.flush()
        elif now - self._last >= self.every_s or sum(self.counts.values()) == self.total:
            self._last = now
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()


def closing_table(outcomes: list, elapsed_s: float, max_failed: int = 20) -> str:
    """Counts per status, time and rate, then the failed brackets with their reasons."""
    counts = Counter(o.status for o in outcomes)
    worked = counts["written"] + counts["failed"]
    lines = [f"{'status':<10}{'brackets':>10}"]
    lines += [f"{s:<10}{counts[s]:>10}" for s in STATUSES]
    lines.append(f"{'total':<10}{len(outcomes):>10}   in {_clock(elapsed_s)}"
                 + (f", {worked / elapsed_s:.2f} brackets/s merged" if elapsed_s > 0 and worked else ""))
    failed = [o for o in outcomes if o.status == "failed"]
    for o in failed[:max_failed]:
        lines.append(f"  failed {o.key}: {o.reason}")
    if len(failed) > max_failed:
        lines.append(f"  … and {len(failed) - max_failed} more (see the run catalog)")
    return "\n".join(lines)
