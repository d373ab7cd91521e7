"""The upright box of an object's points: the smallest box with vertical sides around them."""

from __future__ import annotations

import contextlib

import numpy as np

from dtpipe.stages import _o3d
from dtpipe.stages._planes import convex_hull


def upright_box(points: np.ndarray, trim: float = 0.0) -> dict:
    """Smallest box with vertical sides around `points` (n, 3): centre, size (length >= width, height), yaw.

    The footprint is the minimum-area rectangle of the xy convex hull (rotating calipers). With `trim`
    > 0, its sides move in to the `trim` and 1 - `trim` quantiles of the points, so a few stray edge
    returns (mixed pixels trailing behind a silhouette) do not stretch it; top and bottom stay exact.
    """
    xy = points[:, :2].astype(np.float64)
    if len(xy) > 64:  # only points on the 3D hull can be on the footprint's hull: let qhull thin them
        with contextlib.suppress(RuntimeError):
            hull3 = _o3d.cloud(points).compute_convex_hull()[0]
            xy = np.asarray(hull3.vertices)[:, :2]
    hull = convex_hull(xy)
    best = None
    edges = np.roll(hull, -1, axis=0) - hull
    for angle in (
        np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2)) if len(hull) > 2 else [0.0]
    ):
        c, s = np.cos(angle), np.sin(angle)
        r = hull @ np.array([[c, -s], [s, c]])  # hull in the frame rotated by `angle`
        lo, hi = r.min(0), r.max(0)
        area = float(np.prod(hi - lo))
        if best is None or area < best[0] - 1e-12:
            best = (area, angle, lo, hi)
    _, angle, lo, hi = best  # type: ignore[misc]
    c, s = np.cos(angle), np.sin(angle)
    z0, z1 = float(points[:, 2].min()), float(points[:, 2].max())
    if trim > 0:
        r = points[:, :2].astype(np.float64) @ np.array([[c, -s], [s, c]])
        lo, hi = np.quantile(r, trim, axis=0), np.quantile(r, 1 - trim, axis=0)
    centre_xy = np.array([[c, -s], [s, c]]) @ ((lo + hi) / 2)  # back from the rotated frame
    size = hi - lo
    yaw = np.degrees(angle)
    if size[1] > size[0]:
        size, yaw = size[::-1], yaw + 90.0
    return {
        "center": [float(centre_xy[0]), float(centre_xy[1]), (z0 + z1) / 2],
        "size": [float(size[0]), float(size[1]), z1 - z0],
        "yaw_deg": float((yaw + 90.0) % 180.0 - 90.0),
    }
