"""Split a scene into structure (floor, walls, ceiling: RANSAC planes) and equipment objects (DBSCAN).

Planes are found one at a time with RANSAC (`plane_distance`) and kept as structure only when they
bound the room: a floor or ceiling is near-horizontal with at least `bound_fraction` of the other
points above (below) it; a wall is near-vertical, spans at least `min_wall_span` metres and has that
fraction of the other points on one side. The fraction counts the whole scene, floor and walls found
before included, so a big flat machine side fails it and stays with the equipment. What is left is
clustered with DBSCAN (`cluster_eps`, `cluster_min_points`), and clusters that come within
`merge_gap` of each other in plan view are joined (a machine's head above its body, the arcs of a
tank seen from different stations, split where grazing angles gave no returns), and with
`join_round` so are clusters that lie on one upright circle in plan (a tank's arcs seen from
opposite sides, farther apart than that: completed apart, the smaller arc's cylinder would be
fitted to a sliver); clusters smaller
than `min_object_points` (dust, mixed pixels, stray returns) are dropped, unless they span
`min_object_size` (a small machine far from the scanners). Every dropped cluster is logged with its
size, place and reason, and listed in the collection's meta["dropped"]. Planes are searched and
clusters built on a `voxel` grid, so both stay fast on millions of points. The output is one cloud
per object, largest first (`object_01`, ...), each with its upright bounding box in `meta`, then one
cloud per structure plane (`floor`, `wall_1`, ...) with its plane equation, and, when the scan has
intensity, the scene's 1st and 99th percentile (`intensity_range`, one grey scale for every mesh);
later stages run once per item. Each object is given a `class` and its probability `class_score`
by the `classifier` (`dtpipe.stages._classes`: shape features and a small network; the shipped one,
trained on scans of procedural equipment, knows machine_tool, cabinet, table, shelving, tank,
pipe_rack, robot, conveyor, cart and bin, and says unknown where it is unsure); a structure plane's
class is its role.
"""

from __future__ import annotations

import logging

import numpy as np
from pydantic import Field

from dtpipe import progress
from dtpipe.artifacts import Collection, PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import AssetPath, In, StageConfig
from dtpipe.stages import _o3d
from dtpipe.stages._boxes import upright_box
from dtpipe.stages._classes import SHIPPED, Classifier
from dtpipe.stages._grid import voxel_index

VERSION = 6
ROUND_FIT = 0.9  # join_round: the share of a cluster's voxels on its plan circle that makes it round ...
ROUND_ARC = 60.0  # ... the degrees of that circle they span, at least ...
ROUND_RADIUS = (0.15, 3.0)  # ... and its radius, metres (a tank's, not a wall's)
ROUND_HEIGHT = 0.5  # join_round: the share of the shorter cluster's height range the two must share
MAX_LISTED = 50  # dropped clusters listed in the collection's meta, largest first
TAKES = (In(PointCloud, "cloud"),)
GIVES = Collection[PointCloud]

log = logging.getLogger(__name__)


def _shipped_classifier():
    return SHIPPED


