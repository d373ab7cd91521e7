"""Bring every scan into one world frame and merge them: given poses, TLS global registration, ICP or kiss-icp.

`method` picks how the poses (scan frame -> world) are found:

- `none`: the poses the scans carry (recorded in the files, such as a PCD VIEWPOINT or an E57 scan
  pose, or identity), each replaced by `poses[name]` where the pipeline gives one.
- `icp`: start from those poses and refine each scan by point-to-plane ICP onto the scans before it
  (the first one stays put; a scan that fits them too little waits until the others are placed: it
  may overlap a later one more), then, with `refine`, once more onto all the others.
- `tls`, for static multi-station scans with no usable poses: every pair of scans is registered
  globally, on grids built from the returns that have company (another return within the
  `fine_voxel` cube, where the scan is that dense): lone strays, which a scan thinned while read
  keeps while its surfaces thin, would mislead every step below. Candidate alignments come from FPFH features on the `voxel` grid matched both ways
  (mutual filter) and a seeded RANSAC with edge-length and distance checks, and, for `levelled`
  scans, from a search over every yaw of the top views of their vertical structure (walls, machine
  sides). Each candidate is refined by point-to-plane ICP on the coarse grid and scored by its
  fitness less its free-space conflict: the share of points that land where the other scanner saw
  through empty space, which is what rules out the mirror images of a symmetric room. The winner is
  refined on the `fine_voxel` grid. Pairs with fitness >= `min_fitness` and conflict <=
  `max_conflict` (and not far above the site's lowest conflict) become pose-graph edges, unless the
  loops of three pairs they close disagree: the best edges form a spanning tree that gives the
  starting poses, the others are uncertain loop closures, and open3d's global optimisation
  (Levenberg-Marquardt, line process pruning) settles them; `refine` ends with one ICP per scan onto
  all the others.
- `kiss-icp`, for sequential frames of a moving LiDAR: KISS-ICP registers the frames in order
  (deskewing off, `kiss_voxel_size` map voxels); each frame is then checked against the previous one.
- `auto`: the given poses when every scan has one (file or pipeline; refined by `icp` when `refine`
  is on, else used as they are), `kiss-icp` for the frames of a recording (scans with a time stamp)
  or more than `sequence_above` scans, `tls` otherwise.

The world frame is the first scan's frame, at that scan's given pose (identity when it has none).
Fitness is the share of a scan's `fine_voxel` points with a neighbour within `max_correspondence`
in the other scan(s); RMSE is over those neighbours. A scan that cannot be registered fails the
stage with a message naming it, or with `on_failure: drop` is left out with a warning.

Each point remembers which scan (and so which scanner position) it came from, which meshing uses to
orient normals. The merged cloud's `sensors` carry each station's pose (recorded as
FrameTransforms) and `meta["registration"]` the report: method, poses, per-pair fitness, RMSE and
conflict, refinements and dropped scans. RANSAC draws from `seed`, and neighbour searches and sums
run in a fixed order, so the same inputs give the same output bit for bit.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, Field

from dtpipe import progress
from dtpipe.artifacts import Collection, PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig
from dtpipe.stages import _o3d
from dtpipe.stages.registration.geometry import pose_matrix
from dtpipe.stages.registration.methods import icp, kiss, tls
from dtpipe.stages.registration.scans import Scan
from dtpipe.stages.registration.shared import Registration

VERSION = 6
TAKES = (In(Collection[PointCloud], "scans"),)
GIVES = PointCloud

log = logging.getLogger(__name__)

KNOWN = ("file", "pipeline")  # pose sources that `auto` trusts


def _pose_numbers(v: list[float]) -> list[float]:
    if len(v) not in (4, 16):
        raise ValueError(
            f"expected 16 numbers (a row-major 4x4 matrix) or 4 ([x, y, z, yaw_deg]), got {len(v)}"
        )
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"expected finite numbers, got {v}")
    if len(v) == 16:
        T = np.asarray(v).reshape(4, 4)
        R = T[:3, :3]
        if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-5):
            raise ValueError("expected a rigid transform: a rotation (orthonormal rows) and last row 0 0 0 1")
        if np.linalg.det(R) < 0:
            raise ValueError("expected a rotation, got a reflection (determinant -1)")
    return v


PoseNumbers = Annotated[list[float], AfterValidator(_pose_numbers)]


class Config(StageConfig):
    method: Literal["auto", "tls", "kiss-icp", "icp", "none"] = Field(
        "auto",
        description="auto: given poses, else kiss-icp for a recording's frames or above sequence_above scans, else tls; tls: global registration and a pose graph; kiss-icp: sequential LiDAR frames; icp: refine the given poses; none: use them as they are.",
    )
    poses: dict[str, PoseNumbers] = Field(
        default_factory=dict,
        description="Poses (scan -> world) by scan name, replacing the scans' own: 16 numbers (row-major 4x4) or [x, y, z, yaw_deg].",
    )
    voxel: float = Field(
        0.2,
        gt=0,
        description="Coarse grid for features, candidates and coarse ICP, metres (normals 2x, FPFH 5x).",
    )
    fine_voxel: float = Field(0.05, gt=0, description="Fine grid for the final ICP and fitness, metres.")
    max_correspondence: float | None = Field(
        None, gt=0, description="Neighbour distance of fine ICP and fitness, metres (default 2x fine_voxel)."
    )
    ransac_iterations: int = Field(
        100_000, ge=1, description="tls: at most this many RANSAC hypotheses per pair."
    )
    ransac_confidence: float = Field(
        0.999, gt=0, lt=1, description="tls: stop RANSAC once a better hypothesis is this unlikely to exist."
    )
    levelled: bool = Field(
        True,
        description="tls: the scans are levelled (Z up, as tilt-compensated scanners record them): also search every yaw.",
    )
    icp_iterations: int = Field(50, ge=1, description="At most this many ICP iterations per alignment.")
    min_fitness: float = Field(
        0.3, ge=0, le=1, description="A pair or scan below this fitness does not register."
    )
    max_conflict: float = Field(
        0.1,
        ge=0,
        le=1,
        description="tls: a pair with more of its points where the other scanner saw empty space is unused (so is one above 3x the site's lowest, if over 0.04).",
    )
    on_failure: Literal["fail", "drop"] = Field(
        "fail", description="A scan that does not register: fail the stage, or drop it with a warning."
    )
    refine: bool = Field(
        True, description="End with one ICP per scan onto all the others; auto then refines given poses too."
    )
    min_points: int = Field(
        100, ge=10, description="Fail on a scan with fewer points than this (every method but none)."
    )
    sequence_above: int = Field(
        10, ge=1, description="auto: more scans than this, without poses, are a LiDAR sequence for kiss-icp."
    )
    kiss_max_range: float = Field(
        100.0, gt=0, description="kiss-icp: ignore points farther than this, metres."
    )
    kiss_min_range: float = Field(0.0, ge=0, description="kiss-icp: ignore points nearer than this, metres.")
    kiss_voxel_size: float | None = Field(
        None,
        gt=0,
        description="kiss-icp: map voxel, metres (default 1 % of the first frame's 95th-percentile range, at most kiss_max_range / 100).",
    )
    seed: int = Field(0, ge=0, description="Seed of the RANSAC draws.")


# ---------------------------------------------------------------------------------------------------


def merge(
    scans: list[PointCloud], poses: list[np.ndarray], name: str = "merged", meta: dict | None = None
) -> PointCloud:
    """One cloud in the world frame from scans and their (4, 4) poses (scan frame -> world).

    Keeps intensity and colours only when every scan has them; `sensor_index` says which sensor saw each point.
    """
    pts, sensors, names, index = [], [], [], []
    for scan, T in zip(scans, poses, strict=True):
        p = scan.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        pts.append(p.astype(np.float32))
        base = len(sensors)
        sensors += [T @ S for S in scan.sensors]
        names += list(scan.sensor_names)
        own = scan.sensor_index if scan.sensor_index is not None else np.zeros(len(scan), np.uint16)
        index.append(
            (own.astype(np.int64) + base).astype(np.uint16)
            if len(scan.sensors)
            else np.zeros(len(scan), np.uint16)
        )

    def joined(attr: str):
        vals = [getattr(s, attr) for s in scans]
        if all(v is not None for v in vals):
            return np.concatenate(vals)
        if any(v is not None for v in vals):
            log.info("not every scan has %s; the merged cloud has none", attr)
        return None

    return PointCloud(
        points=np.concatenate(pts) if pts else np.zeros((0, 3), np.float32),
        colors=joined("colors"),
        intensity=joined("intensity"),
        sensor_index=np.concatenate(index) if sensors else None,
        sensors=np.array(sensors).reshape(-1, 4, 4),
        sensor_names=tuple(names),
        origin=scans[0].origin if scans else np.zeros(3),
        name=name,
        meta=meta or {},
    )


PER_POINT = 64  # bytes a scan point costs at the merge: its float64 move, the float32 copy, attributes


def memory(inputs: tuple[Collection[PointCloud]], config: Config) -> tuple[int, str, str]:
    """Bytes at the peak: the merged cloud and the moves that make it (registration itself works on
    `voxel` and `fine_voxel` copies, bounded by the site's size, not its points)."""
    n = sum(len(s) for s in inputs[0])
    return (
        n * PER_POINT,
        f"{n:,} points",
        "thin the scans while they are read (ingest.voxel) or raise the budget",
    )


def _resolve(config: Config, scans: list[PointCloud]) -> str:
    if config.method != "auto":
        return config.method
    if all(s.pose_source in KNOWN or s.name in config.poses for s in scans):
        return "icp" if config.refine else "none"
    if len(scans) > config.sequence_above or (len(scans) > 1 and all("time" in s.meta for s in scans)):
        return "kiss-icp"  # many scans, or frames of a recording (each with its time stamp)
    return "tls"


def _given(reg: Registration) -> dict[int, np.ndarray]:
    """The poses the scans start from (their own, or the pipeline's)."""
    return {k: s.pose for k, s in enumerate(reg.scans)}


# A method (`none` too, and every method for a single scan) -> {scan index: pose (4, 4)}, filling in
# the registration's pairs, refinement and failures.
METHODS: dict[str, Callable[[Registration], dict[int, np.ndarray]]] = {
    "none": _given,
    "tls": tls.register,
    "icp": icp.register,
    "kiss-icp": kiss.register,
}


def run(inputs: tuple[Collection[PointCloud]], config: Config) -> PointCloud:
    (collection,) = inputs
    items = list(collection)
    _check_scans(items, config)
    method = _resolve(config, items)
    if method != "none":
        _check_points(items, config)
    given = [pose_matrix(config.poses[s.name]) if s.name in config.poses else s.pose for s in items]
    reg = Registration(
        _o3d.o3d() if method != "none" else None,
        config,
        [Scan(s, T) for s, T in zip(items, given, strict=True)],
    )
    poses = METHODS["none" if len(items) == 1 else method](reg)
    _fail_or_drop(items, reg.failed, config)
    keep = sorted(poses)
    report = {
        "method": method,
        "requested": config.method,
        "poses": {items[k].name: poses[k].tolist() for k in keep},
        "pairs": reg.pairs,
        "refinement": reg.refinement,
        "dropped": [items[k].name for k in sorted(reg.failed)],
    }
    merged = merge([items[k] for k in keep], [poses[k] for k in keep], meta={"registration": report})
    progress.report(1.0, "merged")
    log.info("%s: merged %d of %d scans, %d points", method, len(keep), len(items), len(merged))
    return merged


def _check_scans(items: list[PointCloud], config: Config) -> None:
    """BadInput unless there are scans, on one local origin, and `poses` names only them."""
    if not items:
        raise BadInput("scans", "no scans to register", fix="check the pipeline's inputs")
    for s in items[1:]:
        if not np.allclose(s.origin, items[0].origin):
            raise BadInput(
                s.name,
                f"local origin {s.origin.tolist()} differs from {items[0].origin.tolist()} of {items[0].name}",
                fix="ingest all scans of a site in one ingest stage so they share one origin",
            )
    names = [s.name for s in items]
    unknown = sorted(set(config.poses) - set(names))
    if unknown:
        raise BadInput(
            "register.poses",
            f"no scan named {', '.join(map(repr, unknown))}",
            expected=f"one of {', '.join(names)}",
            fix="use the scan names that ingest logs",
        )


def _check_points(items: list[PointCloud], config: Config) -> None:
    """BadInput for the first scan with fewer than `min_points` points."""
    for s in items:
        if len(s) < config.min_points:
            raise BadInput(
                s.name,
                f"{len(s)} points, too few to register",
                expected=f">= {config.min_points}",
                fix="check the scan, or lower register.min_points",
            )


def _fail_or_drop(items: list[PointCloud], failed: dict[int, str], config: Config) -> None:
    """BadInput for the first scan that did not register, or, with on_failure drop, a warning for each."""
    for k, why in sorted(failed.items()):
        if config.on_failure == "fail":
            raise BadInput(
                items[k].name,
                f"cannot be registered: {why}",
                fix="raise overlap, lower register.min_fitness, or set register.on_failure: drop",
            )
        log.warning("%s dropped: cannot be registered: %s", items[k].name, why)
