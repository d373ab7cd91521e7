"""The free-space test: what one scanner saw through is empty, so another scan's points there conflict."""

from __future__ import annotations

import math

import numpy as np

BIN_DEG = 1.0  # direction bins of the free-space test


class FreeSpace:
    """What one scanner saw through: per BIN_DEG direction bin, the nearest return; nearer is empty."""

    def __init__(self, points: np.ndarray):
        """points : (n, 3) in the scanner's own frame."""
        self.near = np.full(self._size(), np.inf)
        r, key = self._bins(points)
        np.minimum.at(self.near, key, r)

    @staticmethod
    def _size() -> int:
        return int(math.ceil(360 / BIN_DEG) + 1) * int(math.ceil(180 / BIN_DEG) + 1)

    @staticmethod
    def _bins(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.linalg.norm(points, axis=1)
        step = math.radians(BIN_DEG)
        az = np.floor((np.arctan2(points[:, 1], points[:, 0]) + math.pi) / step).astype(np.int64)
        el = np.floor((np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-12), -1, 1)) + math.pi / 2) / step)
        return r, az * int(math.ceil(180 / BIN_DEG) + 1) + el.astype(np.int64)

    def conflicts(self, points: np.ndarray, tol: float) -> float:
        """Share of points (n, 3, this scanner's frame) nearer than its nearest return by more than tol."""
        if not len(points):
            return 0.0
        r, key = self._bins(points)
        near = self.near[key]
        return float(((r < near - tol) & np.isfinite(near)).mean())
