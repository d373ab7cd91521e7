"""`RawScan`: one scan as a file holds it, before any cleaning; `chunks` to cut it into pieces, and
`coordinate_dtype` to write its coordinates no coarser than they were measured."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True, eq=False)
class RawScan:
    """One scan as stored in a file, before any cleaning. Coordinates in the file's units."""

    points: np.ndarray  # (n, 3) float64, as in the file (NaN/Inf kept; organized clouds keep NaN pixels)
    intensity: np.ndarray | None  # (n,) float32, as in the file (no rescaling)
    colors: np.ndarray | None  # (n, 3) uint8
    pose: np.ndarray | None  # (4, 4) float64 sensor -> file world frame; None if the file records none
    name: str  # E57 scan name if set, else file stem (+ "_<i>" for several scans)
    grid: tuple[int, int] | None  # (rows, cols) for organized clouds, row-major; else None
    time: float | None = None  # a recording's frame: acquisition time, seconds (its header stamp)

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.shape != (n, 3):
            raise ValueError(f"RawScan.points must be (n, 3), got {self.points.shape}")
        if self.intensity is not None and self.intensity.shape != (n,):
            raise ValueError(f"RawScan.intensity must be ({n},), got {self.intensity.shape}")
        if self.colors is not None and self.colors.shape != (n, 3):
            raise ValueError(f"RawScan.colors must be ({n}, 3), got {self.colors.shape}")
        if self.pose is not None and self.pose.shape != (4, 4):
            raise ValueError(f"RawScan.pose must be (4, 4), got {self.pose.shape}")
        if self.grid is not None and self.grid[0] * self.grid[1] != n:
            raise ValueError(f"RawScan.grid {self.grid} does not hold {n} points")


def chunks(scan: RawScan, chunk: int) -> Iterator[RawScan]:
    """A whole scan as RawScans of at most `chunk` points (the grid does not survive slicing)."""
    n = len(scan.points)
    if n <= chunk:
        yield scan
        return
    for i in range(0, n, chunk):
        part = slice(i, i + chunk)
        yield replace(scan, points=scan.points[part], grid=None,
                      intensity=None if scan.intensity is None else scan.intensity[part],
                      colors=None if scan.colors is None else scan.colors[part])  # fmt: skip


# The most a coordinate written as float32 may move (metres): float32 keeps it within 0.06 mm up to
# 1 km from the origin; survey coordinates 98 km out would move up to 4 mm, so they go out as double.
FLOAT32_TOLERANCE = 1e-4


def coordinate_dtype(points: np.ndarray, tolerance: float = FLOAT32_TOLERANCE) -> str:
    """'<f4' when every finite coordinate of `points` survives float32 within `tolerance` (m), else '<f8'."""
    finite = np.asarray(points, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if not finite.size:
        return "<f4"
    lost = np.abs(finite.astype(np.float32).astype(np.float64) - finite).max()
    return "<f4" if lost <= tolerance else "<f8"
