"""open3d, imported on first use and kept quiet; conversions between artefacts and open3d types."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np


@cache
def o3d() -> Any:
    import open3d

    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


def cloud(points: np.ndarray, normals: np.ndarray | None = None) -> Any:
    """points : (n, 3) -> open3d.geometry.PointCloud (float64 copy)."""
    o = o3d()
    pc = o.geometry.PointCloud(o.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc
