"""Object-level partial/complete point-cloud pairs for learning completion (FMPNet).

    entries = make_pairs(out, [(name, part), ...], views=8, seed=0)
    write_index(out, entries, {"seed": 0, "n_points": 2048})

writes ``out/<object>/complete.npy`` and ``out/<object>/view_<k>.npy``, each ``(n_points, 3)``
float32. `write_index` writes ``out/index.json``; `make_pairs` does not, so a caller can pool
several calls into one index.

Conventions
-----------
- Both clouds are in the object's own frame, as its `shapes.Part`: metres, Z up, base on z=0, xy
  bounding box centred on the origin. Partial and complete therefore align as stored; nothing is
  normalised (the consumer normalises, as P2C / 3D-EPN loaders expect data "as shipped").
- Same inputs and seed give byte-identical files. Object ``i`` (its position in `sources`) draws
  its complete cloud from ``SeedSequence(seed, spawn_key=(i, 0))`` and view ``k`` from
  ``SeedSequence(seed, spawn_key=(i, 1 + k))``. An object's files therefore depend only on its own
  part, index and the arguments, not on the other objects, and `object_pairs` can produce one
  object's files alone (for an executor that spreads objects over processes).

Complete cloud (computed once per object)
-----------------------------------------
Points are drawn uniformly by area over the triangles and kept only if they lie on the *outer*
surface: visible, along an unobstructed segment, from at least one of `VIEWPOINTS` (128)
viewpoints spread evenly (Fibonacci) over a sphere of radius ``half-diagonal + 2 m`` around the
bounding-box centre, restricted to positions at or above the floor (z >= 0). Visibility is an
open3d ``RaycastingScene.test_occlusions`` query from the point, lifted 0.2 mm off its triangle
towards the viewpoint (so triangle orientation does not matter), to the viewpoint. Hidden
interior faces and coincident or interpenetrating parts of CAD exports therefore contribute
nothing, and neither does the face the object stands on (no viewpoint below the floor sees it).
Sampling is rejection sampling by **seeded random choice**, not farthest-point sampling: the
first `n_points` kept samples, in draw order, are independent and exactly uniform over the outer
surface area (the paper downsamples by random sampling too). Noise-free.

Partial views
-------------
Each view is one scan of a small scene in a "workshop" frame: the object at the origin with a
random yaw, a floor slab, and up to `neighbours` random procedural objects (`shapes.KINDS`, random
yaw). The station stands at a random azimuth, a horizontal distance `distance` (1.5-5 m) from the
object's footprint and a height `height` (0.5-2 m), with no rotation. It is drawn from its own
random stream before the neighbours, so a view's station does not depend on `neighbours`. The
neighbours are then placed around it: footprints never overlapping and at least 0.3 m apart,
none within 0.5 m of the station, and none whose bounding box crosses the line of sight from the
station to the object's bounding-box centre. Each neighbour is tried, with probability 1/2,
between the station and the object, off to one side so that it hides 10-90 % of one half of the
object's view; otherwise anywhere 0.3-2.5 m from the object. A neighbour that fits nowhere in
40 tries is left out. With ``neighbours=2``, about 40 % of the views lose more than 5 % of their
points to occlusion, and 20 % lose more than a fifth.

The scan is `scanner.scan`, unchanged, with a `scanner.TLS` (min range 0.1 m, max range 100 m)
whose elevation band spans the object's bounding box (+0.5 degree). Its square angular step comes
from a 64 x 64 ray pre-cast of the object alone, chosen so that the object gets about
``oversample * n_points`` hits (3x by default). The step is capped at 1 degree and coarsened when
a scan would exceed `MAX_RAYS` rays; that happens only for objects a few degrees wide, because the
scanner always sweeps 360 degrees. The step does not depend on the neighbours, so with the same
station they can only remove points. The scanner's whole noise model applies (`scanner.Noise`:
range noise, grazing dropout, mixed pixels, outliers); `noise=Noise.ideal()` gives exact hits.
Only points labelled as the object are kept, so mixed pixels (-3) and outliers (-2) are dropped;
the rest are moved into the object's frame. A view with fewer than `min_visible` (64) object
points is retried from a new station with new neighbours. After `attempts` (20) stations,
ValueError names the object and the view.

Resampling to `n_points` uses seeded random choice: without replacement when there are enough
points, otherwise every point once plus randomly chosen exact (noise-free) duplicates. The index
records the raw count as ``visible_points``.

Not modelled: walls, objects touching each other, beam divergence and spot size, colour.

Speed
-----
Nearly all the time is spent in `scan`: the cast plus the noise model over every ray of the
360 degree sweep, of which the object gets about 2 %; an object a few degrees wide hits the
`MAX_RAYS` cap and takes longest. docs/synthetic-data.md (Speed) gives the timings.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from dtpipe.synth.scanner import TLS, Noise, scan
from dtpipe.synth.scene import FLOOR_THICKNESS, Scene, SceneObject, overlaps
from dtpipe.synth.shapes import KINDS, Part, box, pose, transform

FORMAT = 1  # index.json "format"
VIEWPOINTS = 128  # viewpoints of the outer-surface visibility test
LIFT = 2e-4  # m: a visibility ray starts this far off its triangle, on the viewpoint's side
MAX_RAYS = 2_000_000  # per partial scan (one scanner cast chunk)
MAX_STEP_DEG = 1.0  # coarsest scan step
NEIGHBOUR_GAP = (0.3, 2.5)  # m between a neighbour's footprint and the object's
SENSOR_CLEARANCE = 0.5  # m from a station to any neighbour's footprint
NEIGHBOUR_FACING = 0.5  # probability that a neighbour is placed on the station's side of the object
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")


@dataclass(frozen=True)
class ViewSpec:
    """How each partial view is scanned (see the module docstring); `make_pairs` and `object_pairs`
    take one as `spec`, or its fields as keywords.

    noise : the scanner's noise model, default `Noise()`; `Noise.ideal()` for exact hits
    distance : station's horizontal distance from the object's footprint, metres (min, max)
    height : station height above the floor, metres (min, max)
    oversample : target object hits per scan, as a multiple of n_points
    min_visible, attempts : a view needs this many object points, trying at most this many stations
    """

    noise: Noise | None = None
    distance: tuple[float, float] = (1.5, 5.0)
    height: tuple[float, float] = (0.5, 2.0)
    oversample: float = 3.0
    min_visible: int = 64
    attempts: int = 20


def _spec_of(spec: ViewSpec | None, options: Mapping[str, Any]) -> ViewSpec:
    """`spec` (default: all defaults) with the fields in `options` changed."""
    return replace(spec or ViewSpec(), **options)


# --- the object ---------------------------------------------------------------------------------


class _Target:
    """A part prepared once: its triangles, a ray-casting scene in its own frame, its bounds."""

    def __init__(self, name: str, part: Part):
        import open3d as o3d

        v = np.asarray(part.vertices, np.float64)
        f = np.asarray(part.faces, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"object {name!r}: expected vertices (n, 3) and faces (m >= 1, 3), "
                             f"got {v.shape} and {f.shape}")  # fmt: skip
        if not np.all(np.isfinite(v)) or f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"object {name!r}: non-finite vertices or face indices outside 0..{len(v) - 1}")
        if v[:, 2].min() < -1e-3:
            raise ValueError(f"object {name!r}: reaches z = {v[:, 2].min():.4f} m, below the floor at z = 0; "
                             "re-base it (shapes and library parts stand on z = 0)")  # fmt: skip
        tri = v[f]  # (m, 3, 3)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        keep = area2 > 1e-12
        if not keep.any():
            raise ValueError(f"object {name!r}: all {len(f)} triangles are degenerate (zero area)")
        self.name, self.part = name, part
        self.tri, self.normal = tri[keep], cross[keep] / area2[keep, None]
        self.cum_area = np.cumsum(area2[keep])
        self.lo, self.hi = v.min(0), v.max(0)
        self.centre = (self.lo + self.hi) / 2
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))

    def sample(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """n points uniform by area (n, 3) float64 and their triangle indices (n,)."""
        t = np.searchsorted(self.cum_area, rng.random(n) * self.cum_area[-1], side="right")
        t = np.minimum(t, len(self.cum_area) - 1)
        u, w = rng.random(n), rng.random(n)
        su = np.sqrt(u)
        a, b, c = self.tri[t, 0], self.tri[t, 1], self.tri[t, 2]
        p = a * (1 - su)[:, None] + b * (su * (1 - w))[:, None] + c * (su * w)[:, None]
        return p, t

    def viewpoints(self, n: int = VIEWPOINTS) -> np.ndarray:
        """(n, 3) positions evenly spread over the part of a sphere around the part at z >= 0,
        in a fixed interleaved order (so any prefix is spread out too)."""
        half = (self.hi - self.lo) / 2
        radius = float(np.linalg.norm(half)) + 2.0
        z_lo = -self.centre[2] / radius  # unit-sphere height of the floor
        i = np.arange(n) + 0.5
        uz = z_lo + (1 - z_lo) * i / n
        az = i * math.pi * (3 - math.sqrt(5))
        rxy = np.sqrt(1 - uz**2)
        u = np.stack([rxy * np.cos(az), rxy * np.sin(az), uz], 1)
        return (self.centre + radius * u)[np.random.default_rng(0).permutation(n)]

    def outer(self, p: np.ndarray, t: np.ndarray, viewpoints: np.ndarray, block: int = 8) -> np.ndarray:
        """(n,) bool: is each surface point p (on triangle t) seen unobstructed from a viewpoint."""
        import open3d as o3d

        seen = np.zeros(len(p), bool)
        todo = np.arange(len(p))
        for s in range(0, len(viewpoints), block):
            if not len(todo):
                break
            vp = viewpoints[s : s + block]  # (b, 3)
            q, nrm = p[todo], self.normal[t[todo]]
            d = vp[None] - q[:, None]  # (k, b, 3)
            side = np.where(np.einsum("kbj,kj->kb", d, nrm) >= 0, 1.0, -1.0)
            o = q[:, None] + LIFT * side[..., None] * nrm[:, None]
            rays = np.concatenate([o, vp[None] - o], -1).reshape(-1, 6).astype(np.float32)
            occluded = self.rc.test_occlusions(o3d.core.Tensor(rays), 0.0, 1.0).numpy()
            vis = ~occluded.reshape(len(todo), len(vp)).all(1)
            seen[todo[vis]] = True
            todo = todo[~vis]
        return seen


def complete_cloud(
    part: Part, n_points: int, rng: np.random.Generator, name: str = "part", viewpoints: int = VIEWPOINTS
) -> np.ndarray:
    """`n_points` points (n_points, 3) float32, uniform over the outer surface of `part`, in its frame.

    See the module docstring. Raises ValueError naming `name` if (almost) nothing is visible.
    """
    return outer_surface(part, n_points, rng, name, viewpoints)[0].astype(np.float32)


def outer_surface(
    part: Part, n_points: int, rng: np.random.Generator, name: str = "part", viewpoints: int = VIEWPOINTS
) -> tuple[np.ndarray, np.ndarray, float]:
    """`complete_cloud`'s samples with what scoring needs besides: points (n_points, 3) float64,
    their triangles' unit normals (n_points, 3) (orientation arbitrary) and the outer surface's
    area in m^2 (the whole area times the share of samples kept)."""
    return _complete(_Target(name, part), n_points, rng, viewpoints)


def _complete(
    target: _Target, n: int, rng: np.random.Generator, viewpoints: int = VIEWPOINTS
) -> tuple[np.ndarray, np.ndarray, float]:
    vps = target.viewpoints(viewpoints)
    kept, normals, have, drawn, frac = [], [], 0, 0, 0.5
    for _ in range(40):
        m = min(int(math.ceil((n - have) / max(frac, 0.01) * 1.15)) + 64, 250_000)
        p, t = target.sample(rng, m)
        vis = target.outer(p, t, vps)
        kept.append(p[vis])
        normals.append(target.normal[t[vis]])
        have, drawn = have + int(vis.sum()), drawn + m
        frac = max(have / drawn, 1e-4)
        if have >= n:
            area = float(target.cum_area[-1]) / 2 * have / drawn
            return np.concatenate(kept)[:n], np.concatenate(normals)[:n], area
    raise ValueError(f"object {target.name!r}: only {have} of {drawn} surface samples are visible from outside "
                     f"(from {viewpoints} viewpoints at z >= 0); is the mesh below the floor or enclosed?")  # fmt: skip


# --- one partial view -------------------------------------------------------------------------------


def _apply(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    """`shapes.transform` without BLAS: a threaded (n, 3) @ (3, 3) can stall for 100 ms on a busy
    2-core machine."""
    return np.einsum("ij,kj->ik", v, T[:3, :3]) + T[:3, 3]


def _rect_gap(p: np.ndarray, c: np.ndarray, r: np.ndarray, h: np.ndarray) -> float:
    """Distance from point p (2,) to an oriented rectangle (centre, rotation local->world, half extents)."""
    return float(np.linalg.norm(np.maximum(np.abs((p - c) @ r) - h, 0)))


def _at_gap(u: np.ndarray, h: np.ndarray, gap: float) -> np.ndarray:
    """The point t * u (u a unit 2-vector) whose distance to the rectangle |x| <= h is `gap`."""
    lo, hi = 0.0, float(np.linalg.norm(h)) + gap + 1.0
    for _ in range(50):  # distance grows monotonically with t once outside
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if np.linalg.norm(np.maximum(np.abs(mid * u) - h, 0)) < gap else (lo, mid)
    return hi * u


def _segment_hits_box(p0: np.ndarray, p1: np.ndarray, T: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Does the segment p0-p1 (world) cross the box lo..hi given in the frame of pose T (slab test)?"""
    q0, q1 = ((np.asarray(p) - T[:3, 3]) @ T[:3, :3] for p in (p0, p1))
    d = q1 - q0
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - q0) / d, (hi - q0) / d
    t0 = np.where(d == 0, np.where((q0 >= lo) & (q0 <= hi), -np.inf, np.inf), np.minimum(ta, tb))
    t1 = np.where(d == 0, np.where((q0 >= lo) & (q0 <= hi), np.inf, -np.inf), np.maximum(ta, tb))
    return max(0.0, float(t0.max())) <= min(1.0, float(t1.min()))


