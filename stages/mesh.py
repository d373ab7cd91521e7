"""Surface a cloud: normals, screened Poisson reconstruction, then trim what the data does not support.

A cloud that carries oriented normals (a completed object's) is meshed with them. Otherwise normals
are estimated from `normal_neighbors` neighbours within `normal_radius` and turned towards the
scanner that saw each point when the cloud knows its scanners (one tenth of a second on a million
points), otherwise made consistent over a `orient_neighbors`-nearest-neighbour graph (slow on big
clouds). Poisson (Kazhdan and Hoppe 2013) at octree `depth` (raised, with `max_depth`, for a long
cloud whose finest cells would span more than 2 point spacings) closes every surface, so two trims follow:
vertices whose Poisson density is in the lowest `density_trim` quantile go (the "bubbles" spanning
holes), then vertices farther than `max_distance` from every input point. Poisson loses parts
thinner than its cells, where the normals of both sides cancel (posts, shelves, arms, thin tops):
the points farther than `gap_fill` point spacings (or Poisson cells, if larger) from what is left
are meshed by ball pivoting (Bernardini et al. 1999) with balls of 2, 4 and 8 spacings (or
cells), and join the mesh.

A cloud of fewer than `min_points` points (what a small machine far from every scanner returns,
which `segment` keeps by its size) is meshed as its convex hull instead, with a warning.

A floor, wall or ceiling whose extent `segment` found (meta "extent", `fill_structure`) is meshed
flat instead, to that extent (`_planes.plane_mesh`): its blind spots and shadows filled, its
openings kept, meeting its neighbours along their junction.

Each vertex takes the scan's look at its nearest point (`dtpipe.meshes.scan_colors`: the colour, or
the intensity as grey on the scene's `intensity_range`) when the cloud has colour or intensity;
export writes it where `export.colors` is "scan".
"""

from __future__ import annotations

import logging

import numpy as np
from pydantic import Field

from dtpipe import meshes, progress
from dtpipe.artifacts import Mesh, PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig
from dtpipe.stages import _o3d

VERSION = 10
CELL_SPACINGS = 2.0  # max_depth: the widest finest cell, in point spacings
TAKES = (In(PointCloud, "cloud"),)
GIVES = Mesh

log = logging.getLogger(__name__)


class Config(StageConfig):
    depth: int = Field(
        9, ge=4, le=13, description="Poisson octree depth; each step up is about 4x the triangles and time."
    )
    max_depth: int | None = Field(
        None,
        ge=4,
        le=13,
        description="Raise the octree depth from depth, a step at a time up to this, while Poisson's finest cell spans more than 2 point spacings (a 9 m conveyor at depth 8: 3.9 cm cells for 1.3 cm spacing); null: depth for every cloud.",
    )
    normal_radius: float = Field(0.1, gt=0, description="Neighbourhood radius for normal estimation, metres.")
    normal_neighbors: int = Field(30, ge=3, description="At most this many neighbours for normal estimation.")
    orient_neighbors: int = Field(
        15, ge=3, description="Neighbours for consistent orientation when no scanner position is known."
    )
    density_trim: float = Field(
        0.05, ge=0, lt=1, description="Drop vertices in this lowest quantile of Poisson density."
    )
    max_distance: float | None = Field(
        None,
        gt=0,
        description="Drop vertices farther than this from the data, metres (default: 3 point spacings, at least 1.5 octree cells).",
    )
    gap_fill: float | None = Field(
        1.5,
        gt=0,
        description="Ball-pivot the points farther than this many point spacings (or Poisson cells, if larger) from the trimmed Poisson surface (thin parts); null: off.",
    )
    min_points: int = Field(
        100,
        ge=4,
        description="Mesh a cloud of fewer points than this (a small or far object's few returns) as its convex hull, not by Poisson.",
    )
    flat_structure: bool = Field(
        True,
        description="Mesh a floor, wall or ceiling whose extent segment found as a flat mesh to that extent (else by Poisson).",
    )
    threads: int = Field(
        1,
        ge=-1,
        description="Poisson threads (-1: all cores); above 1 is faster but not bit-for-bit repeatable.",
    )


def orient_to_sensors(
    points: np.ndarray, normals: np.ndarray, sensors: np.ndarray, index: np.ndarray | None
) -> np.ndarray:
    """Flip normals to face the scanner that saw each point.

    points, normals : (n, 3); sensors : (k, 4, 4) poses in the cloud's frame; index : (n,) sensor per point or None (k == 1)
    """
    origins = sensors[:, :3, 3]
    to_sensor = (origins[index] if index is not None else origins[0]) - points
    flip = np.einsum("ij,ij->i", normals, to_sensor) < 0
    out = normals.copy()
    out[flip] *= -1
    return out


