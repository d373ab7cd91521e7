"""open3d, imported on first use and kept quiet; conversions between artefacts and open3d types."""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from functools import cache
from typing import Any

import numpy as np


@cache
def o3d() -> Any:
    import open3d

    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


@contextlib.contextmanager
def native_stderr() -> Iterator[list[str]]:
    """Hold what native code writes to stderr inside (PoissonRecon prints its warnings there, past
    open3d's verbosity), so that a run's stderr keeps to dtpipe's one line. Yields a list that holds
    the text afterwards, for the stage to log."""
    held: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield held
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            held.append(tmp.read().decode("utf-8", "replace"))


def cloud(points: np.ndarray, normals: np.ndarray | None = None) -> Any:
    """points : (n, 3) -> open3d.geometry.PointCloud (float64 copy)."""
    o = o3d()
    pc = o.geometry.PointCloud(o.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def nearest(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """points : (n, 3), n >= 1; queries : (q, 3) -> (q,) int64, the index of each query's nearest point."""
    o = o3d()
    if not len(queries):
        return np.zeros(0, np.int64)
    nns = o.core.nns.NearestNeighborSearch(o.core.Tensor(np.ascontiguousarray(points, np.float32)))
    nns.knn_index()
    index, _ = nns.knn_search(o.core.Tensor(np.ascontiguousarray(queries, np.float32)), 1)
    return index.numpy()[:, 0].astype(np.int64)