def _neighbours(
    target: _Target, yaw: float, k: int, rng: np.random.Generator, sensor: np.ndarray, centre: np.ndarray
) -> list[SceneObject]:
    """Up to k random procedural objects around the target (in the workshop frame: at the origin,
    rotated by yaw), none overlapping, none within SENSOR_CLEARANCE of the station and none
    crossing the line of sight from the station to the target's centre (bounding boxes). With
    probability NEIGHBOUR_FACING a neighbour is tried between the two, off to one side of that
    line so that it hides part of the target, else anywhere within NEIGHBOUR_GAP of the target."""
    r_t = pose(yaw)[:2, :2]
    h_t = (target.hi - target.lo)[:2] / 2
    pad = NEIGHBOUR_GAP[0] / 2
    c_t = r_t @ target.centre[:2]  # footprint centre in the workshop frame
    view = sensor[:2] - c_t
    normal = np.array([-view[1], view[0]]) / max(float(np.linalg.norm(view)), 1e-9)
    t_perp = float(np.abs(normal @ r_t) @ h_t)  # the target's half width across the view line
    rects = [(c_t, r_t, h_t + pad)]
    objects = []
    kinds = list(KINDS)
    for j in range(k):
        part = KINDS[kinds[int(rng.integers(len(kinds)))]](rng)
        lo, hi = part.vertices.min(0), part.vertices.max(0)
        h = (hi - lo)[:2] / 2
        reach = float(np.linalg.norm(h_t) + np.linalg.norm(h)) + NEIGHBOUR_GAP[1]
        facing = rng.random() < NEIGHBOUR_FACING
        for _ in range(40):
            psi = rng.uniform(0, 2 * np.pi)
            if facing:  # between station and target, covering 10-90 % of one half of the target's view
                lam, cover = rng.uniform(0.15, 0.85), rng.uniform(0.1, 0.9)
                e_perp = float(np.abs(normal @ pose(psi)[:2, :2]) @ h)  # half width across the view line
                side = (e_perp + cover * t_perp * (1 - lam)) * (1 if rng.random() < 0.5 else -1)
                c = c_t + lam * (sensor[:2] - c_t) + side * normal
            else:
                phi = rng.uniform(0, 2 * np.pi)
                c = c_t + rng.uniform(0.3, 1.0) * reach * np.array([np.cos(phi), np.sin(phi)])
            T = pose(psi, t=(c[0], c[1], 0.0))
            r = T[:2, :2]
            if (
                any(overlaps(c, r, h + pad, *q) for q in rects)
                or _rect_gap(sensor[:2], c, r, h) < SENSOR_CLEARANCE
                or _segment_hits_box(sensor, centre, T, lo, hi)
            ):
                continue
            objects.append(SceneObject(f"{part.kind}_n{j}", part.kind, _apply(T, part.vertices),
                                       part.faces.copy(), T, float(rng.uniform(0.2, 0.9))))  # fmt: skip
            rects.append((c, r, h + pad))
            break
    return objects


