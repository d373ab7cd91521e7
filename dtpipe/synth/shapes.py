"""Procedural factory equipment as closed triangle meshes.

Every generator is ``make_<kind>(rng) -> Part``: seeded random size and proportions, metres, Z up,
the object's base on z=0 and its xy bounding box centred on x=y=0. A part is a concatenation of
closed, outward-oriented primitives (boxes and surfaces of revolution) that may touch or overlap;
there are no boolean operations, so each component is watertight but the union is not merged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]  # vertices (n, 3) float64, faces (m, 3) int32


@dataclass(frozen=True, eq=False)
class Part:
    """One piece of equipment in its own frame.

    kind : generator name (a key of `KINDS`) or a caller's label for a loaded CAD mesh
    vertices : (n, 3) float64, metres, base on z=0, xy bounding box centred on the origin
    faces : (m, 3) int32, counter-clockwise seen from outside
    """

    kind: str
    vertices: np.ndarray
    faces: np.ndarray


# --- primitives -------------------------------------------------------------------------------

# Unit-cube corners (index bit 0 -> x, bit 1 -> y, bit 2 -> z) and its 12 outward triangles.
_CUBE_V = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float) - 0.5
_CUBE_F = np.array(
    [[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6],  # z- , z+
     [0, 1, 5], [0, 5, 4], [2, 6, 7], [2, 7, 3],  # y- , y+
     [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]],  # x- , x+
    np.int32,
)  # fmt: skip


def transform(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points (n, 3) -> (n, 3)."""
    return v @ T[:3, :3].T + T[:3, 3]


def pose(yaw: float = 0.0, pitch: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) transform: rotate by `pitch` about Y, then `yaw` about Z, then translate by `t`."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    T = np.eye(4)
    T[:3, :3] = rz @ ry
    T[:3, 3] = t
    return T


def box(size, center=(0.0, 0.0, 0.0), T: np.ndarray | None = None) -> Mesh:
    """Axis-aligned box of `size` (sx, sy, sz) centred on `center`, then moved by `T` if given."""
    v = _CUBE_V * np.asarray(size, float) + np.asarray(center, float)
    return (transform(T, v) if T is not None else v), _CUBE_F.copy()


def revolve(profile, segments: int = 24, T: np.ndarray | None = None) -> Mesh:
    """Closed surface of revolution about +Z.

    profile : (k, 2) of (radius, z), from the bottom pole (radius 0) up to the top pole (radius 0).
    """
    prof = np.asarray(profile, float)
    if prof[0, 0] != 0 or prof[-1, 0] != 0 or len(prof) < 3:
        raise ValueError(f"revolve profile must start and end on the axis (radius 0), got {prof.tolist()}")
    rings = prof[1:-1]
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring_v = np.stack(
        [np.outer(rings[:, 0], np.cos(a)), np.outer(rings[:, 0], np.sin(a)),
         np.repeat(rings[:, 1:2], segments, axis=1)], axis=-1,
    ).reshape(-1, 3)  # fmt: skip
    v = np.vstack([[0, 0, prof[0, 1]], ring_v, [0, 0, prof[-1, 1]]])
    s, s1 = np.arange(segments), (np.arange(segments) + 1) % segments
    top = len(v) - 1
    faces = [np.stack([np.zeros(segments, int), 1 + s1, 1 + s], 1)]  # bottom fan, normal -z
    for k in range(len(rings) - 1):
        lo, hi = 1 + k * segments, 1 + (k + 1) * segments
        faces += [np.stack([lo + s, lo + s1, hi + s1], 1), np.stack([lo + s, hi + s1, hi + s], 1)]
    last = 1 + (len(rings) - 1) * segments
    faces.append(np.stack([last + s, last + s1, np.full(segments, top)], 1))  # top fan
    return (transform(T, v) if T is not None else v), np.vstack(faces).astype(np.int32)


def cylinder(radius: float, height: float, T: np.ndarray | None = None, segments: int = 24) -> Mesh:
    """Closed cylinder along local +Z from z=0 to z=height, moved by `T` if given."""
    return revolve([(0, 0), (radius, 0), (radius, height), (0, height)], segments, T)


def concat(meshes: list[Mesh]) -> Mesh:
    """Concatenate meshes without merging vertices."""
    offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
    v = np.vstack([m[0] for m in meshes])
    f = np.vstack([m[1] + o for m, o in zip(meshes, offsets, strict=True)]).astype(np.int32)
    return v, f


