"""Triangle meshes every viewer accepts: no degenerate or duplicate faces, unit normals everywhere.

`clean` repairs what meshing and decimation leave (faces with a repeated vertex, slivers under 10 nm
high, the
same triangle twice, back to back, whose normals cancel; vertices no face uses), `vertex_normals`
gives every vertex a unit normal, and `problems` is the one check every mesh passes before it is
exported or recorded (the engine runs it on every Mesh a stage returns).
"""

from __future__ import annotations

import colorsys
import re
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

# `clean` drops faces whose lowest height is under MIN_HEIGHT (m): slivers renderers see no normal
# of (higher slivers are left: dropping them would open cracks that decimation cannot close).
# `problems` reports those under FLAT, a tenth of it, so that what was clean stays clean after the
# nanometre rounding of the OBJ writer; float formats hold a mesh's coordinates exactly.
MIN_HEIGHT = 1e-8
FLAT = MIN_HEIGHT / 10
UNIT = 1e-3  # how far a normal's length may be from 1


def _areas2(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Twice each face's area vector: (m, 3) float64."""
    v = vertices.astype(np.float64)
    return np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])


def _duplicates(faces: np.ndarray) -> np.ndarray:
    """(m,) bool: faces whose three vertices an earlier face already has (in any order or winding)."""
    if not len(faces):
        return np.zeros(0, bool)
    key = np.sort(faces, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    dup = np.ones(len(faces), bool)
    dup[first] = False
    return dup


def _degenerate(vertices: np.ndarray, faces: np.ndarray, height: float = MIN_HEIGHT) -> np.ndarray:
    """(m,) bool: faces with a repeated vertex or lower than `height` (twice the area over the
    longest edge)."""
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    v = vertices.astype(np.float64)
    edges = np.stack([v[faces[:, (k + 1) % 3]] - v[faces[:, k]] for k in range(3)], axis=1)  # (m, 3, 3)
    longest = np.linalg.norm(edges, axis=2).max(axis=1, initial=0.0)
    twice_area = np.linalg.norm(_areas2(vertices, faces), axis=1)
    return repeated | ~(twice_area >= height * longest) | (longest == 0)


def clean(
    vertices: np.ndarray, faces: np.ndarray, *attributes: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray | None]]:
    """Drop degenerate and duplicate faces and the vertices no face uses.

    vertices : (n, 3); faces : (m, 3) int; attributes : per-vertex arrays (n, ...) or None, kept in step
    -> (vertices (n', 3), faces (m', 3) int32, attributes)
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    keep = ~_degenerate(np.asarray(vertices, np.float32), faces)  # as a Mesh will store them
    faces = faces[keep]
    faces = faces[~_duplicates(faces)]
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    attrs = [None if a is None else np.asarray(a)[used] for a in attributes]
    return np.asarray(vertices)[used], remap[faces].astype(np.int32), attrs


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3) float32. A vertex whose faces' normals cancel (a
    sliver folded back on itself) takes its largest face's normal; one that no face uses, +z."""
    fn = _areas2(vertices, faces)
    vn = np.zeros((len(vertices), 3))
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1)
    weak = norm <= 1e-12 * max(float(norm.max(initial=0.0)), 1e-30)
    if weak.any():
        size = np.linalg.norm(fn, axis=1)
        best = np.zeros(len(vertices))
        for k in range(3):
            np.maximum.at(best, faces[:, k], size)
        vn[weak] = (0.0, 0.0, 1.0)
        for k in range(3):
            idx = faces[:, k]
            hit = weak[idx] & (size == best[idx]) & (size > 0)
            vn[idx[hit]] = fn[hit]
        norm = np.linalg.norm(vn, axis=1)
    return (vn / np.where(norm > 0, norm, 1.0)[:, None]).astype(np.float32)


def problems(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None) -> list[str]:
    """What keeps a mesh from passing a validator (empty: nothing)."""
    out = []
    if len(vertices) and not np.isfinite(vertices).all():
        out.append(f"{int((~np.isfinite(vertices)).any(axis=1).sum())} vertices not finite")
    if len(faces):
        if deg := int(_degenerate(vertices, faces, FLAT).sum()):
            out.append(f"{deg} degenerate faces")
        if dup := int(_duplicates(faces).sum()):
            out.append(f"{dup} duplicate faces")
    if normals is not None and len(normals):
        off = np.abs(np.linalg.norm(normals.astype(np.float64), axis=1) - 1.0) > UNIT
        if off.any():
            out.append(f"{int(off.sum())} normals not of unit length")
    return out


def scan_colors(
    colors: np.ndarray | None, intensity: np.ndarray | None, limits: Any = None
) -> np.ndarray | None:
    """What a scan looks like at each point, (n, 3) uint8 sRGB: its colour, else its intensity as grey
    (`limits` (lo, hi) map to black and white, by default the 1st and 99th percentiles); None when
    the scan has neither."""
    if colors is not None:
        return np.asarray(colors, np.uint8)
    if intensity is None or not len(intensity):
        return None
    i = np.nan_to_num(np.asarray(intensity, np.float64))
    lo, hi = (float(x) for x in limits) if limits is not None else np.percentile(i, [1, 99])
    grey = np.clip((i - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    return np.repeat(np.rint(255 * grey).astype(np.uint8)[:, None], 3, axis=1)


ROLE_COLORS = {  # linear RGB: what a plant engineer expects of each surface
    "floor": (0.42, 0.42, 0.40),
    "wall": (0.78, 0.76, 0.72),
    "ceiling": (0.86, 0.86, 0.88),
}


def color(name: str, meta: Mapping[str, Any]) -> tuple[float, float, float]:
    """A mesh's base colour in every format (linear RGB): by its structure role, else a hue of its
    own: golden-angle steps of the number its name ends with (object_07), so that objects numbered
    in turn differ, or of a checksum of its name. The same in the GLB, the USD and the record."""
    role = meta.get("role")
    if role in ROLE_COLORS:
        return ROLE_COLORS[role]
    digits = re.search(r"(\d+)$", name)
    index = int(digits[1]) if digits else zlib.crc32(name.encode())
    r, g, b = colorsys.hsv_to_rgb((0.08 + 0.618034 * index) % 1.0, 0.55, 0.85)
    return (round(r, 4), round(g, 4), round(b, 4))