def _angular_window(target: _Target, s: np.ndarray) -> tuple[float, float, float, float]:
    """Azimuth of the box centre seen from s (object frame), the azimuth half-window about it and
    the elevation window, radians, covering the part's bounding box (+0.5 degree)."""
    lo, hi = target.lo, target.hi
    a0 = math.atan2(target.centre[1] - s[1], target.centre[0] - s[0])
    cx = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [lo[0], hi[1]], [hi[0], hi[1]]])
    da = np.angle(np.exp(1j * (np.arctan2(cx[:, 1] - s[1], cx[:, 0] - s[0]) - a0)))
    near = float(np.linalg.norm(np.maximum(np.maximum(lo[:2] - s[:2], s[:2] - hi[:2]), 0)))
    far = float(np.max(np.linalg.norm(cx - s[:2], axis=1)))
    top = math.atan2(hi[2] - s[2], near if hi[2] > s[2] else far)  # highest point: nearest if above
    bottom = math.atan2(lo[2] - s[2], near if lo[2] < s[2] else far)
    m = math.radians(0.5)
    return a0, float(np.abs(da).max()) + m, bottom - m, top + m


def _step_deg(target: _Target, s: np.ndarray, want_hits: float) -> tuple[float, tuple[float, float]] | None:
    """Scan step (degrees) that gives the object about `want_hits` hits from s, and the elevation
    band (degrees); None if the object is not seen at all from s."""
    import open3d as o3d

    a0, ha, e0, e1 = _angular_window(target, s)
    e0, e1 = max(e0, math.radians(-89.5)), min(e1, math.radians(89.5))
    g = (np.arange(64) + 0.5) / 64
    az = a0 - ha + 2 * ha * g
    el = e0 + (e1 - e0) * g
    ce = np.cos(el)[:, None]
    d = np.stack([ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(el)[:, None], (64, 64))], -1)
    rays = np.concatenate([np.broadcast_to(s, d.shape), d], -1).reshape(-1, 6).astype(np.float32)
    hit = np.isfinite(target.rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
    if not hit.any():
        return None
    area = hit.mean() * math.degrees(2 * ha) * math.degrees(e1 - e0)  # deg^2 in (azimuth, elevation)
    step = min(math.sqrt(area / want_hits), MAX_STEP_DEG)
    band = math.degrees(e1 - e0)
    while (round(360 / step)) * (math.floor(band / step) + 1) > MAX_RAYS:
        step *= 1.05
    return step, (math.degrees(e0), math.degrees(e1))


def _partial_view(
    target: _Target,
    n_points: int,
    ss: np.random.SeedSequence,
    neighbours: int = 2,
    spec: ViewSpec = ViewSpec(),
    view: int = 0,
) -> tuple[np.ndarray, np.ndarray, int]:
    """One simulated scan of `target` (see the module docstring).

    Returns points (n_points, 3) float32 and the station position (3,) float64, both in the
    object's frame, and the raw number of object points before resampling.
    """
    noise = Noise() if spec.noise is None else spec.noise
    rng_scene, rng_pose = (
        np.random.default_rng(np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, j)))
        for j in (0, 1)
    )  # not ss.spawn(), which counts its calls
    yaw = float(rng_scene.uniform(0, 2 * np.pi))
    T_obj = pose(yaw)
    obj = SceneObject("target", target.part.kind, _apply(T_obj, target.part.vertices),
                      np.asarray(target.part.faces, np.int32), T_obj, 0.5)  # fmt: skip
    fv, ff = box((200.0, 200.0, FLOOR_THICKNESS), (0, 0, -FLOOR_THICKNESS / 2))
    floor = SceneObject("floor", "floor", fv, ff, np.eye(4), 0.35)
    h_t = (target.hi - target.lo)[:2] / 2
    centre_w = transform(T_obj, target.centre[None])[0]
    best = 0
    for _ in range(spec.attempts):
        # The station comes from its own stream, before any neighbour: the same for any `neighbours`.
        a = float(rng_pose.uniform(0, 2 * np.pi))
        gap, z = float(rng_pose.uniform(*spec.distance)), float(rng_pose.uniform(*spec.height))
        scan_seed = int(rng_pose.integers(2**62))
        u_obj = np.array([math.cos(a - yaw), math.sin(a - yaw)])
        s_obj = np.array([*(target.centre[:2] + _at_gap(u_obj, h_t, gap)), z])
        s_w = transform(T_obj, s_obj[None])[0]
        others = _neighbours(target, yaw, neighbours, rng_scene, s_w, centre_w)
        scene = Scene((obj, *others), (floor,), np.array([[-100.0, -100.0, 0.0], [100.0, 100.0, 5.0]]))
        step = _step_deg(target, s_obj, spec.oversample * n_points)
        if step is None:
            continue
        res, band = step
        tls = TLS(h_res_deg=res, v_res_deg=res, v_fov_deg=band, min_range=0.1, max_range=100.0)
        station = np.eye(4)
        station[:3, 3] = s_w
        sc = scan(scene, station, tls=tls, noise=noise, seed=scan_seed)
        pts = sc.points[sc.object_index == 0]
        best = max(best, len(pts))
        if len(pts) < spec.min_visible:
            continue
        local = np.einsum("ij,jk->ik", pts + s_w - T_obj[:3, 3], T_obj[:3, :3])  # sensor axes = world axes
        m = len(local)
        if m >= n_points:
            idx = np.sort(rng_pose.choice(m, n_points, replace=False))
        else:
            idx = np.concatenate([np.arange(m), np.sort(rng_pose.choice(m, n_points - m, replace=True))])
        return local[idx].astype(np.float32), s_obj, m
    raise ValueError(f"object {target.name!r}, view {view}: no station of {spec.attempts} saw at least "
                     f"{spec.min_visible} of its points (best {best}); use fewer neighbours, a smaller "
                     "min_visible or check the mesh")  # fmt: skip