def _flat(cloud: PointCloud) -> Mesh:
    """The mesh of a structure plane whose extent `segment` found: flat, to that extent."""
    from dtpipe.stages import _planes

    ext = cloud.meta["extent"]
    v, f = _planes.plane_mesh(ext)
    if not len(f):
        raise BadInput(cloud.name, "the structure plane's extent is empty", fix="set segment.fill_structure: false")
    # the mesh is in the world frame (segment worked there); bring it into the cloud's
    inv = np.linalg.inv(cloud.pose)
    v = v @ inv[:3, :3].T + inv[:3, 3]
    meta = {k: x for k, x in cloud.meta.items() if k != "extent"}
    meta["extent"] = {k: ext[k] for k in ("filled_m2", "observed_m2", "openings")}
    log.info("%s: flat mesh of %d triangles over %.1f m2 (%.1f m2 observed)", cloud.name, len(f), ext["filled_m2"],
             ext["observed_m2"])  # fmt: skip
    v, f, _ = meshes.clean(v, f)
    return Mesh(vertices=v, faces=f, vertex_normals=meshes.vertex_normals(v, f), vertex_colors=_looks(cloud, v),
                pose=cloud.pose, origin=cloud.origin, name=cloud.name, meta=meta)  # fmt: skip


def _looks(cloud: PointCloud, vertices: np.ndarray) -> np.ndarray | None:
    """(n, 3) uint8: the scan's colour (or intensity as grey) at each vertex's nearest point, or None."""
    rgb = meshes.scan_colors(cloud.colors, cloud.intensity, cloud.meta.get("intensity_range"))
    if rgb is None or not len(cloud):
        return None
    return rgb[_o3d.nearest(cloud.points, vertices)]


def _fill_gaps(mesh, pc, spacing: float, reach: float):
    """`mesh` (open3d) joined by the ball-pivoted mesh of the points of `pc` (with normals)
    farther than `reach` x `spacing` from it, and the number of triangles that added."""
    o3d = _o3d.o3d()
    pts = np.asarray(pc.points)
    if len(mesh.triangles):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        loose = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy() > reach * spacing
    else:
        loose = np.ones(len(pts), bool)
    if not loose.any():
        return mesh, 0
    radii = o3d.utility.DoubleVector([2 * spacing, 4 * spacing, 8 * spacing])
    pivot = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting
    pivoted = pivot(pc.select_by_index(np.flatnonzero(loose).tolist()), radii)
    return mesh + pivoted, len(pivoted.triangles)


HULL_SLAB = 0.01  # metres: a flat handful of points is hulled as a slab this thick


