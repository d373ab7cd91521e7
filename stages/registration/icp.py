"""Point-to-plane ICP with robust weights onto a scan's voxel grid, and the fit it ends with."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dtpipe.stages import _o3d
from dtpipe.stages.registration.geometry import moved, twist


class Nearest:
    """Exact nearest neighbours in a fixed point set (any dimension); deterministic."""

    def __init__(self, o3d: Any, ref: np.ndarray):
        self._o3d = o3d
        self._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(ref, np.float64)))
        self._nns.knn_index()

    def __call__(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index (n,) int64 and squared distance (n,) of each query row's nearest reference row."""
        i, d2 = self._nns.knn_search(self._o3d.core.Tensor(np.ascontiguousarray(query, np.float64)), 1)
        return i.numpy()[:, 0], d2.numpy()[:, 0]


@dataclass
class Grid:
    """A scan on one voxel grid: points and normals (n, 3) in one frame, and their neighbour index."""

    points: np.ndarray
    normals: np.ndarray
    nearest: Nearest


@dataclass(frozen=True)
class Fit:
    """One alignment: T (4, 4) source -> target, fitness, RMSE (m), matched target points (m, 3)."""

    T: np.ndarray
    fitness: float
    rmse: float
    matched: np.ndarray


class Diverged(Exception):
    """ICP found no unique answer (degenerate geometry) or a non-finite one."""


def voxel_grid(o3d: Any, points: np.ndarray, voxel: float, eye: np.ndarray | None) -> Grid:
    """Voxel centroids with normals (turned towards `eye`, the scanner, when known)."""
    pc = _o3d.cloud(points).voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    if eye is not None:
        pc.orient_normals_towards_camera_location(eye)
    pts = np.asarray(pc.points).copy()
    return Grid(pts, np.asarray(pc.normals).copy(), Nearest(o3d, pts))


def evaluate(src: np.ndarray, target: Grid, T: np.ndarray, dist: float) -> Fit:
    """The fit of src (n, 3) moved by T (4, 4) onto `target`: the share with a neighbour within `dist`."""
    j, d2 = target.nearest(moved(src, T))
    ok = d2 <= dist * dist
    rmse = float(np.sqrt(d2[ok].mean())) if ok.any() else 0.0
    return Fit(T, float(ok.mean()) if len(ok) else 0.0, rmse, target.points[j[ok]])


def icp(src: np.ndarray, target: Grid, T0: np.ndarray, dist: float, iterations: int) -> Fit:
    """Point-to-plane ICP of src (n, 3) onto `target` from T0 (4, 4), matching within `dist`; residuals
    are weighted by Tukey's biweight at dist / 3, so that mixed pixels, partial overlap and the far
    side of thin parts do not pull the answer.

    Fitness 0 when fewer than 6 points match; Diverged when the matches leave a motion free (a
    plane, a line) or the step is not finite.
    """
    T = T0.copy()
    for _ in range(iterations):
        p = moved(src, T)
        j, d2 = target.nearest(p)
        ok = d2 <= dist * dist
        if ok.sum() < 6:
            return Fit(T, 0.0, 0.0, np.zeros((0, 3)))
        p, q, n = p[ok], target.points[j[ok]], target.normals[j[ok]]
        r = np.einsum("ij,ij->i", p - q, n)
        w = np.clip(1 - (r * (3 / dist)) ** 2, 0, None) ** 2  # Tukey's biweight at dist / 3
        J = np.concatenate([np.cross(p, n), n], axis=1)
        A = np.einsum("ni,n,nj->ij", J, w, J)
        b = -np.einsum("ni,n->i", J, w * r)
        eig = np.linalg.eigvalsh(A)
        if not eig[0] > 1e-10 * eig[-1]:
            raise Diverged(f"degenerate geometry: {int(ok.sum())} matches leave a motion unconstrained")
        x = np.linalg.solve(A, b)
        if not np.isfinite(x).all():
            raise Diverged("the ICP step is not finite")
        T = twist(x) @ T
        if np.linalg.norm(x[:3]) < 1e-6 and np.linalg.norm(x[3:]) < 1e-5:  # 0.2 arcsec, 0.01 mm
            break
    return evaluate(src, target, T, dist)
