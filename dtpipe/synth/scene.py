"""Procedural workshops: equipment placed on a floor inside 2-4 walls, and scanner stations.

World frame: metres, Z up, the floor's top at z=0, the room interior spanning
``[-sx/2, sx/2] x [-sy/2, sy/2]`` for ``size=(sx, sy)``. Walls stand just outside the interior.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dtpipe.synth.shapes import ALL_KINDS, KINDS, Part, box, pose, transform

WALL_THICKNESS = 0.2  # m
FLOOR_THICKNESS = 0.2  # m, the slab's top is z=0


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One mesh in the scene, already in the world frame.

    id : unique name, e.g. ``"tank_03"``, ``"floor"``, ``"wall_ymax"``
    cls : class label: a `shapes.KINDS` key, a caller's mesh kind, ``"floor"`` or ``"wall"``
    vertices : (n, 3) float64 world coordinates
    faces : (m, 3) int32
    pose : (4, 4) float64 object -> world (yaw about Z, then translation)
    reflectivity : 0..1, scales the scanner's intensity
    """

    id: str
    cls: str
    vertices: np.ndarray
    faces: np.ndarray
    pose: np.ndarray
    reflectivity: float = 0.5

    def footprint(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Oriented xy footprint: centre (2,), rotation (2, 2) local->world, half extents (2,)."""
        local = (self.vertices - self.pose[:3, 3]) @ self.pose[:3, :3]
        lo, hi = local.min(0), local.max(0)
        centre = transform(self.pose, ((lo + hi) / 2)[None])[0, :2]
        return centre, self.pose[:2, :2].copy(), (hi - lo)[:2] / 2


@dataclass(frozen=True, eq=False)
class Scene:
    """objects : the equipment (what `scan` labels 0..n-1); structure : floor and walls;
    bounds : (2, 3) float64 room interior ``[[xmin, ymin, 0], [xmax, ymax, wall_height]]``."""

    objects: tuple[SceneObject, ...]
    structure: tuple[SceneObject, ...]
    bounds: np.ndarray


def overlaps(c1, r1, h1, c2, r2, h2) -> bool:
    """Separating-axis test for two oriented rectangles (centre, rotation, half extents)."""
    d = c2 - c1
    for axis in (*r1.T, *r2.T):
        p1 = np.abs(r1.T @ axis) @ h1
        p2 = np.abs(r2.T @ axis) @ h2
        if abs(d @ axis) >= p1 + p2:
            return False
    return True


def _normalised(part: Part) -> Part:
    """A caller's mesh with its base on z=0 and its xy bounding box centred, as `shapes` makes them."""
    v = np.asarray(part.vertices, np.float64)
    f = np.asarray(part.faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"mesh {part.kind!r}: expected vertices (n, 3) and faces (m, 3), "
                         f"got {v.shape} and {f.shape}")  # fmt: skip
    lo, hi = v.min(0), v.max(0)
    return Part(part.kind, v - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]], f.astype(np.int32))


def _structure(rng: np.random.Generator, sx: float, sy: float) -> tuple[tuple[SceneObject, ...], float]:
    """Floor slab under the whole room plus 2-4 walls on randomly chosen sides."""
    t, height = WALL_THICKNESS, rng.uniform(3.0, 5.0)
    eye = np.eye(4)
    v, f = box((sx + 2 * t, sy + 2 * t, FLOOR_THICKNESS), (0, 0, -FLOOR_THICKNESS / 2))
    out = [SceneObject("floor", "floor", v, f, eye, 0.35)]
    sides = {  # name: (size, centre)
        "wall_xmin": ((t, sy + 2 * t, height), (-(sx + t) / 2, 0, height / 2)),
        "wall_xmax": ((t, sy + 2 * t, height), ((sx + t) / 2, 0, height / 2)),
        "wall_ymin": ((sx + 2 * t, t, height), (0, -(sy + t) / 2, height / 2)),
        "wall_ymax": ((sx + 2 * t, t, height), (0, (sy + t) / 2, height / 2)),
    }
    chosen = sorted(rng.permutation(4)[: int(rng.integers(2, 5))])
    for i in chosen:
        name = list(sides)[i]
        v, f = box(*sides[name])
        out.append(SceneObject(name, "wall", v, f, eye, 0.6))
    return tuple(out), height


