"""Injected write failures for testing disk-full behaviour without a full disk.

When the environment variable ``HDRCAP_FAULT_ENOSPC`` names a file and that
file exists, every output write of the daemon (radiance map, preview, source
frames, the free-space probe) raises ``OSError(ENOSPC)`` before touching the
disk — exactly what a full filesystem returns. Creating or deleting the file
while the daemon runs fills or "frees" the disk. Unset, this costs one
``os.environ`` lookup per write.
"""

from __future__ import annotations

import errno
import os

__all__ = ["check_write"]


def check_write(path: object) -> None:
    flag = os.environ.get("HDRCAP_FAULT_ENOSPC")
    if flag and os.path.exists(flag):
        raise OSError(errno.ENOSPC, f"No space left on device (injected by HDRCAP_FAULT_ENOSPC={flag})", str(path))
