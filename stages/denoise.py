"""Remove outliers: radius outlier removal as in the paper, or statistical outlier removal.

`radius` drops points with fewer than `min_neighbors` other points within `radius` metres (isolated
returns from reflections and dust). `statistical` drops points whose mean distance to their
`neighbors` nearest points exceeds the cloud's mean by `std_ratio` standard deviations. A filter that
removes more than `warn_above` of the cloud logs a warning; one that would remove every point fails.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field

from dtpipe.artifacts import PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig
from dtpipe.stages import _o3d

VERSION = 1
TAKES = (In(PointCloud, "cloud"),)
GIVES = PointCloud

log = logging.getLogger(__name__)


class Config(StageConfig):
    method: Literal["radius", "statistical"] = Field(
        "radius",
        description="radius: too few neighbours within a radius; statistical: far from its neighbours.",
    )
    radius: float = Field(0.05, gt=0, description="radius: search radius in metres.")
    min_neighbors: int = Field(
        6, ge=1, description="radius: a point needs at least this many neighbours within radius."
    )
    neighbors: int = Field(20, ge=2, description="statistical: number of nearest neighbours to average over.")
    std_ratio: float = Field(
        2.0, gt=0, description="statistical: keep points within this many standard deviations."
    )
    warn_above: float = Field(
        0.5, gt=0, le=1, description="Warn when the filter removes more than this fraction of the points."
    )


def run(inputs: tuple[PointCloud], config: Config) -> PointCloud:
    (cloud,) = inputs
    n = len(cloud)
    if n == 0:
        raise BadInput(cloud.name, "the cloud has no points", fix="check the stages before denoise")
    pc = _o3d.cloud(cloud.points)
    if config.method == "radius":
        _, kept = pc.remove_radius_outlier(nb_points=config.min_neighbors, radius=config.radius)
        setting = f"radius {config.radius} m, min_neighbors {config.min_neighbors}"
    else:
        _, kept = pc.remove_statistical_outlier(nb_neighbors=config.neighbors, std_ratio=config.std_ratio)
        setting = f"neighbors {config.neighbors}, std_ratio {config.std_ratio}"
    keep = np.asarray(kept, dtype=np.int64)
    removed = 1 - len(keep) / n
    if len(keep) == 0:
        raise BadInput(
            cloud.name,
            f"{config.method} outlier removal ({setting}) would remove all {n:,} points",
            fix="increase radius or lower min_neighbors (or std_ratio)",
        )
    if removed > config.warn_above:
        log.warning(
            "%s: %s outlier removal (%s) removed %.0f%% of %s points; the setting may be too strict for this point spacing",
            cloud.name,
            config.method,
            setting,
            100 * removed,
            f"{n:,}",
        )
    else:
        log.info("%s: removed %d of %d points (%.1f%%)", cloud.name, n - len(keep), n, 100 * removed)
    return cloud.select(keep)
