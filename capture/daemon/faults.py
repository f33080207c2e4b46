"""Injected write failures for testing disk-full behaviour without a full disk.

When the environment variable ``HDRCAP_FAULT_ENOSPC`` names a file and that
file exists, every output write of the daemon (radiance map, preview, source
frames, the free-space probe) raises ``OSError(ENOSPC)`` before touching the
disk — exactly what a full filesystem returns. Creating or deleting the file
while the daemon runs fills or "frees" the disk. Unset, this costs one
``os.environ`` lookup per write.

``HDRCAP_FAULT_DISK`` names a file holding a byte count C: while it exists,
the output filesystem reports C bytes of capacity of which the outputs in
the dated folders use their real size (free = C − their size), so retention
by free space can be tested on a "small disk" that pruning really frees.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

__all__ = ["check_write", "disk_usage"]


def check_write(path: object) -> None:
    flag = os.environ.get("HDRCAP_FAULT_ENOSPC")
    if flag and os.path.exists(flag):
        raise OSError(errno.ENOSPC, f"No space left on device (injected by HDRCAP_FAULT_ENOSPC={flag})", str(path))


def disk_usage(path: str | os.PathLike[str]) -> tuple[int, int, int]:
    """``shutil.disk_usage``-like ``(total, used, free)``, or the injected small disk (see the module docstring)."""
    flag = os.environ.get("HDRCAP_FAULT_DISK")
    if flag and os.path.exists(flag):
        try:
            capacity = int(Path(flag).read_text().strip())
        except (OSError, ValueError):
            return tuple(shutil.disk_usage(path))  # being rewritten: the real disk for this reading
        used = 0
        for p in Path(path).glob("[0-9][0-9][0-9][0-9]-[0-9][0-9]-[0-9][0-9]/*"):
            try:
                used += p.stat().st_size
            except OSError:  # removed meanwhile
                pass
        return capacity, used, capacity - used
    return tuple(shutil.disk_usage(path))
