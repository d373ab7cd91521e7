"""A synthetic scene's true surface, sampled and split into what its scanners saw and what they missed.

`dtpipe eval run` scores a twin's coverage on these samples (`dtpipe.coverage`), so that the
surface a scan already holds (*seen*) and the surface only completion can supply (*hidden*) are
measured apart.

A sample is **seen** when at least one station (or mobile frame) of `truth.json` could have
returned it:

- it lies in the scanner's elevation band and between its minimum and maximum range (the truth's
  "scanner" entry, in the sensor's own frame);
- the segment from the scanner to it crosses no true surface of the scene (equipment, floor,
  walls) more than `TOLERANCE` before it;
- the ray meets the surface at an incidence below the noise model's grazing cutoff
  (`noise.grazing_dropout_deg`: steeper rays return nothing).

Everything else is **hidden**. Samples are drawn uniformly by area, seeded, at `density` per m^2
(at least `min_samples` and at most `max_samples` a surface), so shares of samples are shares of
area. What counts as surface:

- equipment: each object's *outer* surface (`synth.objects.outer_surface`): what some viewpoint
  outside it sees, so the hidden interior faces of CAD exports and the face it stands on are not
  surface;
- structure: the faces that bound the room's interior (the floor's top, each wall's inner face,
  a ceiling's underside), less the floor under the equipment (where an object's base stands
  within `CONTACT` of it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

TOLERANCE = 0.003  # m: a hit this close before the sample is the sample's own surface
CONTACT = 0.02  # m: floor under an object's base nearer than this is not surface
OBJECT_DENSITY = 2500.0  # samples per m^2 (2 cm apart)
STRUCTURE_DENSITY = 400.0  # samples per m^2 (5 cm apart)


@dataclass(frozen=True, eq=False)
class Surface:
    """Samples of one true surface in the truth's world frame.

    id, cls : the truth's object id and class ("floor", "wall", "ceiling" for structure)
    kind : "object" or "structure"
    points : (n, 3) float64; seen : (n,) bool
    area : m^2 of the surface the samples stand for (each sample weighs area / n)
    """

    id: str
    cls: str
    kind: str
    points: np.ndarray
    seen: np.ndarray
    area: float


def load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (v, 3) float64 and faces (f, 3) int64 of a mesh file, as written."""
    import trimesh

    m = trimesh.load(path, force="mesh", process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def raycaster(meshes: list[tuple[np.ndarray, np.ndarray]]):
    """One open3d RaycastingScene over every (vertices, faces) mesh."""
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    for v, f in meshes:
        if len(f):
            rc.add_triangles(
                o3d.core.Tensor(np.asarray(v, np.float32)), o3d.core.Tensor(np.asarray(f, np.uint32))
            )
    return rc


def distance(points: np.ndarray, rc) -> np.ndarray:
    """(n,) unsigned distance from each point (n, 3) to the nearest triangle of `raycaster` `rc`, metres."""
    import open3d as o3d

    if not len(points):
        return np.zeros(0)
    return rc.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


def mesh_area(v: np.ndarray, f: np.ndarray) -> float:
    """Surface area of a triangle mesh (vertices (v, 3), faces (f, 3)), m^2."""
    t = np.asarray(v, np.float64)[np.asarray(f)]
    return float(np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum() / 2)


def _count(area: float, density: float, lo: int, hi: int) -> int:
    return int(np.clip(round(area * density), lo, hi))


def _sample_triangles(v: np.ndarray, f: np.ndarray, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """n points (n, 3) uniform by area on the mesh and their triangles' outward unit normals (n, 3)
    (as wound: counter-clockwise seen from outside)."""
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    cum = np.cumsum(area2)
    t = np.minimum(np.searchsorted(cum, rng.random(n) * cum[-1], side="right"), len(f) - 1)
    su, w = np.sqrt(rng.random(n)), rng.random(n)
    p = tri[t, 0] * (1 - su)[:, None] + tri[t, 1] * (su * (1 - w))[:, None] + tri[t, 2] * (su * w)[:, None]
    return p, cross[t] / np.maximum(area2[t], 1e-30)[:, None]


def _room_faces(v, f, bounds: np.ndarray, rng, density: float, lo: int, hi: int):
    """Samples (n, 3), normals (n, 3) and area of the faces of one structure mesh that bound the room:
    facing the interior box's centre and inside it (1 mm slack)."""
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre, slack = bounds.mean(0), 1e-3
    # a face bounds the room when it faces the centre and its plane crosses the interior box
    normal = cross / np.maximum(np.linalg.norm(cross, axis=1), 1e-30)[:, None]
    axis = np.abs(normal).argmax(1)
    level = tri[np.arange(len(f)), 0, axis]
    facing = np.einsum("ij,ij->i", normal, centre - tri[:, 0]) > 0
    crosses = (level >= bounds[0, axis] - slack) & (level <= bounds[1, axis] + slack)
    f = f[facing & crosses]
    if not len(f):
        return np.zeros((0, 3)), np.zeros((0, 3)), 0.0
    whole = mesh_area(v, f)
    m = 4 * _count(whole, density, lo, hi)
    p, n = _sample_triangles(v, f, m, rng)
    keep = np.all((p >= bounds[0] - slack) & (p <= bounds[1] + slack), axis=1)
    area = whole * keep.sum() / m
    idx = np.flatnonzero(keep)[: _count(area, density, lo, hi)]
    return p[idx], n[idx], area


def seen_from(
    points: np.ndarray, normals: np.ndarray, poses: np.ndarray, scanner: dict, noise: dict, rc
) -> np.ndarray:
    """Which samples (n, 3) with unit normals (n, 3) (either orientation) some scanner at `poses`
    (k, 4, 4) sensor -> world could have returned -> bool (n,); see the module docstring."""
    import open3d as o3d

    lo, hi = np.radians(scanner["v_fov_deg"])
    r_min, r_max = float(scanner["min_range"]), float(scanner["max_range"])
    cut = np.cos(np.radians(min(float(noise.get("grazing_dropout_deg", 90.0)), 90.0)))
    seen = np.zeros(len(points), bool)
    for pose in poses:
        todo = np.flatnonzero(~seen)
        if not len(todo):
            break
        origin = pose[:3, 3]
        d = points[todo] - origin
        r = np.linalg.norm(d, axis=1)
        u = d / np.maximum(r, 1e-12)[:, None]
        el = np.arcsin(np.clip(u @ pose[:3, 2], -1, 1))  # elevation above the sensor's xy plane
        ok = (el >= lo - 1e-9) & (el <= hi + 1e-9) & (r >= r_min) & (r <= r_max)
        ok &= np.abs(np.einsum("ij,ij->i", u, normals[todo])) > cut
        idx = np.flatnonzero(ok)
        if not len(idx):
            continue
        rays = np.concatenate([np.broadcast_to(origin, (len(idx), 3)), u[idx]], 1).astype(np.float32)
        t_hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen[todo[idx[t_hit >= r[idx] - TOLERANCE]]] = True
    return seen


def true_surfaces(
    truth: dict,
    root: Path,
    object_density: float = OBJECT_DENSITY,
    structure_density: float = STRUCTURE_DENSITY,
    min_samples: int = 2000,
    max_samples: int = 40_000,
    seed: int = 0,
) -> tuple[list[Surface], list[tuple[np.ndarray, np.ndarray]]]:
    """Every object's and structure surface's samples, split seen / hidden, and the true meshes
    (vertices (v, 3), faces (f, 3)) in the world frame, objects first then structure.

    truth : `truth.json` as read by `dataset.read_truth`; root : the folder it is in.
    """
    from dtpipe.synth.objects import outer_surface
    from dtpipe.synth.shapes import Part

    objects = [load_mesh(root / o["mesh"]) for o in truth["objects"]]
    structure = [load_mesh(root / s["mesh"]) for s in truth["room"]["structure"]]
    rc = raycaster(objects + structure)
    poses = np.asarray([s["pose"] for s in truth["stations"]], np.float64).reshape(-1, 4, 4)
    scanner, noise = truth["scanner"], truth.get("noise", {})
    out = []
    for k, (o, (v, f)) in enumerate(zip(truth["objects"], objects, strict=True)):
        rng = np.random.default_rng([seed, k])
        part = Part(o["class"], v, f)
        # the outer area is known only once sampled: a first draw measures it, a second is sized by it
        p, nrm, area = outer_surface(part, min_samples, rng, name=o["id"])
        n = _count(area, object_density, min_samples, max_samples)
        if n > min_samples:
            p, nrm, area = outer_surface(part, n, rng, name=o["id"])
        out.append(
            Surface(o["id"], o["class"], "object", p, seen_from(p, nrm, poses, scanner, noise, rc), area)
        )
    bounds = np.asarray(truth["room"]["bounds"], np.float64)
    under = raycaster(objects)
    for k, (s, (v, f)) in enumerate(zip(truth["room"]["structure"], structure, strict=True)):
        rng = np.random.default_rng([seed, 10_000 + k])
        p, nrm, area = _room_faces(v, f, bounds, rng, structure_density, min_samples, 20 * max_samples)
        if s["class"] == "floor" and objects and len(p):
            import open3d as o3d

            start = p - [0, 0, CONTACT / 2]
            rays = np.concatenate([start, np.broadcast_to([0.0, 0.0, 1.0], start.shape)], 1).astype(
                np.float32
            )
            covered = under.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() < CONTACT
            area *= 1 - covered.mean()
            p, nrm = p[~covered], nrm[~covered]
        if len(p):
            out.append(
                Surface(
                    s["id"], s["class"], "structure", p, seen_from(p, nrm, poses, scanner, noise, rc), area
                )
            )
    return out, objects + structure
