"""Binary glTF 2.0 (GLB) of meshes: one named node per mesh with its material and extras, Y-up.

dtpipe's world is Z-up (like scanners, ROS and USD here); glTF is Y-up by specification. Each node's
transform is therefore `Z_UP_TO_Y_UP @ pose`, so viewers that follow glTF (Unity, three.js, Blender,
Foxglove) show the floor as the floor. Vertex data stays in each mesh's own frame as float32.

Written here, not through a library, so that every field the Khronos glTF-Validator checks is set:
POSITION min/max, bufferView targets, 4-byte alignment, unit normals (dtpipe.meshes). Each mesh gets
a metallic-roughness material coloured by its role (floor, wall, ceiling) or, for equipment, a hue
of its own (`dtpipe.meshes.color`); vertex colours, when a mesh has them, go in COLOR_0 (RGBA
bytes: a vertex attribute's elements must be 4-byte aligned) under a white material. A node's
`extras` hold the mesh's meta (kind, role, bbox, completion) so that a viewer can show what a
clicked object is from the GLB alone.

    GLB = header (magic, version 2, length) + JSON chunk (space-padded) + BIN chunk (zero-padded)
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dtpipe import __version__
from dtpipe import meshes as _meshes

# (x, y, z) Z-up -> (x, z, -y) Y-up: a rotation of -90 degrees about x.
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UNSIGNED_BYTE, _UNSIGNED_INT = 5126, 5121, 5125


class _Buffer:
    """The BIN chunk, built up view by view (each 4-byte aligned)."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, data: np.ndarray, component: int, kind: str, target: int, **extra: Any) -> int:
        raw = np.ascontiguousarray(data).tobytes()
        pad = (-self.size) % 4
        self.parts.append(b"\0" * pad + raw)
        self.size += pad
        self.views.append({"buffer": 0, "byteOffset": self.size, "byteLength": len(raw), "target": target})
        self.size += len(raw)
        self.accessors.append(
            {
                "bufferView": len(self.views) - 1,
                "componentType": component,
                "count": len(data),
                "type": kind,
                **extra,
            }
        )
        return len(self.accessors) - 1

    def bytes(self) -> bytes:
        data = b"".join(self.parts)
        return data + b"\0" * ((-len(data)) % 4)


def glb_bytes(meshes: Sequence[Any], extras: Mapping[str, Any] | None = None) -> bytes:
    """A GLB holding `meshes` (dtpipe.artifacts.Mesh), one named node each, each with its material
    and its meta as node extras; `extras` go into the scene's extras."""
    buf = _Buffer()
    nodes, gl_meshes, materials = [], [], []
    for m in meshes:
        matrix = Z_UP_TO_Y_UP @ np.asarray(m.pose, np.float64)
        node = {"name": m.name, "extras": {"name": m.name, **dict(m.meta)}}
        if not np.allclose(matrix, np.eye(4)):
            node["matrix"] = matrix.T.ravel().tolist()  # column-major
        nodes.append(node)
        if not len(m.faces):  # a node without a mesh: glTF has no empty primitive
            continue
        node["mesh"] = len(gl_meshes)
        v = np.asarray(m.vertices, np.float32)
        attributes = {
            "POSITION": buf.add(
                v, _FLOAT, "VEC3", _ARRAY_BUFFER, min=v.min(0).tolist(), max=v.max(0).tolist()
            )
        }
        if m.vertex_normals is not None:
            attributes["NORMAL"] = buf.add(
                np.asarray(m.vertex_normals, np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER
            )
        if m.vertex_colors is not None:
            rgba = np.c_[
                np.asarray(m.vertex_colors, np.uint8), np.full(len(v), 255, np.uint8)
            ]  # 4-byte aligned
            attributes["COLOR_0"] = buf.add(rgba, _UNSIGNED_BYTE, "VEC4", _ARRAY_BUFFER, normalized=True)
        indices = buf.add(
            np.asarray(m.faces, np.uint32).ravel(), _UNSIGNED_INT, "SCALAR", _ELEMENT_ARRAY_BUFFER
        )
        color = (1.0, 1.0, 1.0) if m.vertex_colors is not None else _meshes.color(m.name, m.meta)
        materials.append({
            "name": str(m.meta.get("role") or m.name),
            "pbrMetallicRoughness": {"baseColorFactor": [*color, 1.0], "metallicFactor": 0.1, "roughnessFactor": 0.7},
            "doubleSided": True,  # scans are open surfaces: their backs show through gaps
        })  # fmt: skip
        gl_meshes.append({"name": m.name, "primitives": [{"attributes": attributes, "indices": indices,
                                                          "material": len(materials) - 1, "mode": 4}]})  # fmt: skip
    binary = buf.bytes()
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": f"dtpipe {__version__}"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": gl_meshes,
        "materials": materials,
        "accessors": buf.accessors,
        "bufferViews": buf.views,
    }
    for name in ("meshes", "materials"):
        if not doc[name]:
            del doc[name]
    if extras:
        doc["scenes"][0]["extras"] = dict(extras)
    if binary:
        doc["buffers"] = [{"byteLength": len(binary)}]
    else:
        del doc["accessors"], doc["bufferViews"]
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
    text += b" " * ((-len(text)) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary:
        chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks
