"""What the registration methods share: the settings they read, the scans, the report they fill in,
and the ICP of one scan onto others."""

from __future__ import annotations

import logging
from typing import Any, Protocol

import numpy as np

from dtpipe import progress
from dtpipe.stages.registration.icp import Diverged, Fit, Grid, icp
from dtpipe.stages.registration.scans import Scan, Site

log = logging.getLogger(__name__)


class Settings(Protocol):
    """What registration reads of the register stage's Config (stages/register.py documents each)."""

    voxel: float
    fine_voxel: float
    max_correspondence: float | None
    ransac_iterations: int
    ransac_confidence: float
    levelled: bool
    icp_iterations: int
    min_fitness: float
    max_conflict: float
    refine: bool
    seed: int
    kiss_max_range: float
    kiss_min_range: float
    kiss_voxel_size: float | None


class Registration:
    """One registration: open3d, the settings, the scans (with their derived data, `site`), and the
    report the methods fill in: `pairs`, `refinement` and `failed` (scan index -> why)."""

    def __init__(self, o3d: Any, config: Settings, scans: list[Scan]):
        self.o3d, self.config, self.scans = o3d, config, scans
        self.site = Site(o3d, scans, config.voxel, config.fine_voxel)
        self.dist = config.max_correspondence or 2 * config.fine_voxel
        self.pairs: list[dict[str, Any]] = []
        self.refinement: list[dict[str, Any]] = []
        self.failed: dict[int, str] = {}  # scan index -> why it did not register

    def two_step_icp(self, s: Scan, coarse: Grid, fine: Grid, T0: np.ndarray) -> Fit:
        """ICP of scan s (its own frame) from T0: on the coarse grid within 2 voxels, then on the fine grid."""
        c = self.config
        T = icp(self.site.coarse(s).points, coarse, T0, 2 * c.voxel, c.icp_iterations).T
        return icp(self.site.sample(s), fine, T, self.dist, c.icp_iterations)

    def onto(self, k: int, others: list[int], poses: dict[int, np.ndarray], T0: np.ndarray) -> Fit:
        """ICP of scan k from T0 (4, 4) onto scans `others` at their `poses`."""
        coarse = self.site.world_grid(others, poses, False)
        return self.two_step_icp(self.scans[k], coarse, self.site.world_grid(others, poses, True), T0)

    def refine_onto_rest(self, poses: dict[int, np.ndarray], fixed: int) -> None:
        """One ICP per scan (but `fixed`) onto all the other kept scans, in order; updates `poses`."""
        for k in progress.track([k for k in poses if k != fixed], note="refining"):
            name = self.scans[k].name
            try:
                fit = self.onto(k, [o for o in poses if o != k], poses, poses[k])
            except Diverged as e:
                log.warning("%s: refinement onto the other scans skipped: %s", name, e)
                continue
            self.refinement.append({"scan": name, "onto": "rest", "fitness": fit.fitness, "rmse": fit.rmse})
            if fit.fitness >= self.config.min_fitness:
                poses[k] = fit.T
            else:
                log.warning("%s: refinement fitness %.2f is below min_fitness; pose kept", name, fit.fitness)
