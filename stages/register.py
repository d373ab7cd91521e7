"""Bring every scan into one world frame and merge them into one cloud.

`none` trusts the poses the scans already carry (recorded in the files, such as a PCD VIEWPOINT or an
E57 scan pose, or identity) and merges. Each point remembers which scan (and so which scanner
position) it came from, which meshing uses to orient normals.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field

from dtpipe.artifacts import Collection, PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig

VERSION = 1
TAKES = (In(Collection[PointCloud], "scans"),)
GIVES = PointCloud

log = logging.getLogger(__name__)


class Config(StageConfig):
    method: Literal["none"] = Field("none", description="none: use the poses the scans carry and merge.")


def merge(scans: list[PointCloud], poses: list[np.ndarray], name: str = "merged") -> PointCloud:
    """One cloud in the world frame from scans and their (4, 4) poses (scan frame -> world).

    Keeps intensity and colours only when every scan has them; `sensor_index` says which sensor saw each point.
    """
    pts, sensors, names, index = [], [], [], []
    for scan, T in zip(scans, poses, strict=True):
        p = scan.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        pts.append(p.astype(np.float32))
        base = len(sensors)
        sensors += [T @ S for S in scan.sensors]
        names += list(scan.sensor_names)
        own = scan.sensor_index if scan.sensor_index is not None else np.zeros(len(scan), np.uint16)
        index.append(
            (own.astype(np.int64) + base).astype(np.uint16)
            if len(scan.sensors)
            else np.zeros(len(scan), np.uint16)
        )

    def joined(attr: str):
        vals = [getattr(s, attr) for s in scans]
        if all(v is not None for v in vals):
            return np.concatenate(vals)
        if any(v is not None for v in vals):
            log.info("not every scan has %s; the merged cloud has none", attr)
        return None

    return PointCloud(
        points=np.concatenate(pts) if pts else np.zeros((0, 3), np.float32),
        colors=joined("colors"),
        intensity=joined("intensity"),
        sensor_index=np.concatenate(index) if sensors else None,
        sensors=np.array(sensors).reshape(-1, 4, 4),
        sensor_names=tuple(names),
        origin=scans[0].origin if scans else np.zeros(3),
        name=name,
    )


def run(inputs: tuple[Collection[PointCloud]], config: Config) -> PointCloud:
    (scans,) = inputs
    items = list(scans)
    if not items:
        raise BadInput("scans", "no scans to register", fix="check the pipeline's inputs")
    for s in items[1:]:
        if not np.allclose(s.origin, items[0].origin):
            raise BadInput(
                s.name,
                f"local origin {s.origin.tolist()} differs from {items[0].origin.tolist()} of {items[0].name}",
                fix="ingest all scans of a site in one ingest stage so they share one origin",
            )
    merged = merge(items, [s.pose for s in items])
    log.info("merged %d scans: %d points", len(items), len(merged))
    return merged