def _part(kind: str, meshes: list[Mesh]) -> Part:
    """Concatenate, then put the base on z=0 and centre the xy bounding box on the origin."""
    v, f = concat(meshes)
    lo, hi = v.min(0), v.max(0)
    v = v - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
    return Part(kind, v, f)


# --- generators -------------------------------------------------------------------------------


def make_machine_tool(rng: np.random.Generator) -> Part:
    """Milling-centre-like block: body box, spindle-housing head box on top, control panel box."""
    w, d, h = rng.uniform(1.2, 2.4), rng.uniform(0.8, 1.8), rng.uniform(1.0, 2.0)
    hw, hd, hh = w * rng.uniform(0.25, 0.45), d * rng.uniform(0.4, 0.7), rng.uniform(0.4, 0.8)
    hx = rng.uniform(-(w - hw) / 2, (w - hw) / 2)
    pw, pd, ph = rng.uniform(0.4, 0.6), rng.uniform(0.15, 0.3), rng.uniform(1.3, 1.8)
    return _part("machine_tool", [
        box((w, d, h), (0, 0, h / 2)),
        box((hw, hd, hh), (hx, 0, h + hh / 2)),
        box((pw, pd, ph), (w / 2 + pw / 2, -d / 2 + pd / 2, ph / 2)),  # panel beside the body, front-flush
    ])  # fmt: skip


def make_cabinet(rng: np.random.Generator) -> Part:
    """Steel cabinet: a box with 1-3 door panels standing 10-20 mm proud of the front (-y) face."""
    w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.4, 0.8), rng.uniform(1.0, 2.2)
    n_doors, gap, t = int(rng.integers(1, 4)), 0.01, rng.uniform(0.01, 0.02)
    dw = (w - 0.06 - gap * (n_doors - 1)) / n_doors
    meshes = [box((w, d, h), (0, 0, h / 2))]
    for i in range(n_doors):
        x = -w / 2 + 0.03 + dw / 2 + i * (dw + gap)
        meshes.append(box((dw, t + 0.005, h - 0.1), (x, -d / 2 - t / 2 + 0.0025, h / 2)))  # 5 mm overlap
    return _part("cabinet", meshes)


def make_table(rng: np.random.Generator) -> Part:
    """Workbench: a top slab on four square legs."""
    w, d, h = rng.uniform(1.0, 2.5), rng.uniform(0.6, 1.2), rng.uniform(0.7, 1.0)
    t, leg, inset = rng.uniform(0.04, 0.08), rng.uniform(0.05, 0.1), 0.05
    meshes = [box((w, d, t), (0, 0, h - t / 2))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (w / 2 - inset - leg / 2), sy * (d / 2 - inset - leg / 2), (h - t) / 2)
            meshes.append(box((leg, leg, h - t), c))
    return _part("table", meshes)


def make_shelving(rng: np.random.Generator) -> Part:
    """Pallet-style shelving: four uprights, 3-4 shelves, a few boxes standing on the shelves."""
    w, d, h = rng.uniform(1.0, 2.5), rng.uniform(0.4, 0.8), rng.uniform(1.5, 2.5)
    up, t, n = rng.uniform(0.05, 0.08), 0.03, int(rng.integers(3, 5))
    meshes = [
        box((up, up, h), (sx * (w - up) / 2, sy * (d - up) / 2, h / 2)) for sx in (-1, 1) for sy in (-1, 1)
    ]
    levels = np.linspace(0.1, h - t, n)
    clear = levels[1] - levels[0] - t
    for z in levels:
        meshes.append(box((w, d, t), (0, 0, z + t / 2)))
    for z in levels[:-1]:  # boxes on all but the top shelf, side by side along x
        x = -w / 2 + up
        for _ in range(int(rng.integers(0, 4))):
            bw, bd, bh = rng.uniform(0.2, 0.5), rng.uniform(0.2, d - 0.05), rng.uniform(0.15, 0.9) * clear
            if x + bw > w / 2 - up:
                break
            meshes.append(box((bw, bd, bh), (x + bw / 2, rng.uniform(-1, 1) * (d - bd) / 2, z + t + bh / 2)))
            x += bw + rng.uniform(0.02, 0.2)
    return _part("shelving", meshes)


def make_tank(rng: np.random.Generator) -> Part:
    """Vertical cylindrical tank with a domed or flat top, on 3-4 short legs."""
    r, hc, leg_h = rng.uniform(0.4, 1.1), rng.uniform(1.0, 2.4), rng.uniform(0.2, 0.5)
    dome = rng.uniform(0.2, 0.5) * r if rng.random() < 0.6 else 0.0
    z0, z1 = leg_h, leg_h + hc
    el = np.linspace(0, np.pi / 2, 7)[1:]  # elliptical cap profile, skipped for a flat top
    cap = [(r * np.cos(a), z1 + dome * np.sin(a)) for a in el[:-1]] if dome else []
    meshes = [revolve([(0, z0), (r, z0), (r, z1), *cap, (0, z1 + dome)], 32)]
    n_legs, leg = int(rng.integers(3, 5)), rng.uniform(0.06, 0.1)
    for a in np.linspace(0, 2 * np.pi, n_legs, endpoint=False) + rng.uniform(0, np.pi):
        rl = r - leg  # legs just inside the shell so they carry it
        meshes.append(box((leg, leg, leg_h + 0.02), (rl * np.cos(a), rl * np.sin(a), (leg_h + 0.02) / 2)))
    return _part("tank", meshes)


def make_pipe_rack(rng: np.random.Generator) -> Part:
    """2-5 horizontal pipes (along x) resting on the beams of two H-shaped supports."""
    length, width, zb = rng.uniform(2.0, 3.0), rng.uniform(0.6, 1.2), rng.uniform(1.0, 2.2)
    post, beam = rng.uniform(0.08, 0.15), rng.uniform(0.1, 0.15)
    meshes = []
    for x in (-1, 1):
        xs = x * (length / 2 - rng.uniform(0.2, 0.4))
        meshes += [box((post, post, zb), (xs, sy * (width - post) / 2, zb / 2)) for sy in (-1, 1)]
        meshes.append(box((post, width, beam), (xs, 0, zb + beam / 2)))
    inner = width - 2 * post
    n = min(int(rng.integers(2, 6)), int(inner / 0.1))  # room for pipes of >= 40 mm radius
    rmax = min(0.15, inner / (2 * n) - 0.005)
    ys = np.linspace(-1, 1, n) * (inner / 2 - rmax)
    for y in ys:
        r = rng.uniform(0.04, rmax)
        T = pose(pitch=np.pi / 2, t=(-length / 2, y, zb + beam + r))  # local +z -> world +x
        meshes.append(cylinder(r, length, T, 16))
    return _part("pipe_rack", meshes)


def make_robot(rng: np.random.Generator) -> Part:
    """Industrial arm at random joint angles: base cylinder, turret, upper arm, forearm, wrist, tool."""
    rb, hb = rng.uniform(0.25, 0.4), rng.uniform(0.3, 0.6)
    l1, l2, s = rng.uniform(0.6, 1.1), rng.uniform(0.5, 0.9), rng.uniform(0.12, 0.22)
    while True:  # resample poses that would dip below the floor
        q0 = rng.uniform(-np.pi, np.pi)  # turret yaw
        q1 = rng.uniform(-np.pi / 3, np.pi / 3)  # upper-arm pitch from vertical
        q2 = q1 + rng.uniform(np.pi / 6, 2 * np.pi / 3)  # forearm pitch from vertical
        shoulder = np.array([0, 0, hb + 0.2])
        elbow = shoulder + l1 * np.array([np.cos(q0) * np.sin(q1), np.sin(q0) * np.sin(q1), np.cos(q1)])
        d2 = np.array([np.cos(q0) * np.sin(q2), np.sin(q0) * np.sin(q2), np.cos(q2)])
        wrist = elbow + l2 * d2
        if wrist[2] > 0.35:
            break
    meshes = [
        cylinder(rb, hb),
        cylinder(rb * 0.7, 0.25, pose(t=(0, 0, hb - 0.05)), 20),  # turret
        box((s, s, l1), (0, 0, l1 / 2), pose(q0, q1, shoulder)),  # upper arm along its local z
        cylinder(s * 0.4, l2, pose(q0, q2, elbow), 16),  # forearm
        box((s * 1.2, s * 1.2, s * 1.2), T=pose(q0, q1, elbow)),  # elbow housing
        box((0.12, 0.12, 0.15), T=pose(q0, q2, wrist)),  # wrist flange / tool
    ]
    return _part("robot", meshes)


def make_conveyor(rng: np.random.Generator) -> Part:
    """Belt conveyor: a long belt bed (along x) with a roller at each end, on pairs of legs."""
    length, width, top = rng.uniform(1.5, 6.0), rng.uniform(0.4, 1.0), rng.uniform(0.7, 1.0)
    bed, roller, leg = rng.uniform(0.1, 0.2), rng.uniform(0.05, 0.09), rng.uniform(0.04, 0.08)
    meshes = [box((length - 2 * roller, width, bed), (0, 0, top - bed / 2))]
    for x in (-1, 1):  # rollers across the belt (local z -> world y)
        meshes.append(cylinder(roller, width, _across(x * (length / 2 - roller), -width / 2, top - roller), 16))
    pairs = max(2, int(np.ceil(length / rng.uniform(1.2, 2.0))) + 1)
    for x in np.linspace(-1, 1, pairs) * (length / 2 - roller - leg):
        meshes += [box((leg, leg, top - bed), (x, sy * (width - leg) / 2, (top - bed) / 2)) for sy in (-1, 1)]
    if rng.random() < 0.5:  # side rails above the belt
        rail = rng.uniform(0.05, 0.12)
        meshes += [box((length - 2 * roller, 0.02, rail), (0, sy * (width / 2 + 0.01), top + rail / 2)) for sy in (-1, 1)]
    return _part("conveyor", meshes)


def make_cart(rng: np.random.Generator) -> Part:
    """Platform trolley: a low deck on four wheels, a push handle rising from one end."""
    w, d, deck = rng.uniform(0.8, 1.6), rng.uniform(0.5, 0.9), rng.uniform(0.04, 0.08)
    wheel = rng.uniform(0.06, 0.12)
    z = 2 * wheel + rng.uniform(0.0, 0.15)
    meshes = [box((w, d, deck), (0, 0, z + deck / 2))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (w / 2 - wheel * 1.5), sy * (d / 2 - 0.05))
            meshes.append(cylinder(wheel, 0.04, _across(c[0], c[1] - 0.02, wheel), 12))
            meshes.append(box((0.03, 0.03, z - wheel), (c[0], c[1], wheel + (z - wheel) / 2)))
    hh, tube = rng.uniform(0.7, 1.0), 0.03
    x = w / 2 - tube / 2
    meshes += [box((tube, tube, hh), (x, sy * (d / 2 - tube), z + deck + hh / 2)) for sy in (-1, 1)]
    meshes.append(cylinder(tube / 2, d, _across(x, -d / 2, z + deck + hh - tube / 2), 10))
    if rng.random() < 0.5:  # a load on the deck
        bw, bd, bh = rng.uniform(0.3, 0.8) * w, rng.uniform(0.5, 0.9) * d, rng.uniform(0.2, 0.6)
        meshes.append(box((bw, bd, bh), (-w / 2 + bw / 2 + 0.02, 0, z + deck + bh / 2)))
    return _part("cart", meshes)


def make_bin(rng: np.random.Generator) -> Part:
    """Open-top bin or tote: a floor and four walls, on feet or standing on its floor."""
    w, d, h = rng.uniform(0.4, 1.2), rng.uniform(0.3, 1.0), rng.uniform(0.3, 0.9)
    t, feet = rng.uniform(0.01, 0.04), rng.uniform(0.05, 0.15) if rng.random() < 0.5 else 0.0
    meshes = [box((w, d, t), (0, 0, feet + t / 2))]
    meshes += [box((w, t, h), (0, sy * (d - t) / 2, feet + h / 2)) for sy in (-1, 1)]
    meshes += [box((t, d - 2 * t, h), (sx * (w - t) / 2, 0, feet + h / 2)) for sx in (-1, 1)]
    if feet:
        meshes += [box((0.05, 0.05, feet), (sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), feet / 2))
                   for sx in (-1, 1) for sy in (-1, 1)]  # fmt: skip
    return _part("bin", meshes)


def _across(x: float, y0: float, z: float) -> np.ndarray:
    """Pose of a cylinder lying across: its axis along world +y from (x, y0, z)."""
    return pose(np.pi / 2, np.pi / 2, (x, y0, z))  # local +z -> +x (pitch), then +x -> +y (yaw)


KINDS: dict[str, Callable[[np.random.Generator], Part]] = {
    "machine_tool": make_machine_tool,
    "cabinet": make_cabinet,
    "table": make_table,
    "shelving": make_shelving,
    "tank": make_tank,
    "pipe_rack": make_pipe_rack,
    "robot": make_robot,
}

# Equipment `dtpipe synth objects` and `dtpipe synth scene --kinds` can also make, for the equipment
# classifier; left out of KINDS so that the seeded scenes and data sets stay as they are.
MORE_KINDS: dict[str, Callable[[np.random.Generator], Part]] = {
    "conveyor": make_conveyor,
    "cart": make_cart,
    "bin": make_bin,
}
ALL_KINDS = {**KINDS, **MORE_KINDS}