# --- the data set -----------------------------------------------------------------------------------


def _save(path: Path, a: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.save(f, a)
    os.replace(tmp, path)


def make_pairs(
    out: str | Path,
    sources: Sequence[tuple[str, Part]],
    views: int,
    seed: int,
    n_points: int = 2048,
    neighbours: int = 2,
    progress: Callable[[int, int], object] | None = None,
    *,
    spec: ViewSpec | None = None,
    **options: Any,
) -> list[dict]:
    """Write a complete cloud and `views` partial scans per source object under `out`.

    sources : (name, Part) pairs; names unique, usable as folder names; parts in their own frame
    views : partial scans per object; seed : int >= 0
    n_points : points per cloud; neighbours : at most this many occluding neighbours per view
    progress : called as progress(done, total) after each pair
    spec : how each view is scanned (`ViewSpec`, default its defaults); `options` are `ViewSpec`
        fields that change it, e.g. ``make_pairs(out, sources, 8, 0, noise=Noise.ideal())``

    Returns one index entry per pair, in (object, view) order: ``{"partial": "<obj>/view_<k>.npy",
    "complete": "<obj>/complete.npy", "class": part.kind, "object": name, "view": k, "sensor":
    [x, y, z] (object frame), "visible_points": raw object points}``; pass them to `write_index`.
    Objects are independent: `object_pairs(out, i, *sources[i], ...)` writes the same files for
    object i alone, for an executor that spreads objects over processes.
    """
    spec = _spec_of(spec, options)
    names = [n for n, _ in sources]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"object names must be unique, repeated: {dup}")
    for n in names:
        _check_name(n)
    total, done, entries = len(sources) * views, 0, []

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    for i, (name, part) in enumerate(sources):
        entries += object_pairs(out, i, name, part, views, seed, n_points, neighbours, tick, spec=spec)
    return entries