def make_workshop(
    seed: int,
    n_objects: int = 5,
    size: tuple[float, float] = (12.0, 8.0),
    kinds: Sequence[str] | None = None,
    meshes: Sequence[Part] = (),
    margin: float = 0.6,
    tries: int = 400,
    near_wall: int = 0,
    wall_gap: tuple[float, float] = (0.3, 0.7),
) -> Scene:
    """A random workshop, deterministic in `seed`.

    n_objects : number of procedural objects; object i is of kind ``kinds[i % len(kinds)]``, or of a
        random kind from `shapes.KINDS` when `kinds` is None
    size : (sx, sy) room interior in metres
    meshes : extra parts (e.g. CAD meshes loaded by the caller) placed after the procedural ones;
        each is re-based to z=0 and xy-centred, its `kind` becomes its `cls`
    margin : minimum free gap in metres between any two footprints and between a footprint and
        the walls, so a scanner can see between them
    tries : random (yaw, position) attempts per object before giving up
    near_wall : this many objects, chosen by the seed, stand square to a wall (chosen by the seed
        among the scene's walls) with a gap of `wall_gap` (min, max) metres between footprint and
        wall, as cabinets and machines along a workshop's walls do; they are placed first

    Objects get a random yaw and position on the floor; their oriented xy footprints never come
    closer than `margin`. Raises ValueError naming the object that did not fit.
    """
    sx, sy = map(float, size)
    if sx <= 0 or sy <= 0 or n_objects < 0 or margin < 0:
        raise ValueError(f"need size > 0, n_objects >= 0, margin >= 0; got {size}, {n_objects}, {margin}")
    unknown = sorted(set(kinds or ()) - set(ALL_KINDS))
    if unknown:
        raise ValueError(f"unknown kinds {unknown}; choose from {sorted(ALL_KINDS)}")
    if kinds is not None and len(kinds) == 0 and n_objects:
        raise ValueError("kinds is empty; pass None for random kinds or name at least one")
    rng = np.random.default_rng(seed)
    structure, height = _structure(rng, sx, sy)

    names = [
        kinds[i % len(kinds)] if kinds else list(KINDS)[rng.integers(len(KINDS))] for i in range(n_objects)
    ]
    parts = [ALL_KINDS[k](rng) for k in names] + [_normalised(m) for m in meshes]
    halves = [(p.vertices.max(0) - p.vertices.min(0))[:2] / 2 for p in parts]

    if not 0 <= near_wall <= len(parts) or not 0 <= wall_gap[0] <= wall_gap[1]:
        raise ValueError(f"need 0 <= near_wall <= {len(parts)} objects and 0 <= wall_gap[0] <= wall_gap[1]; "
                         f"got {near_wall}, {wall_gap}")  # fmt: skip
    walls = [o.id for o in structure if o.cls == "wall"]
    against: dict[int, str] = {}
    if near_wall:  # drawn only when asked, so scenes without it stay as they were
        for i in rng.choice(len(parts), near_wall, replace=False):
            against[int(i)] = walls[int(rng.integers(len(walls)))]
    order = sorted(range(len(parts)), key=lambda j: (j not in against, -np.prod(halves[j])))  # biggest first

    placed: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # expanded footprints
    poses: dict[int, np.ndarray] = {}
    for i in order:
        h = halves[i] + margin / 2
        for _ in range(tries):
            if i in against:
                yaw, c = _by_wall(rng, against[i], halves[i], sx, sy, margin, wall_gap)
            else:
                yaw = rng.uniform(0, 2 * np.pi)
            r = pose(yaw)[:2, :2]
            ext = np.abs(r) @ h  # world-axis half extents of the expanded footprint
            room = np.array([sx / 2, sy / 2]) - margin / 2 - ext  # centre may range over +-room
            if np.any(room < 0):
                continue
            if i not in against:
                c = rng.uniform(-room, room)
            if not any(overlaps(c, r, h, *p) for p in placed):
                placed.append((c, r, h))
                poses[i] = pose(yaw, t=(c[0], c[1], 0.0))
                break
        else:
            raise ValueError(
                f"could not place object {i} ({parts[i].kind}, footprint {2 * halves[i][0]:.2f} x "
                f"{2 * halves[i][1]:.2f} m) in a {sx} x {sy} m room with margin {margin} m after "
                f"{tries} tries ({len(placed)} of {len(parts)} placed); use a bigger size, fewer "
                f"objects or a smaller margin"
            )

    counts: dict[str, int] = {}
    objects = []
    for i, p in enumerate(parts):
        n = counts[p.kind] = counts.get(p.kind, -1) + 1
        objects.append(SceneObject(f"{p.kind}_{n:02d}", p.kind, transform(poses[i], p.vertices),
                                   p.faces.copy(), poses[i], float(rng.uniform(0.2, 0.9))))  # fmt: skip
    bounds = np.array([[-sx / 2, -sy / 2, 0.0], [sx / 2, sy / 2, height]])
    return Scene(tuple(objects), structure, bounds)


