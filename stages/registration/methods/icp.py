"""icp: each scan from its given pose onto the kept scans before it (the first stays), then onto the rest."""

from __future__ import annotations

import logging

import numpy as np

from dtpipe import progress
from dtpipe.stages.registration.icp import Diverged
from dtpipe.stages.registration.shared import Registration

log = logging.getLogger(__name__)


def register(reg: Registration) -> dict[int, np.ndarray]:
    """Poses of the scans that fit onto those before them, in the first scan's given frame."""
    c = reg.config
    poses = {0: reg.scans[0].pose.copy()}
    with progress.scaled(0.0, 0.5):
        for k in progress.track(range(1, len(reg.scans)), note="ICP"):
            s, before = reg.scans[k], list(poses)
            try:
                fit = reg.onto(k, before, poses, s.pose)
            except Diverged as e:
                reg.failed[k] = f"ICP onto the scans before it diverged: {e}"
                continue
            reg.refinement.append(
                {"scan": s.name, "onto": "previous", "fitness": fit.fitness, "rmse": fit.rmse}
            )
            log.info(
                "%s onto the %d scans before it: fitness %.2f, RMSE %.3f m",
                s.name,
                len(before),
                fit.fitness,
                fit.rmse,
            )
            if fit.fitness < c.min_fitness:
                reg.failed[k] = (
                    f"fitness {fit.fitness:.2f} against the scans before it, below min_fitness {c.min_fitness}"
                )
            else:
                poses[k] = fit.T

    if c.refine and len(poses) > 2:
        with progress.scaled(0.5, 0.5):
            reg.refine_onto_rest(poses, 0)
    return poses