class Config(StageConfig):
    plane_distance: float = Field(
        0.03, gt=0, description="RANSAC inlier distance to a structure plane, metres."
    )
    plane_iterations: int = Field(1000, ge=10, description="RANSAC iterations per plane.")
    max_planes: int = Field(8, ge=0, description="Look for at most this many structure planes.")
    min_plane_points: int = Field(
        2000, ge=3, description="A structure plane needs at least this many points."
    )
    plane_angle: float = Field(
        10.0, gt=0, lt=45, description="Degrees a floor may tilt from level, or a wall from plumb."
    )
    min_wall_span: float = Field(
        2.5, gt=0, description="A wall spans at least this far horizontally, metres."
    )
    bound_fraction: float = Field(
        0.97,
        gt=0.5,
        le=1,
        description="Fraction of the other points that must lie on one side of a structure plane.",
    )
    voxel: float = Field(0.05, gt=0, description="Working grid for plane search and clustering, metres.")
    cluster_eps: float = Field(0.2, gt=0, description="DBSCAN neighbourhood radius, metres.")
    cluster_min_points: int = Field(
        4, ge=1, description="DBSCAN: occupied voxels within cluster_eps that make a core voxel."
    )
    merge_gap: float | None = Field(
        0.4, ge=0, description="Join clusters that come closer than this in plan view, metres (null: never)."
    )
    join_round: bool = Field(
        True,
        description="Join a cluster whose voxels lie on a round cluster's circle in plan (a tank's arcs seen from opposite sides), however far apart.",
    )
    min_object_points: int = Field(200, ge=1, description="Drop clusters with fewer points than this.")
    min_object_size: float | None = Field(
        0.3,
        gt=0,
        description="Keep a cluster with fewer points when it spans at least this far (a small machine far from the scanners), metres; it still needs a tenth of min_object_points (null: points only).",
    )
    box_trim: float = Field(
        0.01,
        ge=0,
        lt=0.5,
        description="Fraction of an object's points left outside its box on each side (edge returns).",
    )
    keep_structure: bool = Field(
        True, description="Also output the structure planes (to mesh floor and walls)."
    )
    fill_structure: bool = Field(
        True,
        description="Give each structure plane its full extent (blind spots and shadows filled, openings seen through kept) for mesh to build flat.",
    )
    structure_cell: float = Field(
        0.05, gt=0, description="Cell of the raster a structure plane's extent is found on, metres."
    )
    seed: int = Field(0, ge=0, description="Seed of the RANSAC plane search.")
    classifier: AssetPath | None = Field(
        default_factory=_shipped_classifier,
        json_schema_extra={"shown_default": "shipped"},
        description="Equipment classifier (a file from dtpipe train-classifier); default: the one shipped with dtpipe; null: objects get no class.",
    )


def _structure_role(
    cloud: np.ndarray, inlier: np.ndarray, plane: np.ndarray, config: Config, weight: np.ndarray | None = None
) -> str | None:
    """'floor', 'ceiling', 'wall' if the plane bounds the room, else None (equipment).

    cloud : (n, 3); inlier : (n,) bool, the plane's points; weight : (n,) points each row stands for
    (voxel counts: an isolated stray return then weighs one point, not one voxel)
    """
    n, d = plane[:3] / np.linalg.norm(plane[:3]), plane[3] / np.linalg.norm(plane[:3])
    tilt = np.degrees(np.arccos(min(1.0, abs(n[2]))))
    rest = cloud[~inlier]
    w = np.ones(len(cloud)) if weight is None else weight.astype(np.float64)
    if len(rest) == 0:
        return None
    side = rest @ n + d
    above = float(np.average(side > 0, weights=w[~inlier]))
    one_side = max(above, 1 - above)
    if one_side < config.bound_fraction:
        return None
    if tilt <= config.plane_angle:
        up = (above if n[2] > 0 else 1 - above) >= config.bound_fraction
        return "floor" if up else "ceiling"
    if tilt >= 90 - config.plane_angle:
        pts = cloud[inlier][:, :2]
        horiz = np.array([-n[1], n[0]]) / max(np.hypot(n[0], n[1]), 1e-12)
        span = np.ptp(pts @ horiz)
        return "wall" if span >= config.min_wall_span else None
    return None


def _dropped(points: np.ndarray, count: int, config: Config) -> dict:
    """What segmentation says of a cluster it did not keep: its size, where it is, and why."""
    size = float(np.ptp(points, axis=0).max()) if len(points) else 0.0
    why = f"{count} points, fewer than min_object_points ({config.min_object_points})"
    if config.min_object_size:
        why += (f", and {size:.2f} m across, under min_object_size ({config.min_object_size} m)" if size < config.min_object_size
                else f"; {size:.2f} m across, but fewer than a tenth of min_object_points")  # fmt: skip
    lo, hi = points.min(0), points.max(0)
    return {"points": count, "size_m": round(size, 3), "centre": [round(float(v), 3) for v in (lo + hi) / 2],
            "reason": why}  # fmt: skip


def _room_planes(structure: list, grid: np.ndarray, pts: np.ndarray, inverse: np.ndarray) -> list[np.ndarray]:
    """Each structure plane refitted by least squares to all its points, its normal towards the room
    (the side most of the scene's voxels are on)."""
    from dtpipe.stages import _planes

    out = []
    for _, near, plane in structure:
        side = grid @ plane[:3] + plane[3]
        inward = plane[:3] if (side > 0).mean() >= 0.5 else -plane[:3]
        out.append(_planes.fit(pts[np.flatnonzero(near[inverse])], inward))
    return out


