"""A scan being registered and what registration derives from it, each built once on demand: the
returns that have company, its coarse and fine grids, the fine sample, FPFH features and the free
space its scanner saw."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dtpipe.artifacts import PointCloud
from dtpipe.stages import _o3d
from dtpipe.stages._grid import voxel_index
from dtpipe.stages.registration.free_space import FreeSpace
from dtpipe.stages.registration.geometry import moved
from dtpipe.stages.registration.icp import Grid, Nearest, voxel_grid

FINE_SAMPLE = 30_000  # fine points of a scan that move in fine ICP and conflict tests (its whole fine
# grid is the target): a dense station's fine grid holds 100k+ points, a 30k sample as good a fit


def sensor(cloud: PointCloud) -> np.ndarray | None:
    """The one scanner pose (4, 4) in the cloud's frame, or None (none or several)."""
    return cloud.sensors[0] if len(cloud.sensors) == 1 else None


def company(points: np.ndarray, eye: np.ndarray | None, voxel: float) -> np.ndarray:
    """Which of a scan's points (n, 3) have company: another return in their `voxel` cube (the grid
    anchored at the origin) -> bool (n,). A lone return is a stray (an outlier, a mixed pixel) where
    the scan is dense; where it is not (far from the scanner `eye`, 1 m range bands in which fewer
    than half the points have company) every point counts. With no scanner, the test holds over the
    whole scan or not at all."""
    _, cell = voxel_index(points.astype(np.float64), voxel)
    held = np.bincount(cell)[cell] >= 2
    if eye is None:
        return held if held.mean() >= 0.5 else np.ones(len(points), bool)
    band = np.linalg.norm(points - eye, axis=1).astype(np.int64)
    share = np.bincount(band, weights=held) / np.maximum(np.bincount(band), 1)
    return held | (share[band] < 0.5)


@dataclass
class Scan:
    """A scan being registered: its cloud, its starting pose and its grids (built on demand)."""

    cloud: PointCloud
    pose: np.ndarray
    coarse: Grid | None = None
    fine: Grid | None = None
    features: tuple[np.ndarray, Nearest] | None = None
    free: FreeSpace | None = None
    held: np.ndarray | None = None
    sample: np.ndarray | None = None

    @property
    def name(self) -> str:
        return self.cloud.name


class Site:
    """The scans of one site and their derived data, on the `voxel` (coarse) and `fine_voxel` grids."""

    def __init__(self, o3d: Any, scans: list[Scan], voxel: float, fine_voxel: float):
        self.o3d, self.scans, self.voxel, self.fine_voxel = o3d, scans, voxel, fine_voxel

    def points(self, s: Scan) -> np.ndarray:
        """The scan's points that have company (`company` on the fine grid): what every grid is built
        from. Strays left in would weigh most in scans thinned while read (ingest.voxel), which keep
        every lone return but thin the surfaces, and mislead features, top views and free space."""
        if s.held is None:
            S = sensor(s.cloud)
            eye = None if S is None else S[:3, 3]
            s.held = s.cloud.points[company(s.cloud.points, eye, self.fine_voxel)]
        return s.held

    def coarse(self, s: Scan) -> Grid:
        if s.coarse is None:
            S = sensor(s.cloud)
            s.coarse = voxel_grid(self.o3d, self.points(s), self.voxel, None if S is None else S[:3, 3])
        return s.coarse

    def fine(self, s: Scan) -> Grid:
        if s.fine is None:
            s.fine = voxel_grid(self.o3d, self.points(s), self.fine_voxel, None)
        return s.fine

    def sample(self, s: Scan) -> np.ndarray:
        """At most FINE_SAMPLE of the scan's fine points, evenly through the grid: what moves in fine ICP."""
        if s.sample is None:
            pts = self.fine(s).points
            s.sample = pts[:: -(-len(pts) // FINE_SAMPLE)] if len(pts) > FINE_SAMPLE else pts
        return s.sample

    def features(self, s: Scan) -> tuple[np.ndarray, Nearest]:
        """FPFH features (n, 33) of the coarse grid's points, and their nearest-neighbour index."""
        if s.features is None:
            g = self.coarse(s)
            f = self.o3d.pipelines.registration.compute_fpfh_feature(
                _o3d.cloud(g.points, g.normals),
                self.o3d.geometry.KDTreeSearchParamHybrid(radius=5 * self.voxel, max_nn=100),
            )
            data = np.asarray(f.data).T.copy()
            s.features = (data, Nearest(self.o3d, data))
        return s.features

    def conflict(self, i: int, j: int, T: np.ndarray) -> float:
        """Mean share of each scan's fine points in the other scanner's seen free space, T: j -> i."""
        si, sj = self.scans[i], self.scans[j]
        Si, Sj = sensor(si.cloud), sensor(sj.cloud)
        if Si is None or Sj is None:
            return 0.0
        for s, S in ((si, Si), (sj, Sj)):
            if s.free is None:
                s.free = FreeSpace(moved(self.fine(s).points, np.linalg.inv(S)))
        tol = 2 * self.voxel
        a = sj.free.conflicts(moved(self.sample(si), np.linalg.inv(T @ Sj)), tol)  # type: ignore[union-attr]
        b = si.free.conflicts(moved(self.sample(sj), np.linalg.inv(Si) @ T), tol)  # type: ignore[union-attr]
        return (a + b) / 2

    def world_grid(self, indices: list[int], poses: dict[int, np.ndarray], fine: bool) -> Grid:
        """The grids of scans `indices`, moved into the world frame by `poses`, as one target."""
        grids = [(self.fine if fine else self.coarse)(self.scans[i]) for i in indices]
        pts = np.concatenate([moved(g.points, poses[i]) for g, i in zip(grids, indices, strict=True)])
        nrm = np.concatenate([g.normals @ poses[i][:3, :3].T for g, i in zip(grids, indices, strict=True)])
        return Grid(pts, nrm, Nearest(self.o3d, pts))
