"""Reduce a cloud's size: random sampling as in the paper (seeded), or one point per voxel.

`random` keeps a uniformly random subset (`ratio` of the points, or exactly `target` points); the same
`seed` picks the same points. `voxel` keeps, in every cube of side `voxel_size`, the measured point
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
        keep = np.sort(np.random.default_rng(config.seed).choice(n, size=k, replace=False))
    log.info("%s: kept %d of %d points (%s)", cloud.name, len(keep), n, config.method)
    return cloud.select(keep)