def _extent(k: int, planes: list, structure: list, inliers: np.ndarray, grid: np.ndarray, first: np.ndarray,
            cloud: PointCloud, config: Config) -> dict:  # fmt: skip
    """`_planes.extent` of structure plane k: bounded by the others, holes seen through kept open."""
    from dtpipe.stages import _planes

    plane = planes[k]
    out = (grid @ plane[:3] + plane[3]) < -2 * config.plane_distance
    index = cloud.point_sensors()
    if index is not None:
        origins = (cloud.sensors[:, :3, 3] @ cloud.pose[:3, :3].T) + cloud.pose[:3, 3]
        beyond, sensors = grid[out], origins[index[first[out]]]
    else:  # no scanner positions: every enclosed hole is filled
        beyond, sensors = np.zeros((0, 3)), np.zeros((0, 3))
    others = [q for j, q in enumerate(planes) if j != k]
    touching = (
        grid[np.any([near for j, (_, near, _) in enumerate(structure) if j != k], axis=0)] if others else None
    )
    ext = _planes.extent(inliers, plane, others, beyond, sensors, config.structure_cell, touching)
    log.info("%s: observed %.1f m2, filled to %.1f m2 (%d opening(s) seen through kept)", structure[k][0],
             ext["observed_m2"], ext["filled_m2"], ext["openings"])  # fmt: skip
    return ext


def _join_near(clusters: list[np.ndarray], pts: np.ndarray, gap: float) -> list[np.ndarray]:
    """Union clusters (index arrays into `pts`) that come within `gap` of each other in plan view
    (x, y; single linkage), so parts stacked above one another always join."""
    members = np.concatenate(clusters)
    of = np.concatenate([np.full(len(c), k) for k, c in enumerate(clusters)])
    plan = np.c_[pts[members, :2], np.zeros(len(members))]
    linked = np.asarray(_o3d.cloud(plan).cluster_dbscan(gap, 1))  # min_points 1: pure connectivity
    return _grouped(clusters, [int(linked[of == k][0]) for k in range(len(clusters))])


def _grouped(clusters: list[np.ndarray], labels: list[int]) -> list[np.ndarray]:
    """The clusters (index arrays) of each label (one per cluster) joined, in the order labels first appear."""
    groups: dict[int, list[int]] = {}
    for k, label in enumerate(labels):
        groups.setdefault(label, []).append(k)
    return [np.sort(np.concatenate([clusters[k] for k in ks])) for ks in groups.values()]


def _join_round(clusters: list[np.ndarray], pts: np.ndarray, reach: float) -> list[np.ndarray]:
    """Union clusters (index arrays into `pts`, (n, 3)) with a round one when `ROUND_FIT` of their
    points lie within `reach` of its circle in plan and their height ranges overlap by
    `ROUND_HEIGHT` of the shorter's. A cluster is round where `ROUND_FIT` of its points lie within
    `reach` of their least-squares circle (`ROUND_RADIUS`), over `ROUND_ARC` degrees of it."""
    from dtpipe.stages._priors import circle, longest_arc

    def off(k: int, centre: np.ndarray, r: float) -> np.ndarray:
        return np.abs(np.linalg.norm(pts[clusters[k], :2] - centre, axis=1) - r)

    round_ = {}
    for k, c in enumerate(clusters):
        if len(c) < 8:
            continue
        centre, r = circle(pts[c, :2])
        span, _ = longest_arc(np.arctan2(*(pts[c, :2] - centre).T[::-1]))
        on = (off(k, centre, r) <= reach).mean()
        if ROUND_RADIUS[0] <= r <= ROUND_RADIUS[1] and span >= ROUND_ARC and on >= ROUND_FIT:
            round_[k] = (centre, r)
    parent = list(range(len(clusters)))

    def root(k: int) -> int:
        while parent[k] != k:
            k = parent[k]
        return k

    z = [(float(pts[c, 2].min()), float(pts[c, 2].max())) for c in clusters]
    for k, (centre, r) in round_.items():
        for j in range(len(clusters)):
            shared = min(z[k][1], z[j][1]) - max(z[k][0], z[j][0])
            shorter = min(z[k][1] - z[k][0], z[j][1] - z[j][0])
            if j != k and root(j) != root(k) and shared >= ROUND_HEIGHT * shorter \
                    and (off(j, centre, r) <= reach).mean() >= ROUND_FIT:  # fmt: skip
                parent[root(j)] = root(k)
    return _grouped(clusters, [root(k) for k in range(len(clusters))])