def object_pairs(
    out: str | Path,
    index: int,
    name: str,
    part: Part,
    views: int,
    seed: int,
    n_points: int = 2048,
    neighbours: int = 2,
    on_pair: Callable[[], object] | None = None,
    *,
    spec: ViewSpec | None = None,
    **options: Any,
) -> list[dict]:
    """The pairs of one object, ``sources[index]`` of a `make_pairs` call with the same arguments:
    writes ``out/<name>/...`` and returns its index entries. `on_pair()` is called after each pair."""
    out = Path(out)
    spec = _spec_of(spec, options)
    _check_sizes(views, n_points, neighbours, seed, index, spec)
    _check_name(name)
    target = _Target(name, part)
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    complete = _complete(
        target, n_points, np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, 0)))
    )[0].astype(np.float32)
    _save(folder / "complete.npy", complete)
    width = max(2, len(str(views - 1)))
    entries = []
    for k in range(views):
        ss = np.random.SeedSequence(seed, spawn_key=(index, 1 + k))
        pts, sensor, m = _partial_view(target, n_points, ss, neighbours, spec, k)
        rel = f"{name}/view_{k:0{width}d}.npy"
        _save(out / rel, pts)
        entries.append({
            "partial": rel, "complete": f"{name}/complete.npy", "class": part.kind, "object": name,
            "view": k, "sensor": [round(float(x), 6) for x in sensor], "visible_points": int(m),
        })  # fmt: skip
        if on_pair is not None:
            on_pair()
    return entries


