"""The point-cloud readers' data types: a whole cloud (:class:`Cloud`, :func:`lvlgpu.io.clouds.read_cloud`)
and a chunk of one (:class:`CloudChunk`, :mod:`lvlgpu.io.chunks`, :mod:`lvlgpu.io.e57`).

Their own module, importing nothing of lvlgpu.io, so the readers import one way:
io/chunks.py -> io/clouds.py -> io/e57.py -> here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class Cloud:
    """A point cloud read from a file.

    Attributes:
        points: (N, 3) x, y, z in metres; float32 where the file stores float32, else float64.
        colors: (N, 3) uint8 RGB, or None when the file has no colour.
        extra: further per-point properties, name -> (N,) array (PCD fields with COUNT > 1
            give (N, COUNT)), in file order, in the file's dtype.
        skipped_nonfinite: points dropped because a coordinate was NaN or infinite.
        path: the file read.
        skipped_invalid: points dropped because the scanner flagged them invalid (E57's
            invalid states; a non-finite E57 point is counted here too).
    """

    points: np.ndarray
    colors: np.ndarray | None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    skipped_nonfinite: int = 0
    path: Path | None = None
    skipped_invalid: int = 0

    def __len__(self) -> int:
        return len(self.points)



@dataclass(frozen=True, eq=False)
class CloudChunk:
    """Consecutive rows of a cloud file.

    Attributes:
        points: (n, 3) x, y, z in metres, C-contiguous; float32 where the file stores float32,
            else float64 (the policy of :func:`lvlgpu.io.clouds.read_cloud`); finite rows only.
        colors: (n, 3) uint8 RGB, or None when the file has no colour.
        start: the file row of the chunk's first row.
        rows: the file rows the chunk covers (n plus the non-finite rows dropped).
        skipped_nonfinite: rows dropped because a coordinate was NaN or infinite.
    """

    points: np.ndarray
    colors: np.ndarray | None
    start: int
    rows: int
    skipped_nonfinite: int = 0

    def __len__(self) -> int:
        return len(self.points)
