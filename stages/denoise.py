"""Remove outliers: radius outlier removal as in the paper, or statistical outlier removal.

`radius` drops points with fewer than `min_neighbors` points (themselves included) within `radius`
metres (isolated returns from reflections and dust). A terrestrial scanner's points spread apart
with range, so with `radius_per_m` the radius grows with each point's distance from the scanner
that returned it, to `radius_per_m` times that distance (never below `radius`): far walls and
machines keep their sparse but true returns, a stray point in mid-air still has no neighbours.
A surface met at a grazing angle returns sparser points still, strung out along the rays; with
`grazing_reach` a point the count rejects is kept when at least `min_neighbors` points within
that many times its radius lie on a plane through it (within 0.15 of its radius, `GRAZING_FIT`)
that its scanner's ray meets at 60 degrees or more (`GRAZING_DEG`): it lies on a surface, not in
front of one. A mixed pixel between an edge and the wall behind lies off both and still goes.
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

VERSION = 3
TAKES = (In(PointCloud, "cloud"),)
GIVES = PointCloud

log = logging.getLogger(__name__)
GRAZING_DEG = 60.0  # grazing_reach: the least incidence (ray to surface normal) of a kept sparse point
GRAZING_FIT = 0.15  # grazing_reach: how far off its neighbours' plane it may lie, in radii
GRAZING_NEIGHBORS = 32  # grazing_reach: the plane is fitted to at most this many neighbours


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
    grazing_reach: float | None = Field(
        None,
        gt=1,
        description="radius: keep a rejected point whose neighbours within this many radii lie on a surface through it that its scanner meets at a grazing angle (null: off).",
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
        for name in ("radius_per_m", "grazing_reach"):
            if getattr(self, name) is not None and self.method != "radius":
                raise ValueError(f"{name} applies to method: radius only; remove it or set method: radius")
        return self


def _by_range(cloud: PointCloud, config: Config, step: float = 1.15) -> np.ndarray:
    """Indices of the points with at least `min_neighbors` points within their own radius: the
    larger of `radius` and `radius_per_m` x their range (`radius` alone without `radius_per_m`),
    rounded up to steps of `step`x; with `grazing_reach`, and the points `_grazing` keeps."""
    o3d = _o3d.o3d()
    pts = cloud.points.astype(np.float64)
    origins = cloud.sensors[cloud.point_sensors(), :3, 3]
    per_m = config.radius_per_m or 0.0
    want = np.maximum(config.radius, per_m * np.linalg.norm(pts - origins, axis=1))
    band = np.ceil(np.log(want / config.radius) / np.log(step) - 1e-9).astype(int)
    reach = config.grazing_reach or 1.0
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(pts.astype(np.float32)))
    nns.hybrid_index(float(reach * config.radius * step ** band.max()))
    keep = np.zeros(len(pts), bool)
    for b in np.unique(band):
        rows = np.flatnonzero(band == b)
        _, _, counts = nns.hybrid_search(o3d.core.Tensor(pts[rows].astype(np.float32)),
                                         float(config.radius * step**b), config.min_neighbors)  # fmt: skip
        keep[rows] = counts.numpy() >= config.min_neighbors
    if config.grazing_reach is not None:
        for b in np.unique(band[~keep]):
            rows = np.flatnonzero(~keep & (band == b))
            for chunk in np.array_split(rows, max(1, len(rows) // 50_000)):
                keep[chunk] = _grazing(nns, pts, origins, chunk, config.radius * step**b, config)
    return np.flatnonzero(keep)


def _grazing(
    nns, pts: np.ndarray, origins: np.ndarray, rows: np.ndarray, radius: float, config: Config
) -> np.ndarray:
    """Which points `rows` (k,) of `pts` (n, 3), seen from `origins` (n, 3), lie on the plane of
    their neighbours within `grazing_reach` x `radius` (at least `min_neighbors` of them), met by
    their ray at `GRAZING_DEG` or more -> bool (k,)."""
    o3d = _o3d.o3d()
    q = pts[rows]
    idx, _, counts = nns.hybrid_search(o3d.core.Tensor(q.astype(np.float32)), float(config.grazing_reach * radius),
                                       GRAZING_NEIGHBORS)  # fmt: skip
    idx, counts = idx.numpy(), counts.numpy()
    valid = (np.arange(idx.shape[1])[None] < counts[:, None])[..., None]
    near = pts[np.where(valid[..., 0], idx, 0)]
    mean = (near * valid).sum(1) / np.maximum(counts, 1)[:, None]
    dev = (near - mean[:, None]) * valid
    normal = np.linalg.eigh(np.einsum("nki,nkj->nij", dev, dev))[1][:, :, 0]  # least-variance direction
    ray = q - origins[rows]
    ray /= np.maximum(np.linalg.norm(ray, axis=1), 1e-12)[:, None]
    on_plane = np.abs(np.einsum("ni,ni->n", q - mean, normal)) <= GRAZING_FIT * radius
    grazing = np.abs(np.einsum("ni,ni->n", ray, normal)) <= np.cos(np.radians(GRAZING_DEG))
    return (counts >= config.min_neighbors) & on_plane & grazing


def run(inputs: tuple[PointCloud], config: Config) -> PointCloud:
    (cloud,) = inputs
    n = len(cloud)
    if n == 0:
        raise BadInput(cloud.name, "the cloud has no points", fix="check the stages before denoise")
    pc = _o3d.cloud(cloud.points)
    wants = [k for k in ("radius_per_m", "grazing_reach") if getattr(config, k) is not None]
    ranged = bool(wants) and cloud.point_sensors() is not None
    if wants and not ranged:
        log.warning("%s: %s needs the scanners' positions, which this cloud lacks; using radius %s m",
                    cloud.name, " and ".join(wants), config.radius)  # fmt: skip
    if config.method == "radius" and ranged:
        kept = _by_range(cloud, config)
        setting = (f"radius {config.radius} m" + (f" or {config.radius_per_m} m per m of range" if config.radius_per_m
                   else "") + (f", grazing within {config.grazing_reach} radii" if config.grazing_reach else "")
                   + f", min_neighbors {config.min_neighbors}")  # fmt: skip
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