PER_POINT = 130  # bytes a point costs while segment runs (measured: 124 on 3M points)


def memory(inputs: tuple[PointCloud], config: Config) -> tuple[int, str, str]:
    """Bytes at the peak: the per-point voxel and owner indices and the segments' copies."""
    n = len(inputs[0])
    return (
        n * PER_POINT,
        f"{n:,} points",
        "thin the cloud first (ingest.voxel, downsample.ratio) or raise the budget",
    )


def run(inputs: tuple[PointCloud], config: Config) -> Collection[PointCloud]:
    (cloud,) = inputs
    o3d = _o3d.o3d()
    if len(cloud) < config.cluster_min_points:
        raise BadInput(
            cloud.name, f"{len(cloud)} points, too few to segment", fix="check the upstream filters"
        )
    o3d.utility.random.seed(config.seed)
    pts = cloud.world_points()
    first, inverse = voxel_index(pts, config.voxel)
    grid = pts[first]  # one real point per voxel: the working cloud
    weight = np.bincount(inverse, minlength=len(first))  # points per voxel
    structure, remaining = _structure(grid, weight, config)
    progress.report(0.5, "clustering")
    big, dropped = _voxel_clusters(grid, weight, remaining, config)
    kept, small = _objects(pts, _point_clusters(big, first, inverse), config)
    dropped += small
    # the scene's intensity range, so that every object's mesh shows intensity on one grey scale
    shared = {} if cloud.intensity is None or not len(cloud) else {
        "intensity_range": [round(float(x), 6) for x in np.percentile(cloud.intensity, [1, 99])]}  # fmt: skip
    items = _object_items(cloud, pts, kept, shared, config)
    in_structure = 0
    planes = _room_planes(structure, grid, pts, inverse)
    for k, (name, near, _) in enumerate(structure):
        members = np.flatnonzero(near[inverse])
        in_structure += len(members)
        if config.keep_structure:
            role = name.split("_")[0]
            meta = {"kind": "structure", "role": role, "class": role, "plane": planes[k].tolist(), **shared}
            if config.fill_structure:
                meta["extent"] = _extent(k, planes, structure, pts[members], grid, first, cloud, config)
            items.append(cloud.select(members).replace(name=name, meta=meta))
    noise = len(pts) - in_structure - sum(len(c) for c in kept) - sum(d["points"] for d in dropped)
    dropped.sort(key=lambda d: -d["points"])
    _log_summary(cloud.name, structure, kept, dropped, noise, config)
    meta = {"dropped": dropped[:MAX_LISTED], "dropped_clusters": len(dropped), "noise_points": int(noise)}
    return Collection.of(items, PointCloud, meta)


def _structure(grid: np.ndarray, weight: np.ndarray, config: Config) -> tuple[list, np.ndarray]:
    """The floor, ceiling and walls, biggest plane first, while the biggest plane left is structure.

    grid : (v, 3) one point per voxel; weight : (v,) points per voxel
    Returns [(name, (v,) bool inliers, (4,) plane)], and (v,) bool the voxels left for equipment.
    """
    remaining = np.ones(len(grid), bool)
    structure: list[tuple[str, np.ndarray, np.ndarray]] = []
    counts = {"floor": 0, "ceiling": 0, "wall": 0}
    for _ in range(config.max_planes):
        idx = np.flatnonzero(remaining)
        if weight[idx].sum() < config.min_plane_points or len(idx) < 3:
            break
        plane, _ = _o3d.cloud(grid[idx]).segment_plane(config.plane_distance, 3, config.plane_iterations)
        plane = np.asarray(plane) / np.linalg.norm(np.asarray(plane)[:3])
        near = remaining & (np.abs(grid @ plane[:3] + plane[3]) <= config.plane_distance)
        if weight[near].sum() < config.min_plane_points:
            break
        role = _structure_role(grid, near, plane, config, weight)  # judged against the whole scene
        if role is None:  # the biggest plane left is part of the equipment: stop looking
            break
        counts[role] += 1
        name = (
            f"wall_{counts['wall']}"
            if role == "wall"
            else (role if counts[role] == 1 else f"{role}_{counts[role]}")
        )
        structure.append((name, near, plane))
        remaining &= ~near
        progress.report(0.5 * len(structure) / max(config.max_planes, 1), f"plane {name}")
    return structure, remaining


