"""Voxel grids shared by the stages that thin or cluster clouds."""

from __future__ import annotations

import numpy as np


def voxel_index(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Group points (n, 3) into cubes of edge `size` on a grid anchored at the origin.

    Returns (first, inverse): first (m,) int64, sorted, is the index of the first point in each
    occupied voxel; inverse (n,) int64 gives each point's voxel as a position in `first`.
    """
    cell = np.floor(points / size).astype(np.int64)  # anchored at the origin, not at the data
    cell -= cell.min(axis=0)
    dims = cell.max(axis=0) + 1
    if np.prod(dims.astype(np.float64)) < 2**62:
        flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        _, first, inverse = np.unique(flat, return_index=True, return_inverse=True)
    else:  # a grid too fine for one int64 per cell
        _, first, inverse = np.unique(cell, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # number voxels by their first point, so `first` comes out sorted
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inverse.reshape(-1)]
