"""icp: each scan from its given pose onto the scans placed before it (the first stays; one that fits
too little waits for the others), then onto the rest."""

from __future__ import annotations

import logging

import numpy as np

from dtpipe import progress
from dtpipe.stages.registration.icp import Diverged
from dtpipe.stages.registration.shared import Registration

log = logging.getLogger(__name__)


def register(reg: Registration) -> dict[int, np.ndarray]:
    """Poses of the scans that fit onto those placed before them, in the first scan's given frame.
    Each scan in turn goes onto the scans placed so far; one that fits too little or diverges
    (it overlaps a later scan more than those before it) is tried again once the others are
    placed, until a round places none."""
    c = reg.config
    poses = {0: reg.scans[0].pose.copy()}
    waiting = list(range(1, len(reg.scans)))
    with progress.scaled(0.0, 0.5):
        while waiting:
            placed = False
            for k in progress.track(list(waiting), note="ICP"):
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
                    reg.failed.pop(k, None)
                    waiting.remove(k)
                    placed = True
            if not placed:
                break

    if c.refine and len(poses) > 2:
        with progress.scaled(0.5, 0.5):
            reg.refine_onto_rest(poses, 0)
    return poses