def _voxel_clusters(
    grid: np.ndarray, weight: np.ndarray, remaining: np.ndarray, config: Config
) -> tuple[list[np.ndarray], list[dict]]:
    """DBSCAN clusters of the voxels left, near ones joined (`merge_gap`); those too small to be an
    object even joined with others take no part in joining and are listed as dropped."""
    idx = np.flatnonzero(remaining)
    labels = (
        np.asarray(_o3d.cloud(grid[idx]).cluster_dbscan(config.cluster_eps, config.cluster_min_points))
        if len(idx)
        else np.zeros(0, int)
    )
    voxel_clusters = [idx[labels == k] for k in range(labels.max() + 1)] if len(labels) else []
    floor_points = _least(config) if config.min_object_size else config.min_object_points / 4
    big = [c for c in voxel_clusters if weight[c].sum() >= floor_points]
    dropped = [
        _dropped(grid[c], int(weight[c].sum()), config)
        for c in voxel_clusters
        if weight[c].sum() < floor_points
    ]
    if config.merge_gap is not None and len(big) > 1:
        big = _join_near(big, grid, config.merge_gap)
    if config.join_round and len(big) > 1:
        big = _join_round(big, grid, max(1.5 * config.voxel, 0.03))
    return big, dropped


def _least(config: Config) -> float:
    """The points a cluster needs however far it spans (with `min_object_size`)."""
    return config.min_object_points / 10


def _point_clusters(big: list[np.ndarray], first: np.ndarray, inverse: np.ndarray) -> list[np.ndarray]:
    """Back from voxels to every point: a point belongs where its voxel does."""
    owner = np.full(len(first), -1)
    for k, members in enumerate(big):
        owner[members] = k
    point_owner = owner[inverse]
    # A stable sort of small integers is a radix sort in numpy: linear in the number of points.
    order = np.argsort(point_owner.astype(np.int16 if len(big) < 2**15 - 1 else np.int64), kind="stable")
    edges = np.searchsorted(point_owner[order], np.arange(len(big) + 1))
    return [order[edges[k] : edges[k + 1]] for k in range(len(big))]


def _objects(
    pts: np.ndarray, clusters: list[np.ndarray], config: Config
) -> tuple[list[np.ndarray], list[dict]]:
    """The clusters big enough to be objects, largest first, and the others as dropped."""

    def keeps(c: np.ndarray) -> bool:
        if len(c) >= config.min_object_points:
            return True
        return bool(config.min_object_size and len(c) >= _least(config)
                    and np.ptp(pts[c], axis=0).max() >= config.min_object_size)  # fmt: skip

    kept = sorted((c for c in clusters if keeps(c)), key=lambda c: (-len(c), c[0]))
    return kept, [_dropped(pts[c], len(c), config) for c in clusters if not keeps(c)]


def _object_items(
    cloud: PointCloud, pts: np.ndarray, kept: list[np.ndarray], shared: dict, config: Config
) -> list[PointCloud]:
    """One cloud per object, object_01 the largest, with its upright box and, with a classifier, its class."""
    model = Classifier.load(config.classifier) if config.classifier is not None and kept else None
    items = []
    for i, members in enumerate(kept, 1):
        box = upright_box(pts[members], config.box_trim)
        meta = {"kind": "object", "bbox": box, **shared}
        if model is not None:
            label, score, _ = model.predict(pts[members])
            meta |= {"class": label, "class_score": round(score, 3)}
        items.append(cloud.select(members).replace(name=f"object_{i:02d}", meta=meta))
    return items


def _log_summary(
    name: str, structure: list, kept: list, dropped: list[dict], noise: int, config: Config
) -> None:
    log.info(
        "%s: %d structure plane(s) (%s), %d object(s); %d cluster(s) dropped (%d points), %d points of noise",
        name, len(structure), ", ".join(n for n, _, _ in structure) or "none", len(kept), len(dropped),
        sum(d["points"] for d in dropped), noise,
    )  # fmt: skip
    for d in dropped[:MAX_LISTED]:
        if d["points"] >= 2 * config.cluster_min_points:
            log.info("%s: dropped a cluster of %d points, %.2f m across, at %s: %s", name, d["points"],
                     d["size_m"], ", ".join(f"{v:.2f}" for v in d["centre"]), d["reason"])  # fmt: skip
    if not kept:
        log.warning("%s: no equipment found; check cluster_eps (%.3f m) against the point spacing", name,
                    config.cluster_eps)  # fmt: skip