def _hull(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(v, 3) vertices and (f, 3) outward triangles of the convex hull of (n >= 4, 3) points; points
    that lie in a plane are first thickened along its normal into a HULL_SLAB-thick slab."""
    o3d = _o3d.o3d()
    centred = pts - pts.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    if s[-1] / np.sqrt(len(pts)) < HULL_SLAB / 4:  # flat: the hull would have no inside
        pts = np.vstack([pts + vt[-1] * HULL_SLAB / 2, pts - vt[-1] * HULL_SLAB / 2])
    with _o3d.native_stderr():
        hull, _ = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).compute_convex_hull()
    v, f, _ = meshes.clean(np.asarray(hull.vertices), np.asarray(hull.triangles))
    centre = v.mean(axis=0)
    outward = np.einsum("ij,ij->i", np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), v[f].mean(1) - centre)
    return v, np.where((outward < 0)[:, None], f[:, ::-1], f)


def run(inputs: tuple[PointCloud], config: Config) -> Mesh:
    (cloud,) = inputs
    o3d = _o3d.o3d()
    if cloud.meta.get("kind") == "structure" and "extent" in cloud.meta and config.flat_structure:
        return _flat(cloud)
    pts = cloud.points.astype(np.float64)
    _check_meshable(cloud, pts)
    if len(cloud) < config.min_points:
        log.warning("%s: %d points, fewer than min_points %d: meshed as its convex hull",
                    cloud.name, len(cloud), config.min_points)  # fmt: skip
        v, f = _hull(pts)
        return _mesh_of(cloud, v, f)
    pc = _o3d.cloud(pts, cloud.normals)
    how = _orient(o3d, pc, cloud, pts, config)
    spacing = float(np.median(np.asarray(pc.compute_nearest_neighbor_distance())))
    depth = _depth(float(np.ptp(pts, axis=0).max()), spacing, config)
    progress.report(0.2, f"Poisson depth {depth}")
    with _o3d.native_stderr() as said:
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=depth, n_threads=config.threads
        )
    if said[0].strip():
        log.debug("%s: PoissonRecon said: %s", cloud.name, " ".join(said[0].split())[:500])
    progress.report(0.85, "trimming")
    n_raw = len(mesh.triangles)
    cell = 1.1 * float(np.ptp(pts, axis=0).max()) / 2**depth  # Poisson's cube: scale 1.1
    limit = _trim(o3d, mesh, np.asarray(density), pc, spacing, cell, config)
    pivoted = 0
    if config.gap_fill is not None and spacing > 0:
        progress.report(0.9, "ball pivoting what Poisson left out")
        mesh, pivoted = _fill_gaps(mesh, pc, max(spacing, cell), config.gap_fill)
    v, f, _ = meshes.clean(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    if len(f) == 0:
        raise BadInput(
            cloud.name, "trimming removed the whole surface", fix="lower density_trim or raise max_distance"
        )
    log.info(
        "%s: normals oriented %s; Poisson depth %d gave %d triangles, %d after trimming (density < q%.2f, distance > %.3f m), "
        "%d of them ball-pivoted",
        cloud.name,
        how,
        depth,
        n_raw,
        len(f),
        config.density_trim,
        limit,
        pivoted,
    )
    return _mesh_of(cloud, v, f)


def _depth(extent: float, spacing: float, config: Config) -> int:
    """The octree depth for points `spacing` apart spanning `extent` (m): `depth`, raised a step
    at a time up to `max_depth` while the finest cell (Poisson's cube is 1.1 x the extent) spans
    more than `CELL_SPACINGS` spacings. A coarser cell rounds a rail's corners and merges a 2 cm
    slot between a belt and its rails; a finer one than about 2 x 2 returns on a surface follows
    a sparse scan's gaps (a rack's boards at depth 9: 1 point less of its surface within 5 cm)."""
    depth = config.depth
    while config.max_depth is not None and depth < config.max_depth and 1.1 * extent / 2**depth > CELL_SPACINGS * spacing > 0:
        depth += 1
    return depth


def _check_meshable(cloud: PointCloud, pts: np.ndarray) -> None:
    """Refuse a cloud Poisson cannot mesh: under 4 points, or all of them in one spot."""
    spread = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0
    if len(pts) < 4:
        raise BadInput(cloud.name, f"{len(cloud)} points, too few to mesh", expected=">= 4",
                       fix="check the upstream filters")  # fmt: skip
    if not spread > 1e-6:  # open3d's Poisson divides by the bounding box and dies on a point-sized one
        raise BadInput(
            cloud.name,
            f"all {len(cloud):,} points lie within {spread:.1e} m of each other, nothing to mesh",
            fix="check the upstream filters and the scan",
        )


def _orient(o3d, pc, cloud: PointCloud, pts: np.ndarray, config: Config) -> str:
    """Give `pc` (the open3d cloud of `pts`) oriented normals: the cloud's own, else estimated and
    turned towards the scanners, else by tangent-plane consistency; says which."""
    if cloud.normals is None:
        pc.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius, max_nn=config.normal_neighbors)
        )
    progress.report(0.1, "normals")
    normals = np.asarray(pc.normals)
    index = cloud.point_sensors()
    if cloud.normals is not None:
        return "as the cloud carries them"
    if index is not None:
        pc.normals = o3d.utility.Vector3dVector(orient_to_sensors(pts, normals, cloud.sensors, index))
        return "towards the scanners"
    pc.orient_normals_consistent_tangent_plane(config.orient_neighbors)
    return "by tangent-plane consistency (no scanner positions known)"


def _trim(o3d, mesh, density: np.ndarray, pc, spacing: float, cell: float, config: Config) -> float:
    """Remove from the Poisson `mesh` the vertices of lowest `density` (density_trim) and those
    farther from the points than the limit it returns (m): max_distance, or what sampling and the
    octree allow, 3 point spacings but never under 1.5 Poisson cells."""
    drop = (
        density < np.quantile(density, config.density_trim)
        if config.density_trim > 0
        else np.zeros(len(density), bool)
    )
    limit = config.max_distance if config.max_distance is not None else max(3.0 * spacing, 1.5 * cell)
    verts = o3d.geometry.PointCloud(mesh.vertices)
    far = np.asarray(verts.compute_point_cloud_distance(pc)) > limit
    mesh.remove_vertices_by_mask(drop | far)
    mesh.remove_unreferenced_vertices()
    return limit


def _mesh_of(cloud: PointCloud, v: np.ndarray, f: np.ndarray) -> Mesh:
    """The Mesh of `cloud` with vertices v (n, 3), faces f (m, 3): unit normals, the scan's colours."""
    return Mesh(
        vertices=v,
        faces=f,
        vertex_normals=meshes.vertex_normals(v, f),
        vertex_colors=_looks(cloud, v),
        pose=cloud.pose,
        origin=cloud.origin,
        name=cloud.name,
        meta=cloud.meta,
    )
