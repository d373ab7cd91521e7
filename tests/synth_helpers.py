"""Scene-building helpers and geometric oracles shared by the synth tests."""

from __future__ import annotations

import numpy as np

from dtpipe.synth.scanner import Scan
from dtpipe.synth.scene import Scene, SceneObject
from dtpipe.synth.shapes import box


def box_object(name: str, size, center, reflectivity=0.5) -> SceneObject:
    v, f = box(size, center)
    return SceneObject(name, "box", v, f, np.eye(4), reflectivity)


def scene_of(objects=(), structure=()) -> Scene:
    return Scene(tuple(objects), tuple(structure), np.array([[-50, -50, 0], [50, 50, 5.0]]))


def to_world(s: Scan) -> np.ndarray:
    return s.points @ s.pose[:3, :3].T + s.pose[:3, 3]


def footprint_boundary(o: SceneObject, step=0.02) -> np.ndarray:
    """Oracle: the object's local xy bounding rectangle, densified along its edges, in world xy."""
    local = (o.vertices - o.pose[:3, 3]) @ o.pose[:3, :3]
    (x0, y0), (x1, y1) = local.min(0)[:2], local.max(0)[:2]
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    pts = np.vstack(
        [
            np.linspace(a, b, int(np.linalg.norm(b - a) / step) + 2)
            for a, b in zip(corners[:-1], corners[1:], strict=True)
        ]
    )
    return pts @ o.pose[:2, :2].T + o.pose[:2, 3]
