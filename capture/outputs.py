"""Where a bracket's products go and how they are written: dated folders, safe names, atomic files.

Layout: ``OUT/YYYY-MM-DD/<camera slug>_<YYYYmmddTHHMMSSfffZ>.exr`` (and ``.jpg`` for the
preview), dated by the capture time in UTC. The camera slug comes from
:meth:`capture.camera.CameraIdentity.slug`, which keeps only ``[A-Za-z0-9._-]``,
so camera-supplied strings can never form a path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from .radiance_io import RadianceFileError, atomic_temp, unlink_quietly


@dataclass(frozen=True)
class BracketPaths:
    radiance: Path
    preview: Path


def bracket_paths(out_dir: Path, camera_slug: str, captured_at: datetime, fmt: str = ".exr") -> BracketPaths:
    """Output paths of one bracket (the folder is created)."""
    if "/" in camera_slug or "\\" in camera_slug or camera_slug in ("", ".", ".."):
        raise ValueError(f"camera slug {camera_slug!r} is not a safe file name")
    t = captured_at.astimezone(timezone.utc)
    folder = Path(out_dir) / t.strftime("%Y-%m-%d")
    folder.mkdir(parents=True, exist_ok=True)
    stamp = t.strftime("%Y%m%dT%H%M%S") + f"{t.microsecond // 1000:03d}Z"
    base = f"{camera_slug}_{stamp}"
    n = 0
    while True:  # two brackets within one millisecond never overwrite each other
        name = base if n == 0 else f"{base}-{n}"
        paths = BracketPaths(folder / f"{name}{fmt}", folder / f"{name}.jpg")
        if not paths.radiance.exists() and not paths.preview.exists():
            return paths
        n += 1


def write_preview(path: str | os.PathLike[str], rgb8: np.ndarray, quality: int = 92) -> Path:
    """Write an 8-bit RGB preview JPEG (or PNG by extension) atomically."""
    path = Path(path)
    if rgb8.dtype != np.uint8 or rgb8.ndim != 3 or rgb8.shape[2] != 3:
        raise RadianceFileError(f"{path}: preview must be H×W×3 uint8, got {rgb8.dtype} {rgb8.shape}")
    fd, tmp = atomic_temp(path)
    os.close(fd)
    try:
        ok = cv2.imwrite(tmp, cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RadianceFileError(f"{path}: OpenCV could not write the preview")
        os.replace(tmp, path)
    except Exception:
        unlink_quietly(tmp)
        raise
    return path
