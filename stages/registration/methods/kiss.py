"""kiss: KISS-ICP over the scans in order (sequential frames of a moving LiDAR), each frame then
checked against the previous kept one."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from dtpipe import progress
from dtpipe.errors import BadInput
from dtpipe.stages.registration.geometry import moved
from dtpipe.stages.registration.icp import evaluate
from dtpipe.stages.registration.scans import sensor
from dtpipe.stages.registration.shared import Registration, Settings

log = logging.getLogger(__name__)


def register(reg: Registration) -> dict[int, np.ndarray]:
    """Poses of the frames that fit the previous kept one, in the first frame's given frame."""
    c = reg.config
    sensors = [sensor(s.cloud) for s in reg.scans]
    sensors = [np.eye(4) if S is None else S for S in sensors]
    voxel = c.kiss_voxel_size or _kiss_voxel(reg.scans[0].cloud.points, sensors[0], c.kiss_max_range)
    odometry = _kiss_icp(c, voxel)
    with progress.scaled(0.0, 0.8):
        poses = _odometry(reg, odometry, sensors)
    return _checked(reg, poses, max(reg.dist, voxel))


def _kiss_voxel(points: np.ndarray, sensor_pose: np.ndarray, max_range: float) -> float:
    """kiss-icp's map voxel from the data: 1 % of the first frame's 95th-percentile range (capped at
    max_range), as kiss-icp's max_range / 100 but for the ranges the sensor actually sees, so an
    indoor frame (walls ~10 m away) gets 0.1 m voxels, not 1 m."""
    r = np.linalg.norm(np.asarray(points, np.float64) - sensor_pose[:3, 3], axis=1)
    return max(0.02, min(max_range, float(np.percentile(r, 95)) if len(r) else max_range) / 100.0)


def _kiss_icp(c: Settings, voxel: float) -> Any:
    """A KissICP odometry with every section of its config given, so no kiss_icp_* environment
    variable changes it."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import (
        AdaptiveThresholdConfig,
        DataConfig,
        MappingConfig,
        RegistrationConfig,
    )
    from kiss_icp.kiss_icp import KissICP

    return KissICP(
        KISSConfig(
            out_dir="results",
            data=DataConfig(max_range=c.kiss_max_range, min_range=c.kiss_min_range, deskew=False),
            mapping=MappingConfig(voxel_size=voxel, max_points_per_voxel=20),
            registration=RegistrationConfig(
                max_num_iterations=500, convergence_criterion=1e-4, max_num_threads=1
            ),
            adaptive_threshold=AdaptiveThresholdConfig(initial_threshold=2.0, min_motion_th=0.1),
        )
    )


def _odometry(reg: Registration, odometry: Any, sensors: list[np.ndarray]) -> dict[int, np.ndarray]:
    """Every frame's pose (4, 4) from registering the frames in order, each in its sensor's frame."""
    world = reg.scans[0].pose @ sensors[0]
    poses = {}
    for k, s in enumerate(progress.track(reg.scans, note="kiss-icp")):
        frame = moved(s.cloud.points.astype(np.float64), np.linalg.inv(sensors[k]))
        odometry.register_frame(frame, np.zeros(len(frame)))
        poses[k] = world @ odometry.last_pose @ np.linalg.inv(sensors[k])
        if not np.isfinite(poses[k]).all():
            raise BadInput(
                s.name,
                "kiss-icp diverged (a non-finite pose)",
                fix="check kiss_voxel_size and the frame order",
            )
    return poses


def _checked(reg: Registration, poses: dict[int, np.ndarray], dist: float) -> dict[int, np.ndarray]:
    """The poses of the frames whose fine points fit the previous kept frame within `dist`."""
    c = reg.config
    kept, prev = {0: poses[0]}, 0
    for k in range(1, len(reg.scans)):
        a, b = reg.scans[prev], reg.scans[k]
        target = reg.site.world_grid([prev], poses, True)
        fit = evaluate(reg.site.fine(b).points, target, poses[k], dist)
        ok = fit.fitness >= c.min_fitness
        log.info("%s <- %s: fitness %.2f, RMSE %.3f m", a.name, b.name, fit.fitness, fit.rmse)
        reg.pairs.append({"a": a.name, "b": b.name, "fitness": fit.fitness, "rmse": fit.rmse, "used": ok})
        if ok:
            kept[k], prev = poses[k], k
        else:
            reg.failed[k] = (
                f"fitness {fit.fitness:.2f} against {a.name} after kiss-icp, below min_fitness {c.min_fitness}"
            )
    return kept
