"""One bracket on its way through the daemon's stages (:mod:`.pipeline`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime

import numpy as np

from ..camera import Frame
from ..pipeline import Aligned, BracketResult
from ..cameras.sources import Taken

__all__ = ["Job"]


@dataclass
class Job:
    """One bracket on its way through the stages."""

    n: int
    nominal_s: list[float]
    frames: list[Frame]
    captured_at: datetime
    stage_s: dict[str, float] = field(default_factory=dict)
    offsets: list[tuple[int, int]] | None = None
    confidence: list[float] | None = None
    reference: int = 0
    radiance: np.ndarray | None = None
    clipped: np.ndarray | None = None
    preview_jpeg: bytes | None = None  # the preview's JPEG file, encoded by the merge stage
    curve_source: str = ""
    curve_id: int | None = None
    stats: dict[str, float] | None = None
    clipped_share: float | None = None
    consistency_rms: float | None = None
    taken: Taken | None = None
    buffer: np.ndarray | None = None  # from the pipeline's BufferPool (radiance is a view of it)
    aligned: Aligned | None = None  # the align stage's result, for the merge stage
    offsets_checked: bool = False  # the align stage checked them through the run's curve (check_offsets)
    result: BracketResult | None = None  # the merge stage's result (its radiance is the buffer)
    exposure_flagged: list[int] | None = None

    @property
    def times_s(self) -> np.ndarray:
        return np.array([f.meta.exposure_s for f in self.frames], dtype=np.float64)
