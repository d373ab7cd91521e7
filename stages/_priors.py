"""Shape priors the `complete` stage weighs against FMPNet: surfaces a partial scan implies.

Each prior takes an object's observed points (n, 3) (world frame, Z up) and the point spacing,
and returns points (m, 3) on the surface it infers, about `spacing` apart, covering the whole
object (seen sides too: the stage keeps only what fills a gap no scanner saw), with their unit
normals (m, 3), or None where the prior does not know them:

- `box`: the upright box of the points (minimum-area footprint rectangle, floor to top), its four
  sides and its top; suits cabinets, machine tools, control consoles;
- `cylinder`: the vertical cylinder of the points (least-squares circle of the footprint, floor to
  top), its side and its top; suits tanks, drums, silos (nothing when the circle is wider than the
  footprint: the points lie on no arc);
- `mirror`: the points reflected across the footprint's two vertical mid-planes and turned half
  a turn about its vertical axis; suits symmetric equipment seen from one side.
"""

from __future__ import annotations

import numpy as np

MAX_POINTS = 400_000  # per face: a coarser grid beyond it


def _grid(extent_u: float, extent_v: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) of a grid `spacing` apart over [0, extent_u] x [0, extent_v] (coarser if it would pass MAX_POINTS)."""
    spacing = max(spacing, np.sqrt(extent_u * extent_v / MAX_POINTS))
    nu = max(2, int(np.ceil(extent_u / spacing)) + 1)
    nv = max(2, int(np.ceil(extent_v / spacing)) + 1)
    u, v = np.meshgrid(np.linspace(0, extent_u, nu), np.linspace(0, extent_v, nv), indexing="ij")
    return u.ravel(), v.ravel()


def footprint(points: np.ndarray, spare: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The upright box of points (n, 3): centre xy (2,), rotation (2, 2) box -> world, half
    extents (2,), bottom z and top z. Its sides and top leave out the `spare` outermost points on
    each side (stray returns trailing behind an edge), however sparse the far side's points are."""
    from dtpipe.stages.segment import upright_box

    b = upright_box(points)
    yaw = np.radians(b["yaw_deg"])
    r = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = points[:, :2].astype(np.float64) @ r
    k = min(spare, (len(points) - 1) // 2)
    part = np.sort(local, axis=0)
    lo, hi = part[k], part[len(points) - 1 - k]
    z = np.sort(points[:, 2].astype(np.float64))
    return r @ ((lo + hi) / 2), r, (hi - lo) / 2, float(z[0]), float(z[len(z) - 1 - k])


def box(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the sides and top of the upright box of `points`."""
    c, r, h, z0, z1 = footprint(points)
    out, normals = [], []
    corners = np.array([[-h[0], -h[1]], [h[0], -h[1]], [h[0], h[1]], [-h[0], h[1]]])
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        length = float(np.linalg.norm(b - a))
        s, z = _grid(length, z1 - z0, spacing)
        xy = a + (b - a) * (s / max(length, 1e-9))[:, None]
        out.append(np.c_[xy, z0 + z])
        edge = (b - a) / max(length, 1e-9)
        normals.append(
            np.broadcast_to([edge[1], -edge[0], 0.0], (len(s), 3))
        )  # outward: corners run anticlockwise
    s, t = _grid(2 * h[0], 2 * h[1], spacing)
    out.append(np.c_[s - h[0], t - h[1], np.full(len(s), z1)])
    normals.append(np.broadcast_to([0.0, 0.0, 1.0], (len(s), 3)))
    local, n = np.concatenate(out), np.concatenate(normals)
    return np.c_[local[:, :2] @ r.T + c, local[:, 2]], np.c_[n[:, :2] @ r.T, n[:, 2]]


def circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle (Kasa's algebraic fit) of points (n, 2): centre (2,), radius."""
    a = np.c_[2 * xy, np.ones(len(xy))]
    b = (xy**2).sum(1)
    (cx, cy, k), *_ = np.linalg.lstsq(a, b, rcond=None)
    return np.array([cx, cy]), float(np.sqrt(max(k + cx**2 + cy**2, 0.0)))


def cylinder(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the side and top of the vertical cylinder of `points`."""
    xy = points[:, :2].astype(np.float64)
    c, radius = circle(xy)
    z0, z1 = float(points[:, 2].min()), float(points[:, 2].max())
    reach = float(
        np.linalg.norm(np.ptp(xy, axis=0))
    )  # a circle wider than the points' footprint explains nothing
    if not np.isfinite(radius) or radius <= 0 or radius > reach or np.linalg.norm(c - xy.mean(0)) > reach:
        return np.zeros((0, 3)), np.zeros((0, 3))
    arc, z = _grid(2 * np.pi * radius, z1 - z0, spacing)
    ang = arc / radius
    radial = np.c_[np.cos(ang), np.sin(ang)]
    side = np.c_[c + radius * radial, z0 + z]
    s, t = _grid(2 * radius, 2 * radius, spacing)
    disc = np.c_[s - radius, t - radius]
    disc = disc[np.linalg.norm(disc, axis=1) <= radius]
    points = np.concatenate([side, np.c_[c + disc, np.full(len(disc), z1)]])
    normals = np.concatenate(
        [np.c_[radial, np.zeros(len(radial))], np.broadcast_to([0.0, 0, 1], (len(disc), 3))]
    )
    return points, normals


def mirror(points: np.ndarray, spacing: float) -> tuple[np.ndarray, None]:
    """`points` reflected across both vertical mid-planes of their footprint box and turned half a
    turn about its vertical axis (three copies)."""
    c, r, _, _, _ = footprint(points)
    local = (points[:, :2] - c) @ r  # box frame
    out = []
    for flip in ((-1, 1), (1, -1), (-1, -1)):
        xy = (local * np.array(flip)) @ r.T + c
        out.append(np.c_[xy, points[:, 2]])
    return np.concatenate(out), None


PRIORS = {"box": box, "cylinder": cylinder, "mirror": mirror}
