"""Free space: where the scanners that saw an object could have seen a surface, had one been there.

A completion may only add surface that no scanner could have returned. `FreeSpace` keeps, per
scanner that saw an object, a depth map of the nearest returns around it (azimuth x elevation
cells); a point in front of the return of its ray (by more than a margin) lies in space the scanner
saw empty. The `complete` stage asks it of every candidate's points, and `dtpipe eval completion`
uses it to score a completion as the stage would add it.
"""

from __future__ import annotations

import numpy as np

from dtpipe.artifacts import PointCloud

MAX_CELLS = 4_000_000  # of one scanner's depth map (32 MB)
WINDOW = 0.3  # m: the depth maps reach at least this far beyond an object's box
GRAZING = 75.0  # degrees: a predicted surface met more steeply than this may return nothing
FILL = 3.0  # point spacings: a completion adds only points farther than this from the scan


def spacing(points: np.ndarray, samples: int = 2048) -> float:
    """Median distance from a point (n, 3) to its nearest neighbour, over `samples` seeded points
    (against all of them: the work grows as n, not n^2)."""
    import torch

    from dtpipe.completion import ops

    p = torch.from_numpy(points.astype(np.float32))[None]
    pick = np.random.default_rng(0).choice(len(points), min(samples, len(points)), replace=False)
    _, d2 = ops.knn(p[:, np.sort(pick)], p, 2)
    return float(np.median(np.sqrt(d2[0, :, 1].numpy())))


