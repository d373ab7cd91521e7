"""Floors, walls and ceilings to their full extent: the region a structure plane covers, and its flat mesh.

`segment` finds each structure plane's extent (`extent`) and keeps it in the plane's meta; `mesh`
turns it into a flat mesh (`plane_mesh`) where Poisson would only close over a scan's holes.

The extent is the plane's inlier points rasterised on a square `cell` grid in the plane's own
frame, filled to their convex hull (the scanners' blind spots under their tripods, the shadows that
equipment casts, the far stretches a scan returned too sparsely to keep) except:

- what lies beyond a neighbouring structure plane: the floor stops at the walls, a wall at the
  floor, the ceiling and the walls beside it (observed surface beyond one, such as floor seen
  through a wide door, is kept);
- holes the scanners saw through: a station's ray crossed the plane there and returned from
  beyond it (a door, a window), by at least `min_through` rays or `through_share` of the hole.

Structure planes bound the room (`segment` keeps a plane only when nearly every point lies on one
side of it), so a room's floor and walls are convex and their hulls are too; where no neighbouring
plane bounds a hull, it ends where the observed points end. The mesh is
the filled cells as a grid of triangles facing the room, its vertices beyond a neighbouring plane
moved onto it, so floor and walls meet along their true junction.
"""

from __future__ import annotations

import numpy as np

from dtpipe.stages import _o3d


def fit(points: np.ndarray, inward: np.ndarray) -> np.ndarray:
    """Least-squares plane (4,) ``n . x + d = 0`` of points (n, 3), unit n on the side of `inward` (3,)."""
    c = points.mean(0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2]
    if n @ inward < 0:
        n = -n
    return np.array([*n, -n @ c])


