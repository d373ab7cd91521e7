"""Simplify a mesh with quadric edge collapse (fast-simplification), keeping open borders by default.

Give `target_reduction` (the fraction of triangles to remove) or `target_triangles`. Scan meshes are
open, and collapsing border edges lets their outline shrink, so `preserve_border` is on by default.
Vertex colours follow: each kept vertex takes the colour of the nearest vertex of the input.
"""

from __future__ import annotations

import logging

import numpy as np
from pydantic import Field

from dtpipe import meshes
from dtpipe.artifacts import Mesh
from dtpipe.stage import In, StageConfig

VERSION = 4
TAKES = (In(Mesh, "mesh"),)
GIVES = Mesh

log = logging.getLogger(__name__)


class Config(StageConfig):
    target_reduction: float = Field(
        0.9, ge=0, lt=1, description="Fraction of triangles to remove (ignored when target_triangles is set)."
    )
    target_triangles: int | None = Field(None, ge=4, description="Aim for this many triangles instead.")
    preserve_border: bool = Field(
        True, description="Never collapse edges on an open border (keeps scan outlines)."
    )
    aggressiveness: float = Field(
        7.0, ge=0, le=10, description="Higher is faster and coarser; low values may miss the target."
    )


def run(inputs: tuple[Mesh], config: Config) -> Mesh:
    (mesh,) = inputs
    import fast_simplification

    m = len(mesh.faces)
    if m == 0:
        return mesh
    if config.target_triangles is not None:
        if config.target_triangles >= m:
            log.info("%s: %d triangles, already at or below target %d", mesh.name, m, config.target_triangles)
            return mesh
        kw = {"target_count": config.target_triangles}
    else:
        kw = {"target_reduction": config.target_reduction}
    v, f = fast_simplification.simplify(
        mesh.vertices.astype(np.float64),
        mesh.faces.astype(np.int32),
        agg=config.aggressiveness,
        preserve_border=config.preserve_border,
        **kw,
    )
    target = (
        config.target_triangles
        if config.target_triangles is not None
        else round(m * (1 - config.target_reduction))
    )
    if len(f) > 1.1 * target:
        why = " (border edges are kept: preserve_border)" if config.preserve_border else ""
        log.warning("%s: %d -> %d triangles, short of the target %d%s", mesh.name, m, len(f), target, why)
    else:
        log.info("%s: %d -> %d triangles", mesh.name, m, len(f))
    v, f, _ = meshes.clean(v, f)  # quadric collapse leaves slivers and back-to-back twins
    colors = None
    if mesh.vertex_colors is not None and len(v):
        from dtpipe.stages import _o3d

        colors = mesh.vertex_colors[_o3d.nearest(mesh.vertices, v)]
    return mesh.replace(vertices=v, faces=f, vertex_normals=meshes.vertex_normals(v, f), vertex_colors=colors)
