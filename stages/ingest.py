"""Read the pipeline's scan files into metric clouds: PLY, PCD, XYZ/PTS/TXT/CSV, LAS/LAZ and E57.

Every scan of every file becomes one cloud (an E57 may hold several), with its intensity and colour
when the file has them and the scanner pose the file records. Coordinates are converted from the
pipeline's `units` to metres. Georeferenced coordinates (say 500000, 5700000) are re-centred on one
local origin for the whole site, in float64, before anything becomes float32; the offset travels
with the data and export puts it back. NaN and infinite points (the empty pixels of organised
clouds) are dropped and counted.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field

from dtpipe import progress
from dtpipe.artifacts import Collection, PointCloud, ScanFiles
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig

VERSION = 1
TAKES = (In(ScanFiles, "files"),)
GIVES = Collection[PointCloud]

UNIT_METRES = {"mm": 0.001, "cm": 0.01, "m": 1.0, "in": 0.0254, "ft": 0.3048}
RECENTRE_ABOVE = 1000.0  # metres; float32 resolves 0.06 mm at 1 km and 0.5 m at 5,700 km

log = logging.getLogger(__name__)


class Config(StageConfig):
    recenter: Literal["auto", "always", "never"] = Field(
        "auto",
        description="Shift the site to a local origin: auto (when a coordinate exceeds 1 km), always, never.",
    )
    sensor_at_origin: bool = Field(
        True,
        description="When a file records no scanner pose, assume the scanner stood at its origin (false for merged, pre-registered clouds).",
    )
    min_points: int = Field(1, ge=1, description="Fail on a scan with fewer valid points than this.")


def run(inputs: tuple[ScanFiles], config: Config) -> Collection[PointCloud]:
    from dtpipe.io import read_scans

    (files,) = inputs
    scale = UNIT_METRES[files.units]
    raw = []  # (file name, RawScan, world-frame translation used for the origin)
    for f in progress.track(files.files, note="reading"):
        for scan in read_scans(f.path):
            raw.append((f.name, scan))
    # One origin for the site, from the scanner positions or the data, rounded to whole metres.
    anchors = []
    for _, s in raw:
        if s.pose is not None:
            anchors.append(s.pose[:3, 3] * scale)
        else:
            finite = s.points[np.isfinite(s.points).all(axis=1)]
            if len(finite):
                anchors.append(np.median(finite[:: max(1, len(finite) // 10000)], axis=0) * scale)
    anchor = np.median(np.array(anchors), axis=0) if anchors else np.zeros(3)
    big = bool(np.abs(anchor).max() > RECENTRE_ABOVE) if anchors else False
    origin = (
        np.round(anchor)
        if (config.recenter == "always" or (config.recenter == "auto" and big))
        else np.zeros(3)
    )
    if config.recenter == "never" and big:
        log.warning(
            "coordinates reach %.0f m but recenter is 'never': float32 keeps only ~%.2f m there",
            np.abs(anchor).max(),
            np.abs(anchor).max() * 2**-23,
        )

    clouds, names = [], set()
    for fname, s in raw:
        ok = np.isfinite(s.points).all(axis=1)
        dropped = int((~ok).sum())
        pts = s.points[ok] * scale
        if len(pts) < config.min_points:
            raise BadInput(
                fname,
                f"scan '{s.name}' has {len(pts)} valid points ({dropped} NaN/Inf dropped)",
                expected=f">= {config.min_points}",
                fix="check the file, or lower ingest.min_points",
            )
        if s.pose is not None:
            pose = s.pose.copy()
            pose[:3, 3] = pose[:3, 3] * scale - origin
            sensors, local = np.eye(4)[None], pts
        else:
            pose, local = np.eye(4), pts - origin
            sensors = np.eye(4)[None].copy() if config.sensor_at_origin else np.zeros((0, 4, 4))
            if config.sensor_at_origin:
                sensors[0, :3, 3] = -origin
        name = s.name
        i = 2
        while name in names:
            name, i = f"{s.name}_{i}", i + 1
        names.add(name)
        clouds.append(
            PointCloud(
                points=local.astype(np.float32),
                intensity=s.intensity[ok] if s.intensity is not None else None,
                colors=s.colors[ok] if s.colors is not None else None,
                sensors=sensors,
                sensor_names=(name,) * len(sensors),
                pose=pose,
                origin=origin,
                name=name,
                pose_source="file" if s.pose is not None else "unknown",
            )
        )
        log.info(
            "%s: scan '%s', %d points%s",
            fname,
            name,
            len(pts),
            f" ({dropped} NaN/Inf dropped)" if dropped else "",
        )
    if origin.any():
        log.info("re-centred on local origin %s m", origin.tolist())
    return Collection.of(clouds, PointCloud)
