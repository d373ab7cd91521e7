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
With `see_through`, a point goes first when another scanner saw through it: that scanner's
returns around the ray to it (the nearest in its cell and the 8 around, cells of twice the
scanner's angular spacing, every one of them holding a return) lie more than `see_through`
metres beyond it, so the space was empty (`_seen_through`). That removes stray returns in mid-air and the mixed pixels trailing off an
edge wherever a second station looked, however many neighbours they have, and none of a
surface's sparse returns, which no ray passes; a scanner with no return around the ray says
nothing. It needs the scanners' positions and at most `SEE_THROUGH_SENSORS` of them.
`statistical` drops points whose mean distance to their `neighbors` nearest points exceeds the
cloud's mean by `std_ratio` standard deviations. A filter that removes more than `warn_above` of
the cloud logs a warning; one that would remove every point fails.

`radius` works in square tiles (plan view) when `tile` says so, or when the run's memory budget
could not hold the search of the whole cloud (about 190 bytes a point): each tile is searched with
the points within the farthest any point's radius (or grazing reach) goes, so a tiled run keeps
exactly the points an untiled one does, in a fraction of the memory.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from dtpipe import progress
from dtpipe.artifacts import PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig, budget
from dtpipe.stages import _o3d

VERSION = 4
TAKES = (In(PointCloud, "cloud"),)
GIVES = PointCloud

log = logging.getLogger(__name__)
GRAZING_DEG = 60.0  # grazing_reach: the least incidence (ray to surface normal) of a kept sparse point
GRAZING_FIT = 0.15  # grazing_reach: how far off its neighbours' plane it may lie, in radii
GRAZING_NEIGHBORS = 32  # grazing_reach: the plane is fitted to at most this many neighbours
SEE_THROUGH_SENSORS = 64  # see_through: clouds of more scanners (mobile frames) are not checked
SEE_THROUGH_DEG = 75.0  # see_through: a ray meeting a point's surface more steeply says nothing of it
SEE_THROUGH_PER_POINT = 300  # bytes: see_through's peak (measured: 270-290 a point on 1-2 M points)
SEE_THROUGH_FLAT = 0.05  # see_through: on a surface: neighbours' least variance at most this share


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
    see_through: float | None = Field(
        None,
        gt=0,
        description="First drop points another scanner saw through: its returns around the ray lie this many metres beyond them (null: off).",
    )
    neighbors: int = Field(20, ge=2, description="statistical: number of nearest neighbours to average over.")
    std_ratio: float = Field(
        2.0, gt=0, description="statistical: keep points within this many standard deviations."
    )
    tile: float | None = Field(
        None,
        gt=0,
        description="radius: work in square tiles of this many metres (plan view), each searched with its neighbours' points within the farthest reach, so the result is the untiled one; null: the whole cloud, or tiles sized by the memory budget when it needs them.",
    )
    warn_above: float = Field(
        0.5, gt=0, le=1, description="Warn when the filter removes more than this fraction of the points."
    )

    @model_validator(mode="after")
    def _range_is_used(self) -> Config:
        for name in ("radius_per_m", "grazing_reach", "tile"):
            if getattr(self, name) is not None and self.method != "radius":
                raise ValueError(f"{name} applies to method: radius only; remove it or set method: radius")
        return self


STEP = 1.15  # radius_per_m: radii are rounded up to steps of this factor (one search per step)
PER_POINT = 160  # bytes a point costs while its tile is searched (measured: 150 on 3M points)
KEPT_PER_POINT = 33  # bytes a point of the whole cloud costs besides: its band, the mask, the output
TILES = (64.0, 32.0, 16.0, 8.0, 4.0, 2.0)  # metres: the tile sizes a memory budget chooses from


def _bands(cloud: PointCloud, config: Config) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Each point's radius step (n,) int, its scanner's position (n, 3) or None, and the farthest
    any point's search reaches (the margin a tile needs), metres."""
    pts = cloud.points.astype(np.float64)
    index = cloud.point_sensors()
    origins = cloud.sensors[index, :3, 3] if index is not None else None
    per_m = (config.radius_per_m or 0.0) if origins is not None else 0.0
    if per_m:
        want = np.maximum(config.radius, per_m * np.linalg.norm(pts - origins, axis=1))
        band = np.ceil(np.log(want / config.radius) / np.log(STEP) - 1e-9).astype(int)
    else:
        band = np.zeros(len(pts), int)
    reach = (config.grazing_reach or 1.0) if origins is not None else 1.0
    return band, origins, float(reach * config.radius * STEP ** (band.max() if len(band) else 0))


def _tiles(xy: np.ndarray, size: float | None, margin: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(core, context) index arrays of the square tiles of `size` m covering the points `xy` (n, 2):
    a tile's own points, and those within `margin` of its square (its own included). None: one tile."""
    if size is None:
        every = np.arange(len(xy))
        return [(every, every)]
    cell = np.floor(xy / size).astype(np.int64)
    keys, owner = np.unique(cell, axis=0, return_inverse=True)
    order = np.argsort(owner.ravel(), kind="stable")
    edges = np.searchsorted(owner.ravel()[order], np.arange(len(keys) + 1))
    by_x = np.argsort(xy[:, 0], kind="stable")
    xs = xy[by_x, 0]
    out = []
    for k, (i, j) in enumerate(keys):
        lo, hi = np.array([i, j]) * size - margin, np.array([i + 1, j + 1]) * size + margin
        band = by_x[np.searchsorted(xs, lo[0]) : np.searchsorted(xs, hi[0])]  # the column, then its rows
        context = np.sort(band[(xy[band, 1] >= lo[1]) & (xy[band, 1] < hi[1])])
        out.append((order[edges[k] : edges[k + 1]], context))
    return out


def _largest_tile(xy: np.ndarray, size: float, margin: float) -> int:
    """The most points any tile of `size` m holds with its margin (an upper bound: whole cells)."""
    step = min(size, max(margin, size / 8))
    cell = np.floor(xy / step).astype(np.int64)
    keys, counts = np.unique(cell, axis=0, return_counts=True)
    grid = np.zeros(tuple(keys.max(0) - keys.min(0) + 1), np.int64)
    grid[tuple((keys - keys.min(0)).T)] = counts
    span = int(np.ceil(size / step)) + 2 * int(np.ceil(margin / step))  # cells a tile and its margin cover
    total = np.pad(grid, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    a, b = min(span, grid.shape[0]), min(span, grid.shape[1])
    windows = total[a:, b:] - total[:-a, b:] - total[a:, :-b] + total[:-a, :-b]
    return int(windows.max())


def tile_size(cloud: PointCloud, config: Config, allowed: int | None, margin: float) -> float | None:
    """The tile size to work in: `config.tile`, or, when the whole cloud would need more than
    `allowed` bytes, the largest of TILES (over twice the search `margin`) whose fullest tile
    fits (the smallest if none does)."""
    if config.tile is not None or allowed is None:
        return config.tile
    n = len(cloud)
    if n * (PER_POINT + KEPT_PER_POINT) <= allowed:
        return None
    xy = cloud.points[:, :2].astype(np.float64)
    fits = [
        t
        for t in TILES
        if t > 2 * margin and _largest_tile(xy, t, margin) * PER_POINT + n * KEPT_PER_POINT <= allowed
    ]
    return fits[0] if fits else min((t for t in TILES if t > 2 * margin), default=TILES[-1])


def memory(inputs: tuple[PointCloud], config: Config) -> tuple[int, str, str]:
    """Bytes at the peak: the whole cloud's search, or (radius) its fullest tile's, or `see_through`'s."""
    (cloud,) = inputs
    n = len(cloud)
    need = n * (PER_POINT + KEPT_PER_POINT)
    if config.method == "radius" and n:
        _, _, margin = _bands(cloud, config)
        xy = cloud.points[:, :2].astype(np.float64)
        sizes = [config.tile] if config.tile is not None else [t for t in TILES if t > 2 * margin][-1:]
        need = min([need] + [_largest_tile(xy, t, margin) * PER_POINT + n * KEPT_PER_POINT for t in sizes])
    if config.see_through is not None:  # before the filter, on the whole cloud at once
        need = max(need, n * SEE_THROUGH_PER_POINT)
    return need, f"{n:,} points", "thin the cloud first (ingest.voxel, downsample.ratio) or raise the budget"


def _by_range(cloud: PointCloud, config: Config, allowed: int | None = None) -> np.ndarray:
    """Indices of the points with at least `min_neighbors` points within their own radius: the
    larger of `radius` and `radius_per_m` x their range (`radius` alone without `radius_per_m` or
    scanner positions), rounded up to steps of STEP x; with `grazing_reach`, and the points
    `_grazing` keeps. In tiles (`tile_size`: the config's, or what `allowed` bytes need), each
    searched with the points within the farthest reach of its square: the same points as the
    whole cloud at once."""
    pts = cloud.points.astype(np.float64)
    band, origins, margin = _bands(cloud, config)
    tile = tile_size(cloud, config, allowed, margin)
    keep = np.zeros(len(pts), bool)
    tiles = _tiles(pts[:, :2], tile, margin)
    if tile is not None:
        log.info("%s: %d tiles of %g m (each with a margin of %.2f m)", cloud.name, len(tiles), tile, margin)
    for k, (core, context) in enumerate(tiles):
        with progress.scaled(k / len(tiles), 1 / len(tiles)):
            keep[core] = _keep(pts[context], None if origins is None else origins[context], band[context],
                               np.isin(context, core, assume_unique=True), config, margin)  # fmt: skip
    return np.flatnonzero(keep)


def _keep(pts: np.ndarray, origins: np.ndarray | None, band: np.ndarray, core: np.ndarray, config: Config,
          margin: float) -> np.ndarray:  # fmt: skip
    """Which of the `core` (n,) bool points of (n, 3) `pts` have their neighbours (searched among
    all of `pts`) -> bool (core.sum(),), in the order of `pts`."""
    o3d = _o3d.o3d()
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(pts.astype(np.float32)))
    nns.hybrid_index(margin)
    keep = np.zeros(len(pts), bool)
    for b in np.unique(band[core]):
        rows = np.flatnonzero(core & (band == b))
        _, _, counts = nns.hybrid_search(o3d.core.Tensor(pts[rows].astype(np.float32)),
                                         float(config.radius * STEP**b), config.min_neighbors)  # fmt: skip
        keep[rows] = counts.numpy() >= config.min_neighbors
    if config.grazing_reach is not None and origins is not None:
        for b in np.unique(band[core & ~keep]):
            rows = np.flatnonzero(core & ~keep & (band == b))
            for chunk in np.array_split(rows, max(1, len(rows) // 50_000)):
                keep[chunk] = _grazing(nns, pts, origins, chunk, config.radius * STEP**b, config)
    return keep[core]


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


def _seen_through(pts: np.ndarray, index: np.ndarray, origins: np.ndarray, margin: float) -> np.ndarray:
    """(n,) bool: which points (n, 3), each returned by scanner `index` (n,) of `origins` (k, 3),
    lie more than `margin` in front of another scanner's nearest return around the ray to them
    (in its cell and the 8 around, each with a return),
    unless they lie on a surface (their 16 nearest points nearly in a plane, `SEE_THROUGH_FLAT`)
    that the ray would meet above `SEE_THROUGH_DEG` of incidence: a ray that steep returns
    nothing, and the returns beside it (from behind an edge) say nothing of the point."""
    from dtpipe.completion.freespace import FreeSpace

    o3d = _o3d.o3d()
    rng = np.random.default_rng(0)
    votes = []
    for j, origin in enumerate(origins):
        mine = np.flatnonzero(index == j)
        if len(mine) < 64 or len(mine) == len(pts):
            continue
        ang, r = FreeSpace.polar(pts, origin, 0.0)  # azimuth x cos(elevation), elevation; range
        sub = rng.choice(mine, min(len(mine), 4096), replace=False)
        nns = o3d.core.nns.NearestNeighborSearch(
            o3d.core.Tensor(np.c_[ang[mine], np.zeros(len(mine))].astype(np.float32))
        )
        nns.knn_index()
        _, d2 = nns.knn_search(o3d.core.Tensor(np.c_[ang[sub], np.zeros(len(sub))].astype(np.float32)), 2)
        cell = 2 * max(float(np.median(np.sqrt(d2.numpy()[:, 1]))), 1e-5)  # twice the angular spacing
        ij = np.floor(ang / cell).astype(np.int64)
        ij -= ij.min(0)
        shape = tuple(ij.max(0) + 1)
        depth = np.full(shape, np.inf)
        np.minimum.at(depth, (ij[mine, 0], ij[mine, 1]), r[mine])
        pad = np.pad(depth, 1, constant_values=np.inf)
        around = [
            pad[1 + a : 1 + a + shape[0], 1 + b : 1 + b + shape[1]] for a in (-1, 0, 1) for b in (-1, 0, 1)
        ]
        near = np.min(around, axis=0)
        full = np.all(
            np.isfinite(around), axis=0
        )  # a cell with no return (a steep surface's dropout) proves nothing
        d = near[ij[:, 0], ij[:, 1]]
        hit = np.flatnonzero((index != j) & full[ij[:, 0], ij[:, 1]] & (r < d - margin))
        votes.append((origin, hit))
    candidates = np.unique(np.concatenate([h for _, h in votes])) if votes else np.zeros(0, np.int64)
    through = np.zeros(len(pts), bool)
    if not len(candidates):
        return through
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(pts.astype(np.float32)))
    nns.knn_index()
    normal, flat = np.zeros((len(pts), 3)), np.zeros(len(pts), bool)
    for chunk in np.array_split(candidates, max(1, len(candidates) // 100_000)):  # 100 MB at a time
        idx, _ = nns.knn_search(o3d.core.Tensor(pts[chunk].astype(np.float32)), 16)
        near = pts[idx.numpy()]
        dev = near - near.mean(1, keepdims=True)
        value, vector = np.linalg.eigh(np.einsum("nki,nkj->nij", dev, dev))
        normal[chunk] = vector[:, :, 0]
        flat[chunk] = value[:, 0] <= SEE_THROUGH_FLAT * value.sum(1)  # on a surface, not in a blob
    cut = np.cos(np.radians(SEE_THROUGH_DEG))
    for origin, hit in votes:
        ray = pts[hit] - origin
        ray /= np.maximum(np.linalg.norm(ray, axis=1), 1e-12)[:, None]
        steep = flat[hit] & (np.abs(np.einsum("ij,ij->i", ray, normal[hit])) <= cut)
        through[hit[~steep]] = True
    return through


def run(inputs: tuple[PointCloud], config: Config) -> PointCloud:
    (cloud,) = inputs
    if len(cloud) == 0:
        raise BadInput(cloud.name, "the cloud has no points", fix="check the stages before denoise")
    if config.see_through is not None:
        index = cloud.point_sensors()
        if index is None or not 1 < len(cloud.sensors) <= SEE_THROUGH_SENSORS:
            log.warning("%s: see_through needs the positions of 2 to %d scanners, and the cloud has %s; not applied",
                        cloud.name, SEE_THROUGH_SENSORS, "none known" if index is None else len(cloud.sensors))  # fmt: skip
        else:
            through = _seen_through(
                cloud.points.astype(np.float64), index, cloud.sensors[:, :3, 3], config.see_through
            )
            log.info("%s: %d points another scanner saw through", cloud.name, int(through.sum()))
            cloud = cloud.select(np.flatnonzero(~through))
    n = len(cloud)
    if n == 0:
        raise BadInput(cloud.name, "every point lies where another scanner saw through",
                       fix="raise see_through or set it to null")  # fmt: skip
    wants = [k for k in ("radius_per_m", "grazing_reach") if getattr(config, k) is not None]
    ranged = bool(wants) and cloud.point_sensors() is not None
    if wants and not ranged:
        log.warning("%s: %s needs the scanners' positions, which this cloud lacks; using radius %s m",
                    cloud.name, " and ".join(wants), config.radius)  # fmt: skip
    if config.method == "radius":
        kept = _by_range(cloud, config, budget())
        setting = (f"radius {config.radius} m" + (f" or {config.radius_per_m} m per m of range" if ranged and config.radius_per_m
                   else "") + (f", grazing within {config.grazing_reach} radii" if ranged and config.grazing_reach else "")
                   + f", min_neighbors {config.min_neighbors}")  # fmt: skip
    else:
        _, kept = _o3d.cloud(cloud.points).remove_statistical_outlier(nb_neighbors=config.neighbors,
                                                                      std_ratio=config.std_ratio)  # fmt: skip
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