def _by_wall(rng, wall: str, half: np.ndarray, sx: float, sy: float, margin: float, gap: tuple[float, float]):
    """A yaw (a right angle, +-3 degrees) and an xy centre that put a footprint of half extents
    `half` (2,) `gap` metres (drawn) from the inner face of `wall` ("wall_xmin", ...)."""
    yaw = rng.integers(4) * np.pi / 2 + np.radians(rng.uniform(-3, 3))
    ext = np.abs(pose(yaw)[:2, :2]) @ half
    axis = 0 if wall in ("wall_xmin", "wall_xmax") else 1
    sign = -1.0 if wall.endswith("min") else 1.0
    c = np.empty(2)
    c[axis] = sign * ((sx, sy)[axis] / 2 - rng.uniform(*gap) - ext[axis])
    other = 1 - axis
    span = (sx, sy)[other] / 2 - margin / 2 - ext[other] - margin / 2
    c[other] = rng.uniform(-max(span, 0.0), max(span, 0.0))
    return yaw, c


def _rect_distance(p: np.ndarray, c: np.ndarray, r: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Distance from points (n, 2) to an oriented rectangle (0 inside)."""
    local = np.abs((p - c) @ r) - h
    return np.linalg.norm(np.maximum(local, 0), axis=1)


def stations_for(
    scene: Scene,
    k: int,
    seed: int,
    height: float = 1.5,
    clearance: float = 1.0,
    n_candidates: int = 1500,
) -> np.ndarray:
    """k scanner poses (k, 4, 4) float64, sensor -> world, spread so that together they see every side.

    Stations stand at `height` (+-0.1 m) in free floor space: at least `clearance` metres from every
    object footprint and 0.5 m from the room's edge, with a random yaw. They are chosen greedily
    from random candidates: each next station sees the most footprint sides (of 4 per object, with
    a 2D line-of-sight test against the other footprints) not yet seen, ties broken by distance to
    the stations already chosen, so once every side is seen the rest spread out.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    rng = np.random.default_rng(seed)
    lo, hi = scene.bounds[0, :2] + 0.5, scene.bounds[1, :2] - 0.5
    cand = rng.uniform(lo, hi, size=(8 * n_candidates, 2))
    rects = [o.footprint() for o in scene.objects]
    for rect in rects:
        cand = cand[_rect_distance(cand, *rect) > clearance]
    cand = cand[:n_candidates]
    if len(cand) < k:
        raise ValueError(f"only {len(cand)} free spots with {clearance} m clearance for {k} stations; "
                         "use fewer stations, a smaller clearance or a less crowded scene")  # fmt: skip

    # footprint sides: centre points and outward normals, (S, 2) each
    sc, sn = [], []
    for c, r, h in rects:
        for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
            n = sign * r[:, axis]
            sc.append(c + n * h[axis])
            sn.append(n)
    sc, sn = np.array(sc).reshape(-1, 2), np.array(sn).reshape(-1, 2)
    sees = (
        np.einsum("csd,sd->cs", cand[:, None] - sc[None], sn) > 0.2
        if len(sc)
        else np.zeros((len(cand), 0), bool)
    )
    f = np.linspace(0.05, 0.95, 12)[:, None]
    for c, r, h in rects:  # line of sight: sample each candidate->side segment, test against every footprint
        pts = cand[:, None, None] + f[None, None] * (sc[None, :, None] - cand[:, None, None])  # (C, S, 12, 2)
        inside = np.all(np.abs((pts - c) @ r) < h, axis=-1).any(-1)
        sees &= ~inside

    chosen: list[int] = []
    seen = np.zeros(len(sc), bool)
    diag = float(np.linalg.norm(hi - lo)) + 1e-9
    dmin = np.full(len(cand), diag)
    for _ in range(k):
        score = (sees & ~seen).sum(1) + dmin / diag  # a new side always beats spread
        score[chosen] = -1
        j = int(np.argmax(score))
        chosen.append(j)
        seen |= sees[j]
        dmin = np.minimum(dmin, np.linalg.norm(cand - cand[j], axis=1))

    out = np.empty((k, 4, 4))
    for i, j in enumerate(chosen):
        out[i] = pose(rng.uniform(0, 2 * np.pi), t=(*cand[j], height + rng.uniform(-0.1, 0.1)))
    return out