class FreeSpace:
    """What each scanner that saw an object saw around it: per sensor with at least `min_seen` of
    the object's points, a depth map over (azimuth, elevation) cells of twice their median angular
    spacing, holding the nearest return of `scene` (the whole cleaned cloud when the stage has it,
    else the object alone) in each cell of a window around the object. All in the object cloud's
    frame."""

    def __init__(self, cloud: PointCloud, scene: PointCloud | None, min_seen: int = 32) -> None:
        import torch  # here, so that importing the stage (for the CLI's help) needs no torch

        from dtpipe.completion import ops

        # per scanner: (origin, towards, cell, lo, near, own): the nearest return of each cell and
        # the 8 around it (`near`), and of the cell alone (`own`)
        self.maps: list[tuple] = []
        self.whole = scene is not None
        index = cloud.point_sensors()
        if index is None:
            return
        if scene is not None:
            to_obj = np.linalg.inv(cloud.pose) @ scene.pose
            scene_pts = scene.points.astype(np.float64) @ to_obj[:3, :3].T + to_obj[:3, 3]
            scene_index = scene.point_sensors()
            if scene_index is None:  # the scene's scanners unknown: its points count for every scanner's map
                scene_index = np.zeros(len(scene), np.int64)
        rng = np.random.default_rng(0)
        lo_xyz, hi = cloud.points.min(0).astype(np.float64), cloud.points.max(0).astype(np.float64)
        for s in range(len(cloud.sensors)):
            seen = cloud.points[index == s].astype(np.float64)
            if len(seen) < min_seen:
                continue
            origin = cloud.sensors[s, :3, 3]
            middle = seen.mean(0) - origin
            towards = float(np.arctan2(middle[1], middle[0]))
            ang, r = self.polar(seen, origin, towards)
            sub = ang[rng.choice(len(ang), min(len(ang), 1024), replace=False)]
            _, d2 = ops.knn(torch.from_numpy(np.pad(sub, ((0, 0), (0, 1))).astype(np.float32))[None],
                            torch.from_numpy(np.pad(ang, ((0, 0), (0, 1))).astype(np.float32))[None], 2)  # fmt: skip
            cell = 2 * max(float(np.median(np.sqrt(d2[0, :, 1].numpy()))), 1e-6)
            # the window: the object's box grown by a quarter of its size (at least WINDOW metres), where
            # completions may stand
            grow = np.maximum(0.25 * (hi - lo_xyz), WINDOW)
            corners = (
                np.array(np.meshgrid(*zip(lo_xyz - grow, hi + grow, strict=True), indexing="ij"))
                .reshape(3, -1)
                .T
            )
            box = self.polar(corners, origin, towards)[0]
            span = np.maximum(ang.max(0), box.max(0)) - np.minimum(ang.min(0), box.min(0))
            # returns bunched on a few rays (a degenerate scan) would make the cells tiny: bound the map
            cell = max(cell, float(np.sqrt(np.prod(span + cell) / MAX_CELLS)))
            ij = np.floor(ang / cell).astype(np.int64)
            box_ij = np.floor(box / cell).astype(np.int64)
            lo = np.minimum(ij.min(0), box_ij.min(0)) - 2
            shape = np.maximum(ij.max(0), box_ij.max(0)) - lo + 3
            if scene is not None:  # the whole scene's returns in the window: other objects occlude too
                mine = scene_pts[scene_index == s]
                ang, r = self.polar(mine, origin, towards)
                ij = np.floor(ang / cell).astype(np.int64)
                inside = np.all((ij >= lo) & (ij < lo + shape), axis=1)
                ij, r = ij[inside], r[inside]
            depth = np.full(shape, np.inf)
            np.minimum.at(depth, (ij[:, 0] - lo[0], ij[:, 1] - lo[1]), r)
            # a point's depth: the nearest return of its cell and the 8 around it (random thinning
            # leaves single cells empty; nine of them hold about 8 points)
            pad = np.pad(depth, 1, constant_values=np.inf)
            near = np.min([pad[1 + a : 1 + a + shape[0], 1 + b : 1 + b + shape[1]]
                           for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0)  # fmt: skip
            self.maps.append((origin, towards, cell, lo, near, depth))

    @staticmethod
    def polar(xyz: np.ndarray, origin: np.ndarray, towards: float) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth from `towards` x cos(elevation), elevation) (n, 2) and range (n,) from `origin`."""
        v = xyz.astype(np.float64) - origin
        r = np.linalg.norm(v, axis=1)
        el = np.arcsin(np.clip(v[:, 2] / np.maximum(r, 1e-9), -1, 1))
        az = (np.arctan2(v[:, 1], v[:, 0]) - towards + np.pi) % (2 * np.pi) - np.pi
        return np.stack([az * np.cos(el), el], 1), r

    @classmethod
    def _depth(cls, grid: np.ndarray, points: np.ndarray, origin: np.ndarray, towards: float, cell: float,
               lo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The depth `grid` holds on the ray of each of `points` (m, 3) (inf outside it) and the
        points' ranges -> (m,), (m,)."""
        ang, r = cls.polar(points, origin, towards)
        ij = np.floor(ang / cell).astype(np.int64) - lo
        inside = np.all((ij >= 0) & (ij < grid.shape), axis=1)
        d = np.full(len(points), np.inf)
        d[inside] = grid[ij[inside, 0], ij[inside, 1]]
        return d, r

    def returns(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Where the rays that passed `points` (m, 3) by more than `margin` ended, per scanner ->
        (scanners, m, 3): the nearest return in each point's own cell (not the 8 around: a ray
        that a steep surface returned nothing of has no end, and its neighbour's is not its
        own), at its range along the point's ray; NaN where that scanner's ray met something
        before it (or nothing at all)."""
        out = np.full((len(self.maps), len(points), 3), np.nan)
        for k, (origin, towards, cell, lo, _, own) in enumerate(self.maps):
            d, r = self._depth(own, points, origin, towards, cell, lo)
            passed = np.isfinite(d) & (r < d - margin)
            ray = (points[passed] - origin) / np.maximum(r[passed], 1e-9)[:, None]
            out[k, passed] = origin + ray * d[passed, None]
        return out

    def hidden(
        self, points: np.ndarray, margin: float = 0.0, normals: np.ndarray | None = None
    ) -> np.ndarray:
        """Which of `points` (m, 3) no scanner that saw the object could have seen -> bool (m,).

        A point is seen when, for some scanner, the nearest return around its ray lies farther
        than it by more than `margin` (the ray passed where it is), and, where its surface normal
        (m, 3) is given, the ray meets it below `GRAZING` degrees of incidence (steeper surfaces
        return nothing, so no return says nothing). A ray with no return around it at all is
        unknown with the whole scene (indoors nearly every ray returns: none means the surface
        it met was too steep or dark), and seen with the object alone (the ray passed it).
        Sensors that saw none of the object say nothing; without sensors every point is hidden."""
        hidden = np.ones(len(points), bool)
        cut = np.cos(np.radians(GRAZING))
        for origin, towards, cell, lo, near, _ in self.maps:
            if not len(points):
                break
            d, r = self._depth(near, points, origin, towards, cell, lo)
            seen = r < d - margin  # an empty cell (d inf) passes: the ray went by the object
            if self.whole:
                seen &= np.isfinite(d)  # ... unless the scene is known: then no return is no proof
            if normals is not None:
                ray = (points - origin) / np.maximum(r, 1e-9)[:, None]
                seen &= np.abs(np.einsum("ij,ij->i", ray, normals)) > cut
            hidden &= ~seen
        return hidden
