"""Remove outliers: radius outlier removal as in the paper, or statistical outlier removal.

`radius` drops points with fewer than `min_neighbors` points (themselves included) within `radius`
metres (isolated returns from reflections and dust). A terrestrial scanner's points spread apart
with range, so with `radius_per_m` the radius grows with each point's distance from the scanner
that returned it, to `radius_per_m` times that distance (never below `radius`): far walls and
machines keep their sparse but true returns, a stray point in mid-air still has no neighbours.
`statistical` drops points whose mean distance to their `neighbors` nearest points exceeds the
cloud's mean by `std_ratio` standard deviations. A filter that removes more than `warn_above` of
the cloud logs a warning; one that would remove every point fails.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from dtpipe.artifacts import PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig
from dtpipe.stages import _o3d

VERSION = 2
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
    radius_per_m: float | None = Field(
        None,
        gt=0,
        description="radius: grow the radius to this many metres per metre of range from the point's scanner (null: fixed).",
    )
    neighbors: int = Field(20, ge=2, description="statistical: number of nearest neighbours to average over.")
    std_ratio: float = Field(
        2.0, gt=0, description="statistical: keep points within this many standard deviations."
    )
    warn_above: float = Field(
        0.5, gt=0, le=1, description="Warn when the filter removes more than this fraction of the points."
    )

    @model_validator(mode="after")
    def _range_is_used(self) -> Config:
        if self.radius_per_m is not None and self.method != "radius":
            raise ValueError("radius_per_m applies to method: radius only; remove it or set method: radius")
        return self


def _by_range(cloud: PointCloud, config: Config, step: float = 1.15) -> np.ndarray:
    """Indices of the points with at least `min_neighbors` points within their own radius: the
    larger of `radius` and `radius_per_m` x their range, rounded up to steps of `step`x."""
    o3d = _o3d.o3d()
    pts = cloud.points.astype(np.float64)
    rng = np.linalg.norm(pts - cloud.sensors[cloud.point_sensors(), :3, 3], axis=1)
    want = np.maximum(config.radius, config.radius_per_m * rng)
    band = np.ceil(np.log(want / config.radius) / np.log(step) - 1e-9).astype(int)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(pts.astype(np.float32)))
    nns.hybrid_index(float(config.radius * step ** band.max()))
    keep = np.zeros(len(pts), bool)
    for b in np.unique(band):
        rows = np.flatnonzero(band == b)
        _, _, counts = nns.hybrid_search(o3d.core.Tensor(pts[rows].astype(np.float32)),
                                         float(config.radius * step**b), config.min_neighbors)  # fmt: skip
        keep[rows] = counts.numpy() >= config.min_neighbors
    return np.flatnonzero(keep)


def run(inputs: tuple[PointCloud], config: Config) -> PointCloud:
    (cloud,) = inputs
    n = len(cloud)
    if n == 0:
        raise BadInput(cloud.name, "the cloud has no points", fix="check the stages before denoise")
    pc = _o3d.cloud(cloud.points)
    ranged = config.radius_per_m is not None and cloud.point_sensors() is not None
    if config.radius_per_m is not None and config.method == "radius" and not ranged:
        log.warning("%s: radius_per_m needs the scanners' positions, which this cloud lacks; using radius %s m",
                    cloud.name, config.radius)  # fmt: skip
    if config.method == "radius" and ranged:
        kept = _by_range(cloud, config)
        setting = f"radius {config.radius} m or {config.radius_per_m} m per m of range, min_neighbors {config.min_neighbors}"
    elif config.method == "radius":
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
