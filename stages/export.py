"""Write the twin's files: GLB (one node per object, via trimesh), OBJ and PLY, plus the cleaned cloud.

GLB follows glTF (Y-up; each object a node) and keeps local coordinates (float32 in any viewer),
with the site's georeferenced origin in the scene's `extras.dtpipe.origin`; PLY and OBJ get the origin added back in float64 when
`restore_origin` is on. A cloud given as the second input is written as `<name>_cloud.ply`.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field

from dtpipe.artifacts import Collection, Files, Mesh, PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig

VERSION = 1
TAKES = (
    In(Collection[Mesh], "meshes", doc="the models, one per object"),
    In(PointCloud, "cloud", optional=True, doc="the cleaned scan, written beside the models"),
)
GIVES = Files

log = logging.getLogger(__name__)


class Config(StageConfig):
    formats: list[Literal["glb", "obj", "ply"]] = Field(
        ["glb"], min_length=1, description="Model formats to write."
    )
    name: str = Field(
        "twin", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="Base name of the written files."
    )
    restore_origin: bool = Field(
        True, description="Add the georeferenced origin back to PLY and OBJ coordinates (float64)."
    )


def _world(vertices: np.ndarray, pose: np.ndarray, origin: np.ndarray | None) -> np.ndarray:
    v = vertices.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    return v + origin if origin is not None else v


def obj(meshes: list[Mesh], restore: bool) -> bytes:
    lines, base = ["# dtpipe"], 1
    for m in meshes:
        v = _world(m.vertices, m.pose, m.origin if restore else None)
        lines.append(f"o {m.name}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
        lines += [f"f {a} {b} {c}" for a, b, c in (m.faces + base)]
        base += len(v)
    return ("\n".join(lines) + "\n").encode()


def run(inputs: tuple[Collection[Mesh], PointCloud | None], config: Config) -> Files:
    from dtpipe.io.gltf import glb_bytes
    from dtpipe.io.ply import cloud_ply_bytes, mesh_ply_bytes

    meshes, cloud = inputs
    items = list(meshes)
    if not items:
        raise BadInput("meshes", "nothing to export", fix="check the mesh stage's output")
    out: dict[str, bytes] = {}
    if "glb" in config.formats:
        out[f"{config.name}.glb"] = glb_bytes(
            items, {"dtpipe": {"origin": items[0].origin.tolist(), "units": "m"}}
        )
    if "obj" in config.formats:
        out[f"{config.name}.obj"] = obj(items, config.restore_origin)
    if "ply" in config.formats:
        for m in items:
            fname = f"{config.name}.ply" if len(items) == 1 else f"{config.name}_{m.name}.ply"
            out[fname] = mesh_ply_bytes(
                _world(m.vertices, m.pose, m.origin if config.restore_origin else None), m.faces
            )
    if cloud is not None:
        pts = _world(cloud.points, cloud.pose, cloud.origin if config.restore_origin else None)
        out[f"{config.name}_cloud.ply"] = cloud_ply_bytes(pts, cloud.intensity, cloud.colors)
    log.info("exported %d mesh(es) as %s", len(items), ", ".join(sorted(out)))
    return Files(files=out)
