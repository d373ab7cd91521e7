"""Write the twin's files: USD (usda/usdc/usdz), GLB (one node per object, with its material and meta), FBX, OBJ and PLY.

USD (`dtpipe.io.usd`) is Z-up, 1 m per unit, `defaultPrim = /World`: each object an Xform of kind
component under /World/Workshop (floors and walls, meta kind "structure", under /World/Structure),
holding a Mesh with normals and extent; the cleaned cloud, when given and `usd_points` is on, as
Points under /World/Scan; provenance (run id, config hash, source scans) in the root layer's
customLayerData. With `restore_origin` the georeferenced origin is a double-precision translate on
/World. GLB follows glTF (Y-up; each mesh a node named after it, its meta in the node's extras) and
keeps local coordinates (float32 in any viewer), with the origin and the run's provenance in the
scene's `extras.dtpipe`; PLY and OBJ get the origin added back in float64 when `restore_origin` is
on. The OBJ says its units and axes (Z-up, as dtpipe's world) in a header, has normals and a
`.mtl` beside it. Every mesh gets one colour in every format (`dtpipe.meshes.color`: by role,
else a hue per object): a PBR material in the GLB, a bound UsdPreviewSurface in the USD, the .mtl. A cloud input is also written as `<name>_cloud.ply`, and the
scanner poses it carries (and registration's report) as `<name>_poses.json`; a cloud alone, without
meshes, exports just those (a registration-only pipeline). Inputs wire by type, in any order.
FBX (binary 7.4, `dtpipe.io.fbx`; for Unity, 3ds Max, Blender) is Y-up metres like the GLB, one
Model per object with its material and its meta as user properties, the run's provenance in the
header's SceneInfo.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field

from dtpipe.artifacts import Collection, Files, Mesh, PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig, provenance

VERSION = 8
TAKES = (
    In(Collection[Mesh], "meshes", optional=True, doc="the models, one per object"),
    In(PointCloud, "cloud", optional=True, doc="the cleaned scan, written beside the models"),
)
GIVES = Files

log = logging.getLogger(__name__)


class Config(StageConfig):
    formats: list[Literal["glb", "fbx", "obj", "ply", "usda", "usdc", "usdz"]] = Field(
        ["glb", "usdc"], min_length=1, description="Model formats to write."
    )
    name: str = Field(
        "twin", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="Base name of the written files."
    )
    restore_origin: bool = Field(
        True,
        description="Put the georeferenced origin back (float64): in PLY/OBJ coordinates, on USD /World.",
    )
    usd_points: bool = Field(
        True, description="Write the cloud input into the USD files as Points under /World/Scan."
    )
    colors: Literal["object", "scan"] = Field(
        "object",
        description="Mesh colours: object, one per object (floors and walls by role); scan, the scan's colour at each vertex (intensity as grey where it has none), for meshes that carry it.",
    )


def _world(vertices: np.ndarray, pose: np.ndarray, origin: np.ndarray | None) -> np.ndarray:
    v = vertices.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    return v + origin if origin is not None else v


def obj(meshes: list[Mesh], restore: bool, mtl: str) -> bytes:
    """Wavefront OBJ: a header saying units and axes, `o` and `usemtl` per mesh, v (with r g b where the
    mesh has vertex colours), vn and f v//vn. Every mesh must have normals."""
    from dtpipe import __version__

    lines = [
        f"# dtpipe {__version__}: units metres, Z up (dtpipe's world frame; the GLB is Y-up, as glTF asks)",
        f"# origin {'added back' if restore else 'not added'}: {' '.join(f'{x:.3f}' for x in meshes[0].origin)}",
        f"mtllib {mtl}",
    ]
    base = 1
    for m in meshes:
        v = _world(m.vertices, m.pose, m.origin if restore else None)
        lines += [f"o {m.name}", f"usemtl {_material_name(m)}"]
        if m.vertex_colors is not None:  # the common `v x y z r g b` extension (MeshLab, Blender)
            rgb = m.vertex_colors / 255.0
            lines += [
                f"v {x:.9f} {y:.9f} {z:.9f} {r:.4f} {g:.4f} {b:.4f}"
                for (x, y, z), (r, g, b) in zip(v, rgb, strict=True)
            ]
        else:
            lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in v]  # nm: every face keeps its area
        n = m.vertex_normals.astype(np.float64) @ m.pose[:3, :3].T  # rotated with the mesh
        lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in n]
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in (m.faces + base)]
        base += len(v)
    return ("\n".join(lines) + "\n").encode()