def frame(plane: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Origin (3,) on the plane and in-plane unit axes u, v (3,): a wall's u is horizontal and its v
    points up; a floor's u follows x."""
    n = plane[:3]
    o = origin - (n @ origin + plane[3]) * n
    ref = np.array([1.0, 0, 0]) if abs(n[2]) > 0.7 else np.array([0, 0, 1.0])
    if abs(n[2]) > 0.7:
        u = ref - (ref @ n) * n
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
    else:
        v = ref - (ref @ n) * n
        v /= np.linalg.norm(v)
        u = np.cross(v, n)
    return o, u, v


def components(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """4-connected components of a 2-D bool raster -> labels (same shape, -1 off the mask), count."""
    labels = np.full(mask.shape, -1)
    ij = np.argwhere(mask)
    if not len(ij):
        return labels, 0
    pts = np.c_[ij.astype(np.float64), np.zeros(len(ij))]
    lab = np.asarray(_o3d.cloud(pts).cluster_dbscan(1.01, 1))  # neighbours at distance 1: 4-connected
    labels[ij[:, 0], ij[:, 1]] = lab
    return labels, int(lab.max()) + 1


def convex_hull(p: np.ndarray) -> np.ndarray:
    """Convex hull (h, 2), counter-clockwise, of points (n, 2) (Andrew's monotone chain)."""
    p = np.unique(p, axis=0)
    if len(p) < 3:
        return p

    def half(points: np.ndarray) -> list:
        out: list = []
        for x, y in points.tolist():
            while len(out) >= 2:
                (ax, ay), (bx, by) = out[-2], out[-1]
                if (bx - ax) * (y - ay) - (by - ay) * (x - ax) > 0:
                    break
                out.pop()
            out.append((x, y))
        return out[:-1]

    return np.array(half(p) + half(p[::-1]))


def in_hull(q: np.ndarray, hull: np.ndarray) -> np.ndarray:
    """(n,) bool: points q (n, 2) inside or on the counter-clockwise convex polygon `hull` (h, 2)."""
    if len(hull) < 3:
        return np.zeros(len(q), bool)
    a, b = hull, np.roll(hull, -1, axis=0)
    cross = (b[:, 0] - a[:, 0]) * (q[:, None, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (q[:, None, 0] - a[:, 0])
    return np.all(cross >= -1e-9, axis=1)


def erode(mask: np.ndarray) -> np.ndarray:
    """A 2-D bool raster shrunk by one cell (4-connected), what lies beyond its edge outside."""
    return ~dilate(np.pad(~mask, 1, constant_values=True))[1:-1, 1:-1]


def dilate(mask: np.ndarray) -> np.ndarray:
    """A 2-D bool raster grown by one cell (4-connected)."""
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _beyond(o, u, v, lo: np.ndarray, cell: float, shape: tuple, neighbours: list) -> np.ndarray:
    """(shape) bool: raster cells whose centre lies beyond (outside the room of) some neighbour plane."""
    ci, cj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    centres = o + ((lo[0] + (ci + 0.5) * cell)[..., None] * u) + ((lo[1] + (cj + 0.5) * cell)[..., None] * v)
    out = np.zeros(shape, bool)
    for q in neighbours:
        out |= centres @ q[:3] + q[3] < 0
    return out


def _rle(mask: np.ndarray) -> list[int]:
    """Run lengths of a flattened bool raster, starting with a run of False (possibly 0)."""
    flat = mask.ravel().astype(np.int8)
    edges = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.r_[0, edges, len(flat)]
    runs = np.diff(bounds).tolist()
    return ([0] + runs) if flat[0] else runs


def _unrle(runs: list[int], shape: tuple[int, int]) -> np.ndarray:
    values = np.arange(len(runs)) % 2 == 1
    return np.repeat(values, runs).reshape(shape)


def extent(
    inliers: np.ndarray,
    plane: np.ndarray,
    neighbours: list[np.ndarray],
    beyond: np.ndarray,
    beyond_sensors: np.ndarray,
    cell: float,
    touching: np.ndarray | None = None,
    reach: float = 0.3,
    min_through: int = 3,
    through_share: float = 0.05,
) -> dict:
    """The filled extent of one structure plane, as JSON for the item's meta.

    inliers : (n, 3) the plane's points; plane : (4,) with its normal towards the room;
    neighbours : the other structure planes (4,) each, normals towards the room;
    beyond : (m, 3) points farther than the plane's inlier distance on its outer side, and
    beyond_sensors : (m, 3) the position of the scanner that returned each;
    touching : (k, 3) the neighbouring planes' points: those within `reach` of this plane extend
    its hull to where they stand on it (a floor reaches the foot of a wall it was not seen up to).
    Returns {"plane", "origin", "u", "v", "cell", "lo", "shape", "runs", "neighbours", "filled_m2",
    "observed_m2", "openings"}: the raster's lower corner `lo` (2,) in (u, v), its shape and its
    filled cells as run lengths (row-major over u then v).
    """
    o, u, v = frame(plane, inliers.mean(0))
    ab = np.c_[(inliers - o) @ u, (inliers - o) @ v]
    feet = np.zeros((0, 2))
    if touching is not None and len(touching):
        near = touching[np.abs(touching @ plane[:3] + plane[3]) < reach]
        feet = np.c_[(near - o) @ u, (near - o) @ v]
    both = np.concatenate([ab, feet])
    lo = both.min(0) - 2 * cell
    shape = tuple(int(x) for x in np.ceil((both.max(0) + 2 * cell - lo) / cell))
    ij = np.floor((ab - lo) / cell).astype(np.int64)
    occupied = np.zeros(shape, bool)
    occupied[ij[:, 0], ij[:, 1]] = True

    out_of_room = _beyond(o, u, v, lo, cell, shape, neighbours)

    through = np.zeros(shape, np.int64)
    if len(beyond):
        ds = beyond_sensors @ plane[:3] + plane[3]  # > 0: the scanner stands on the room's side
        dx = beyond @ plane[:3] + plane[3]  # < 0: the return came from beyond the plane
        ok = (ds > 0) & (dx < 0)
        t = ds[ok] / (ds[ok] - dx[ok])
        x = beyond_sensors[ok] + t[:, None] * (beyond[ok] - beyond_sensors[ok])
        k = np.floor((np.c_[(x - o) @ u, (x - o) @ v] - lo) / cell).astype(np.int64)
        inside = np.all((k >= 0) & (k < shape), axis=1)
        np.add.at(through, (k[inside, 0], k[inside, 1]), 1)

    cells = np.unique(np.concatenate([ij, np.floor((feet - lo) / cell).astype(np.int64)]), axis=0)
    hull = convex_hull(cells.astype(np.float64) + 0.5)
    inside = in_hull(np.indices(shape).reshape(2, -1).T + 0.5, hull).reshape(shape)  # cell centres
    gaps = inside & ~occupied & ~out_of_room
    labels, count = components(gaps)
    filled = occupied.copy()  # observed surface stays, beyond a neighbour too (floor through a wide door)
    openings = 0
    for k in range(count):
        hole = labels == k
        if through[hole].sum() >= max(min_through, through_share * hole.sum()):
            openings += 1  # the scanners saw through it
            continue
        filled |= hole
    return {
        "plane": plane.tolist(), "origin": o.tolist(), "u": u.tolist(), "v": v.tolist(), "cell": cell,
        "lo": lo.tolist(), "shape": list(shape), "runs": _rle(filled), "neighbours": [q.tolist() for q in neighbours],
        "filled_m2": float(filled.sum() * cell**2), "observed_m2": float(occupied.sum() * cell**2),
        "openings": openings,
    }  # fmt: skip


def plane_mesh(ext: dict) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (v, 3) float64 and faces (f, 3) int64 of an `extent`: its filled cells as two
    triangles each, facing the room (the plane's normal), with the cells along a neighbouring plane
    reaching it."""
    shape = tuple(ext["shape"])
    filled = _unrle(ext["runs"], shape)
    o, u, v = (np.asarray(ext[k], np.float64) for k in ("origin", "u", "v"))
    n = np.asarray(ext["plane"][:3])
    cell, lo = float(ext["cell"]), np.asarray(ext["lo"], np.float64)
    neighbours = [np.asarray(q, np.float64) for q in ext["neighbours"]]
    out_of_room = _beyond(o, u, v, lo, cell, shape, neighbours)
    cells = filled | (dilate(filled) & out_of_room)  # one more cell across each junction, pulled back below
    ii, jj = np.nonzero(cells)
    if not len(ii):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    cols = shape[1] + 1
    corners = np.stack(
        [ii * cols + jj, (ii + 1) * cols + jj, (ii + 1) * cols + jj + 1, ii * cols + jj + 1], 1
    )
    quads = corners if np.cross(u, v) @ n > 0 else corners[:, ::-1]
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    used, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    gi, gj = np.divmod(used, cols)
    verts = o + (lo[0] + gi * cell)[:, None] * u + (lo[1] + gj * cell)[:, None] * v
    for q in neighbours:  # move what lies just beyond a neighbour onto it, within this plane
        w = q[:3] - (q[:3] @ n) * n
        if np.linalg.norm(w) < 1e-6:
            continue  # parallel planes never meet
        w /= np.linalg.norm(w)
        dist = verts @ q[:3] + q[3]
        out = (dist < 0) & (dist > -1.5 * cell)
        verts[out] -= (dist[out] / (q[:3] @ w))[:, None] * w
    tri = verts[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return verts, faces[area2 > 1e-12]
