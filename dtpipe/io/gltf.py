"""Binary glTF (GLB) of meshes, through trimesh: one node per mesh, in glTF's Y-up convention.

dtpipe's world is Z-up (like scanners, ROS and USD here); glTF is Y-up by specification. Each node's
transform is therefore `Z_UP_TO_Y_UP @ pose`, so viewers that follow glTF (Unity, three.js, Blender,
Foxglove) show the floor as the floor. Vertex data stays in each mesh's own frame as float32.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# (x, y, z) Z-up -> (x, z, -y) Y-up: a rotation of -90 degrees about x.
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def glb_bytes(meshes: Sequence[Any], extras: Mapping[str, Any] | None = None) -> bytes:
    """A GLB holding `meshes` (dtpipe.artifacts.Mesh), one named node each; `extras` go into the scene's extras."""
    import trimesh

    scene = trimesh.Scene()
    for m in meshes:
        tm = trimesh.Trimesh(
            m.vertices, m.faces, vertex_normals=m.vertex_normals, vertex_colors=m.vertex_colors, process=False
        )
        scene.add_geometry(tm, node_name=m.name, geom_name=m.name, transform=Z_UP_TO_Y_UP @ m.pose)
    if extras:
        scene.metadata.update(extras)
    return scene.export(file_type="glb")
