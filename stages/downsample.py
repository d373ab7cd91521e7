"""Reduce a cloud's size: random sampling as in the paper (seeded), or one point per voxel.

`random` keeps a uniformly random subset (`ratio` of the points, or exactly `target` points); the same
`seed` picks the same points. With `sparse_voxel`, every cube of that side first keeps one of its
points, picked at random, and the rest of the count is drawn uniformly from the others: dense
surfaces are thinned as before, while the sparse returns of far surfaces and of surfaces met at
a grazing angle (a point or two per cube) all stay, as no later stage can restore them. `voxel` keeps, in every cube of side `voxel_size`, the measured point
that comes first in the cloud, so every kept point is a real measurement with all its attributes.
The voxel grid is anchored at the origin, so the same point falls in the same voxel in every run.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field

from dtpipe.artifacts import PointCloud
from dtpipe.stage import In, StageConfig
from dtpipe.stages._grid import voxel_index

VERSION = 1
TAKES = (In(PointCloud, "cloud"),)
GIVES = PointCloud

log = logging.getLogger(__name__)


class Config(StageConfig):
    method: Literal["random", "voxel"] = Field(
        "random", description="random: uniform random subset; voxel: one point per voxel."
    )
    ratio: float = Field(
        0.5, gt=0, le=1, description="random: fraction of points to keep (ignored when target is set)."
    )
    target: int | None = Field(
        None, ge=1, description="random: keep exactly this many points (all if the cloud has fewer)."
    )
    sparse_voxel: float | None = Field(
        None,
        gt=0,
        description="random: every cube of this side (metres) keeps one of its points first, so sparse returns are not thinned away; null: uniform.",
    )
    voxel_size: float = Field(0.02, gt=0, description="voxel: edge of the voxel grid in metres.")
    seed: int = Field(
        0, ge=0, description="random: seed of the sampler; the same seed keeps the same points."
    )


def run(inputs: tuple[PointCloud], config: Config) -> PointCloud:
    (cloud,) = inputs
    n = len(cloud)
    if config.method == "voxel":
        if n == 0:
            return cloud
        keep, _ = voxel_index(cloud.points, config.voxel_size)
    else:
        k = min(config.target, n) if config.target is not None else int(round(n * config.ratio))
        keep = sample(cloud.points, k, config.seed, config.sparse_voxel)
    log.info("%s: kept %d of %d points (%s%s)", cloud.name, len(keep), n, config.method,
             f", one per {config.sparse_voxel} m cube first" if config.sparse_voxel and config.method == "random" else "")  # fmt: skip
    return cloud.select(keep)


def sample(points: np.ndarray, k: int, seed: int, voxel: float | None = None) -> np.ndarray:
    """Sorted indices (k,) of a seeded random subset of points (n, 3): uniform, or with `voxel`,
    one random point of every occupied cube of that side first (a random k of them where there
    are more cubes than k), then the rest drawn uniformly from the other points."""
    rng = np.random.default_rng(seed)
    n = len(points)
    if voxel is None or k == 0:
        return np.sort(rng.choice(n, size=k, replace=False))
    _, cube = voxel_index(points, voxel)
    order = rng.permutation(n)
    _, first = np.unique(cube[order], return_index=True)  # the first of each cube in a random order
    chosen = order[first]
    if len(chosen) >= k:
        return np.sort(rng.choice(chosen, size=k, replace=False))
    rest = np.ones(n, bool)
    rest[chosen] = False
    more = rng.choice(np.flatnonzero(rest), size=k - len(chosen), replace=False)
    return np.sort(np.concatenate([chosen, more]))