def _check_sizes(views: int, n_points: int, neighbours: int, seed: int, index: int, spec: ViewSpec) -> None:
    """`object_pairs`' counts, seed and ranges; ValueError naming what is wrong."""
    min_visible, attempts, oversample = spec.min_visible, spec.attempts, spec.oversample
    if views < 1 or n_points < 1 or neighbours < 0 or min_visible < 1 or attempts < 1 or oversample <= 0:
        raise ValueError(f"need views >= 1, n_points >= 1, neighbours >= 0, min_visible >= 1, attempts >= 1, "
                         f"oversample > 0; got {views}, {n_points}, {neighbours}, {min_visible}, {attempts}, "
                         f"{oversample}")  # fmt: skip
    if (
        not isinstance(seed, int | np.integer)
        or seed < 0
        or not isinstance(index, int | np.integer)
        or index < 0
    ):
        raise ValueError(f"seed and index must be ints >= 0, got {seed!r}, {index!r}")
    for lo_hi, what in ((spec.distance, "distance"), (spec.height, "height")):
        if not 0 <= lo_hi[0] <= lo_hi[1]:
            raise ValueError(f"{what} must be (min, max) with 0 <= min <= max, got {lo_hi}")


def _check_name(name: object) -> None:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"object names must be folder names matching {_NAME.pattern}, got {name!r}")


def write_index(out: str | Path, entries: Sequence[Mapping], meta: Mapping) -> Path:
    """Write ``out/index.json`` = ``{"format": 1, **meta, "pairs": entries}`` atomically.

    meta must hold "seed" and "n_points" (more keys are kept); entries are `make_pairs` entries,
    whose paths are relative to `out` with forward slashes. Returns the index path.
    """
    out = Path(out)
    missing = sorted({"seed", "n_points"} - set(meta))
    clash = sorted({"format", "pairs"} & set(meta))
    if missing or clash:
        raise ValueError(f"meta needs 'seed' and 'n_points' and may not set 'format' or 'pairs'; "
                         f"missing {missing}, reserved {clash}")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"format": FORMAT, **meta, "pairs": [dict(e) for e in entries]}, indent=1) + "\n"
    fd, tmp = tempfile.mkstemp(dir=out, prefix=".index.", suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out / "index.json")
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out / "index.json"