def _material_name(m: Mesh) -> str:
    return str(m.meta.get("role") or m.name).replace(" ", "_")


def mtl(meshes: list[Mesh]) -> bytes:
    """The OBJ's materials: one per role and per object, in the colours of the GLB and the USD."""
    from dtpipe import meshes as looks

    def srgb(c: float) -> float:
        return 12.92 * c if c <= 0.0031308 else 1.055 * c ** (1 / 2.4) - 0.055

    lines, done = ["# dtpipe materials (Kd in sRGB)"], set()
    for m in meshes:
        name = _material_name(m)
        if name in done:
            continue
        done.add(name)
        r, g, b = (srgb(c) for c in looks.color(m.name, m.meta))
        lines += [f"newmtl {name}", f"Kd {r:.4f} {g:.4f} {b:.4f}", "Ka 0 0 0", "Ks 0.1 0.1 0.1", "Ns 30",
                  "d 1", "illum 2", ""]  # fmt: skip
    return "\n".join(lines).encode()


def poses_json(cloud: PointCloud, restore: bool) -> bytes:
    """Each scanner's pose (4 x 4, world frame; the georeferenced origin added when `restore`)."""
    import json

    offset = cloud.origin if restore else np.zeros(3)
    scans = {}
    for name, S in zip(cloud.sensor_names, cloud.sensors, strict=True):
        T = cloud.pose @ S
        T[:3, 3] += offset
        scans[name] = {"pose": T.tolist(), "position": T[:3, 3].tolist()}
    doc = {
        "units": "m",
        "up": "Z",
        "origin": cloud.origin.tolist(),
        "origin_added": bool(restore),
        "scans": scans,
    }
    if "registration" in cloud.meta:
        doc["registration"] = cloud.meta["registration"]
    return (json.dumps(doc, indent=1) + "\n").encode()


def run(inputs: tuple[Collection[Mesh] | None, PointCloud | None], config: Config) -> Files:
    from dtpipe import meshes as looks
    from dtpipe.io.gltf import glb_bytes
    from dtpipe.io.ply import cloud_ply_bytes, mesh_ply_bytes
    from dtpipe.io.usd import FORMATS, usd_bytes

    meshes, cloud = inputs
    items = list(meshes) if meshes is not None else []
    if meshes is not None and not items:
        raise BadInput("meshes", "nothing to export", fix="check the mesh stage's output")
    if config.colors == "object":
        items = [m.replace(vertex_colors=None) if m.vertex_colors is not None else m for m in items]
    items = [m if m.vertex_normals is not None else  # every format gets unit normals
             m.replace(vertex_normals=looks.vertex_normals(m.vertices, m.faces)) for m in items]  # fmt: skip
    out: dict[str, bytes] = {}
    info = {"origin": items[0].origin.tolist(), "units": "m", "up": "+Y", **provenance()} if items else {}
    if items and "glb" in config.formats:
        out[f"{config.name}.glb"] = glb_bytes(items, {"dtpipe": info})
    if items and "fbx" in config.formats:
        from dtpipe.io.fbx import fbx_bytes

        out[f"{config.name}.fbx"] = fbx_bytes(items, info)
    usd = [f for f in config.formats if f in FORMATS]
    if items and usd:
        written = usd_bytes(
            items,
            cloud if config.usd_points else None,
            usd,
            name=config.name,
            restore_origin=config.restore_origin,
            provenance=provenance(),
        )
        out.update({f"{config.name}.{fmt}": data for fmt, data in written.items()})
    if items and "obj" in config.formats:
        out[f"{config.name}.obj"] = obj(items, config.restore_origin, f"{config.name}.mtl")
        out[f"{config.name}.mtl"] = mtl(items)
    if items and "ply" in config.formats:
        for m in items:
            fname = f"{config.name}.ply" if len(items) == 1 else f"{config.name}_{m.name}.ply"
            normals = m.vertex_normals @ m.pose[:3, :3].T.astype(np.float32)
            v = _world(m.vertices, m.pose, m.origin if config.restore_origin else None)
            out[fname] = mesh_ply_bytes(v, m.faces, normals, m.vertex_colors)
    if cloud is not None:
        pts = _world(cloud.points, cloud.pose, cloud.origin if config.restore_origin else None)
        out[f"{config.name}_cloud.ply"] = cloud_ply_bytes(pts, cloud.intensity, cloud.colors)
        if len(cloud.sensors):
            out[f"{config.name}_poses.json"] = poses_json(cloud, config.restore_origin)
    log.info("exported %d mesh(es) as %s", len(items), ", ".join(sorted(out)))
    return Files(files=out)
