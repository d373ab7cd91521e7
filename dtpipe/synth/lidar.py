"""A moving, spinning multi-beam LiDAR (Ouster/Velodyne-like) carried along a path through a `Scene`.

The sensor has `rings` beams fanned evenly over `v_fov_deg` and spins about its Z axis at
`rotation_hz`; one frame is one revolution of ``cols = round(360 / h_res_deg)`` azimuth columns
(the actual step is ``360 / cols`` degrees). Column j of frame k fires at
``t = k / rotation_hz + j / (rotation_hz * cols)`` seconds after the start of the sweep, from the
pose the `Trajectory` has at that instant, so the sensor moves (and turns) during a frame. The
returns go through the TLS noise model of `scanner` unchanged (range limits, grazing dropout,
mixed pixels between neighbours of the (rings, cols) grid with azimuth wrap, range noise,
outliers, intensity), and carry the same `Scan.object_index` codes.

Frames, as a real sensor's driver delivers them (raw, not motion-compensated):

- sensor frame: x forward (direction of travel), y left, z up; azimuth 0 is +x, rising
  counter-clockwise seen from above, and column 0 looks forward;
- each point is ``range * direction`` in the sensor frame *as the sensor was when that point's
  column fired*; `Scan.time` holds that instant, seconds since the start of the sweep;
- `Scan.pose` is sensor -> world at the frame's start time ``k / rotation_hz``.

So ``scan.pose @ p`` is motion-distorted: a point measured ``dt`` after the frame started lands
about ``speed * dt`` off (up to ``speed / rotation_hz`` at the last column). ``deskew`` (or
``trajectory.poses(scan.time)`` per point) gives the true positions.

`Trajectory` is a polyline of world waypoints walked at a constant `speed`; the pose at time t
is interpolated along it by arc length, with yaw along the current segment's xy direction (Z up,
no roll or pitch). `walk_path` makes a closed, smoothed loop along the outline of a workshop's
free floor, keeping a clearance from every object footprint and from the walls.

Speed: the scene is built into one world-frame RaycastingScene per sweep and the rays of ~16
frames go in one `cast_rays` call. A 32-ring, 0.35 degree (1029-column) frame is 32,928 rays;
docs/synthetic-data.md (Speed) gives the timings, and `test_sweep_speed` in tests/test_lidar.py
prints the figure for the machine it runs on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dtpipe.synth.scanner import (
    MIXED,
    OUTLIER,
    STRUCTURE,
    Caster,
    Noise,
    Scan,
    directions,
    grid_returns,
    outliers,
)
from dtpipe.synth.scene import Scene

_BATCH = 524_288  # rays of whole frames per cast: fewer calls, arrays still cache-friendly

__all__ = [
    "MIXED",
    "OUTLIER",
    "STRUCTURE",
    "MobileLidar",
    "Trajectory",
    "deskew",
    "sweep",
    "walk_path",
]


@dataclass(frozen=True)
class MobileLidar:
    """Spinning multi-beam sensor. Angles in degrees, ranges in metres.

    rings : number of beams, evenly spaced over `v_fov_deg` (one beam sits mid-fov)
    v_fov_deg : (lowest, highest) beam elevation, 0 = horizontal
    h_res_deg : nominal azimuth step; a revolution has ``round(360 / h_res_deg)`` columns
    rotation_hz : revolutions per second; one `sweep` frame is one revolution
    min_range, max_range : hits nearer or farther return nothing
    """

    rings: int = 32
    v_fov_deg: tuple[float, float] = (-22.5, 22.5)
    h_res_deg: float = 0.35
    rotation_hz: float = 10.0
    min_range: float = 0.5
    max_range: float = 100.0

    def __post_init__(self):
        if isinstance(self.rings, bool) or not isinstance(self.rings, int | np.integer) or self.rings < 1:
            raise ValueError(f"MobileLidar.rings must be an integer >= 1, got {self.rings!r}")
        fov = self.v_fov_deg
        if (
            np.shape(fov) != (2,)
            or not np.all(np.isfinite(fov))
            or not -90 <= fov[0] <= fov[1] <= 90
            or (self.rings > 1 and fov[0] == fov[1])
        ):
            raise ValueError(f"MobileLidar.v_fov_deg must be (lo, hi) with -90 <= lo < hi <= 90 "
                             f"(lo == hi only for rings=1), got {fov!r}")  # fmt: skip
        if not (np.isfinite(self.h_res_deg) and 0 < self.h_res_deg <= 360):
            raise ValueError(f"MobileLidar.h_res_deg must be in (0, 360], got {self.h_res_deg!r}")
        if not (np.isfinite(self.rotation_hz) and self.rotation_hz > 0):
            raise ValueError(f"MobileLidar.rotation_hz must be a finite number > 0, got {self.rotation_hz!r}")
        if not (np.isfinite(self.max_range) and 0 <= self.min_range < self.max_range):
            raise ValueError(f"MobileLidar needs 0 <= min_range < max_range (finite), got "
                             f"min_range={self.min_range!r}, max_range={self.max_range!r}")  # fmt: skip

    @property
    def cols(self) -> int:
        """Azimuth columns per revolution."""
        return max(1, int(round(360.0 / self.h_res_deg)))

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Beam elevations (rings,) and column azimuths (cols,) in radians; column j fires
        ``j / (rotation_hz * cols)`` seconds into its frame."""
        lo, hi = self.v_fov_deg
        el = np.linspace(lo, hi, self.rings) if self.rings > 1 else np.array([(lo + hi) / 2])
        return np.radians(el), 2 * np.pi * np.arange(self.cols) / self.cols


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A path walked at constant speed.

    waypoints : (k, 3) float64 world x, y and sensor height z, k >= 1; stored read-only
    speed : m/s along the polyline (3D arc length); 0 stands still at the first waypoint

    The pose at time t is at arc length ``speed * t`` (clamped to the path, so past the end the
    sensor stands at the last waypoint), yaw along the xy direction of the segment it is on
    (a vertical or zero-length segment keeps the previous heading), Z up.
    """

    waypoints: np.ndarray
    speed: float = 1.4

    def __post_init__(self):
        w = np.array(self.waypoints, np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0 or not np.all(np.isfinite(w)):
            raise ValueError(f"Trajectory.waypoints must be a finite (k, 3) array with k >= 1, "
                             f"got shape {w.shape}")  # fmt: skip
        if not (np.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"Trajectory.speed must be a finite number >= 0 (m/s), got {self.speed!r}")
        w.setflags(write=False)
        object.__setattr__(self, "waypoints", w)
        object.__setattr__(self, "speed", float(self.speed))

    @property
    def length(self) -> float:
        """Path length in metres."""
        return float(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1).sum())

    @property
    def duration(self) -> float:
        """Seconds to walk the path: inf when speed is 0, 0 for a path of zero length."""
        if self.speed == 0:
            return np.inf
        return self.length / self.speed

    def poses(self, times: np.ndarray) -> np.ndarray:
        """Sensor -> world poses (n, 4, 4) float64 at `times` (n,) seconds."""
        times = np.asarray(times, np.float64).ravel()
        w = self.waypoints
        seg = np.diff(w, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        # heading per segment, zero-length and vertical ones inheriting the previous (or first) one
        moving = np.linalg.norm(seg[:, :2], axis=1) > 1e-12
        head = np.arctan2(seg[:, 1], seg[:, 0])
        if moving.any():
            last = np.maximum.accumulate(np.where(moving, np.arange(len(seg)), -1))
            head = head[np.where(last >= 0, last, np.argmax(moving))]
        else:
            head = np.zeros(len(seg))

        out = np.zeros((len(times), 4, 4))
        out[:, 2, 2] = out[:, 3, 3] = 1.0
        if len(seg) == 0:
            out[:, 0, 0] = out[:, 1, 1] = 1.0
            out[:, :3, 3] = w[0]
            return out
        with np.errstate(invalid="ignore"):  # 0 m/s * inf s
            s = np.clip(self.speed * times, 0.0, cum[-1])
        s = np.where(np.isnan(s), 0.0, s)
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(seg_len[i] > 0, (s - cum[i]) / seg_len[i], 0.0)
        c, sn = np.cos(head[i]), np.sin(head[i])
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -sn, sn, c
        out[:, :3, 3] = w[i] + np.clip(u, 0, 1)[:, None] * seg[i]
        return out

    def pose(self, t: float) -> np.ndarray:
        """Sensor -> world pose (4, 4) at time `t` seconds."""
        return self.poses(np.array([t]))[0]


def _frame_seed(seed: int, k: int) -> np.random.Generator:
    """Frame k's generator: independent of how many frames the sweep has."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k,)))


def sweep(
    scene: Scene,
    trajectory: Trajectory,
    lidar: MobileLidar = MobileLidar(),
    noise: Noise = Noise(),  # noqa: B008 -- a frozen dataclass, as in scanner.scan
    seed: int = 0,
    frames: int | None = None,
) -> list[Scan]:
    """One `Scan` per revolution of `lidar` carried along `trajectory` through `scene`.

    frames : how many revolutions; None: ``floor(trajectory.duration * lidar.rotation_hz)``
        (a standing trajectory, speed 0 or zero length, needs it given)

    Frame k starts at ``k / rotation_hz`` s; its points are raw (see the module docstring):
    in the sensor frame at each point's own `Scan.time`, with `Scan.pose` the pose at the frame's
    start. Deterministic in `seed`; frame k depends only on `seed` and k.
    """
    if not isinstance(trajectory, Trajectory):
        raise ValueError(f"trajectory must be a Trajectory, got {type(trajectory).__name__}")
    hz = lidar.rotation_hz
    if frames is None:
        dur = trajectory.duration
        if not (np.isfinite(dur) and dur > 0):
            raise ValueError(f"trajectory.duration is {dur} s (speed {trajectory.speed} m/s, length "
                             f"{trajectory.length:.3f} m): pass frames for a standing sensor")  # fmt: skip
        frames = int(np.floor(dur * hz + 1e-9))
    elif isinstance(frames, bool) or not isinstance(frames, int | np.integer) or frames < 0:
        raise ValueError(f"frames must be None or an integer >= 0, got {frames!r}")
    caster = Caster(scene)  # also rejects an empty scene

    el, az = lidar.grid()
    rows, cols = len(el), len(az)
    d_body = directions(el, az)  # (rows, cols, 3)
    flat_body = d_body.reshape(-1, 3)
    n = rows * cols
    col_of_ray = np.tile(np.arange(cols), rows)
    col_dt = np.arange(cols) / (hz * cols)
    per_cast = max(1, _BATCH // n)

    out: list[Scan] = []
    for k0 in range(0, frames, per_cast):
        ks = np.arange(k0, min(frames, k0 + per_cast))
        times = ks[:, None] / hz + col_dt[None]  # (F, cols) firing time of each column
        P = trajectory.poses(times.ravel()).reshape(len(ks), cols, 4, 4)
        rays = np.empty((len(ks), rows, cols, 6), np.float32)  # world origin, world direction
        rays[..., :3] = P[:, None, :, :3, 3]
        d_world = (P[:, None, :, :3, :3] @ d_body[None, ..., None])[..., 0].reshape(len(ks), n, 3)
        rays.reshape(-1, 6)[:, 3:] = d_world.reshape(-1, 3)
        t, gid, nrm = caster.cast_rays(rays.reshape(-1, 6))
        for f, k in enumerate(ks):
            rng = _frame_seed(seed, int(k))
            sl = slice(f * n, (f + 1) * n)
            origins = np.repeat(P[f, None, :, :3, 3], rows, axis=0).reshape(n, 3)
            ret = grid_returns((t[sl], gid[sl], nrm[sl]), d_world[f], (rows, cols), caster, noise, rng,
                           lidar.min_range, lidar.max_range, origins=origins)  # fmt: skip
            keep = ret.keep
            points = flat_body[keep] * ret.r[keep, None]
            inten, label, when = ret.intensity[keep], ret.label[keep], times[f][col_of_ray[keep]]

            r_max = lidar.max_range if ret.r_max is None else ret.r_max
            extra = outliers(rng, len(points), noise, (el[0], el[-1]), lidar.min_range, r_max)
            if extra is not None:
                col = np.rint(extra[1] / (2 * np.pi) * cols).astype(np.int64) % cols
                points = np.vstack([points, extra[0]])
                inten = np.concatenate([inten, extra[2]])
                label = np.concatenate([label, np.full(len(col), OUTLIER, np.int32)])
                when = np.concatenate([when, times[f][col]])

            out.append(
                Scan(
                    points=np.ascontiguousarray(points, np.float64),
                    intensity=np.clip(inten, 0, 1).astype(np.float32) if noise.intensity else None,
                    pose=P[f, 0].copy(),
                    object_index=label.astype(np.int32),
                    rays=n,
                    time=np.ascontiguousarray(when, np.float64),
                )
            )
    return out


def deskew(frame: Scan, trajectory: Trajectory) -> Scan:
    """Motion-compensate a `sweep` frame: a `Scan` whose points are moved from the sensor frame at
    their own `time` into the sensor frame at the frame's start, so ``frame.pose @ p`` is exact
    (given the `trajectory` the frame was swept along). Its other arrays are the frame's own."""
    if frame.time is None or len(frame.time) != len(frame.points):
        raise ValueError("frame.time must hold one time per point (a sweep frame); got "
                         f"{None if frame.time is None else len(frame.time)} for {len(frame.points)} points")  # fmt: skip
    P = trajectory.poses(frame.time)
    world = np.einsum("nab,nb->na", P[:, :3, :3], frame.points) + P[:, :3, 3]
    inv = np.linalg.inv(frame.pose)
    pts = world @ inv[:3, :3].T + inv[:3, 3]
    return Scan(pts, frame.intensity, frame.pose.copy(), frame.object_index, frame.rays, frame.time)


# --- a walking path -----------------------------------------------------------------------------


def _clearance(p: np.ndarray, rects: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Distance from points (..., 2) to the nearest oriented rectangle (0 inside); inf if none."""
    out = np.full(p.shape[:-1], np.inf)
    for c, r, h in rects:
        dx, dy = p[..., 0] - c[0], p[..., 1] - c[1]
        lx = np.maximum(np.abs(dx * r[0, 0] + dy * r[1, 0]) - h[0], 0)
        ly = np.maximum(np.abs(dx * r[0, 1] + dy * r[1, 1]) - h[1], 0)
        out = np.minimum(out, np.hypot(lx, ly))
    return out


def _grow(m: np.ndarray, diagonal: bool = False) -> np.ndarray:
    """`m` dilated by one cell, 4-connected (or 8-connected when `diagonal`)."""
    g = m.copy()
    g[1:] |= m[:-1]
    g[:-1] |= m[1:]
    g[:, 1:] |= m[:, :-1]
    g[:, :-1] |= m[:, 1:]
    if diagonal:
        g[1:, 1:] |= m[:-1, :-1]
        g[1:, :-1] |= m[:-1, 1:]
        g[:-1, 1:] |= m[1:, :-1]
        g[:-1, :-1] |= m[1:, 1:]
    return g


def _flood(mask: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Cells of `mask` 4-connected to the cells of `start`."""
    cur = start & mask
    while True:
        nxt = _grow(cur) & mask
        if np.array_equal(nxt, cur):
            return cur
        cur = nxt


def _largest_region(free: np.ndarray) -> np.ndarray:
    """The largest 4-connected component of `free` with its holes filled."""
    best, rest = np.zeros_like(free), free.copy()
    while rest.sum() > best.sum():
        start = np.zeros_like(free)
        start.flat[int(np.argmax(rest))] = True
        comp = _flood(rest, start)
        rest &= ~comp
        if comp.sum() > best.sum():
            best = comp
    border = np.zeros_like(free)
    border[[0, -1]] = border[:, [0, -1]] = True
    return ~_flood(~best, border)


def _outline(region: np.ndarray) -> np.ndarray:
    """The longest closed outline (k, 2) of a boolean region (rows = y, cols = x), as lattice
    corner coordinates (x, y) in cells, counter-clockwise (region on the left)."""
    a = np.pad(region, 1)
    edges: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for (dr, dc), (p0, p1) in {
        (-1, 0): ((0, 0), (1, 0)),  # outside below: bottom edge, +x
        (0, 1): ((1, 0), (1, 1)),  # outside right: right edge, +y
        (1, 0): ((1, 1), (0, 1)),  # outside above: top edge, -x
        (0, -1): ((0, 1), (0, 0)),  # outside left: left edge, -y
    }.items():
        inner = a[1:-1, 1:-1] & ~a[1 + dr : a.shape[0] - 1 + dr, 1 + dc : a.shape[1] - 1 + dc]
        for r, c in zip(*np.nonzero(inner), strict=True):
            edges.setdefault((c + p0[0], r + p0[1]), []).append((c + p1[0], r + p1[1]))
    loops = []
    while edges:
        start = next(iter(edges))
        loop, v, heading = [start], start, None
        while True:
            outs = edges[v]
            if len(outs) > 1 and heading is not None:  # a pinch: turn left, keeping lobes apart
                left = (-heading[1], heading[0])
                outs.sort(key=lambda w, v=v, left=left: -((w[0] - v[0]) * left[0] + (w[1] - v[1]) * left[1]))
            w = outs.pop(0)
            if not outs:
                del edges[v]
            heading = (w[0] - v[0], w[1] - v[1])
            v = w
            if v == start:  # in-degree = out-degree at every corner: a walk only ends where it began
                break
            loop.append(v)
        loops.append(loop)
    return np.array(max(loops, key=len), np.float64)


def _smooth_closed(p: np.ndarray, width: int) -> np.ndarray:
    """Moving average over `width` points of a closed polyline, applied twice."""
    k = np.ones(width) / width
    wrap = np.arange(-width, len(p) + width) % len(p)
    for _ in range(2):
        ext = p[wrap]
        p = np.column_stack([np.convolve(ext[:, i], k, mode="same") for i in range(2)])[width:-width]
    return p


def walk_path(
    scene: Scene,
    seed: int,
    height: float = 1.8,
    clearance: float = 0.8,
    wall_clearance: float = 0.5,
    speed: float = 1.4,
    spacing: float = 0.05,
    turn_radius: float = 0.4,
) -> Trajectory:
    """A closed walking loop (first waypoint repeated last) around the free floor space of `scene`,
    deterministic in `seed`.

    The walkable floor is the room interior (`scene.bounds`) less a `wall_clearance` band along
    its edges, less every object footprint (`SceneObject.footprint`) grown by `clearance`, with
    corridors narrower than ``2 * turn_radius`` closed off. The loop follows the outline of its
    largest connected part, enclosing the equipment standing in its middle and skirting what
    stands near the walls, smoothed and with waypoints `spacing` metres apart; it keeps more than
    `clearance` from every footprint along its whole length and stays inside the room less
    `wall_clearance`. The seed picks where on the loop the walk starts and which way round it
    goes. Raises ValueError saying what did not fit when there is no such loop.
    """
    for name, val in (("height", height), ("clearance", clearance), ("wall_clearance", wall_clearance),
                      ("speed", speed), ("turn_radius", turn_radius)):  # fmt: skip
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"walk_path: {name} must be a finite number >= 0, got {val!r}")
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"walk_path: spacing must be a finite number > 0, got {spacing!r}")
    rng = np.random.default_rng(seed)
    lo, hi = scene.bounds[0, :2].astype(np.float64), scene.bounds[1, :2].astype(np.float64)
    size = hi - lo
    res = 0.05  # m, grid cell
    if np.any(size - 2 * wall_clearance < 4 * res + 2 * turn_radius):
        raise ValueError(f"walk_path: the {size[0]:.2f} x {size[1]:.2f} m room less wall_clearance "
                         f"{wall_clearance} m leaves no loop with turn_radius {turn_radius} m")  # fmt: skip
    rects = [o.footprint() for o in scene.objects]
    n = np.ceil(size / res).astype(int)
    xy = lo + res * (np.stack(np.meshgrid(np.arange(n[0]), np.arange(n[1])), -1) + 0.5)  # (ny, nx, 2)
    to_obj = _clearance(xy, rects)
    to_wall = np.minimum(xy - lo, hi - xy).min(-1)

    for margin in (2 * res, 4 * res, 8 * res):  # slack for the grid and the smoothing
        # free floor, opened by turn_radius: eroded exactly from the distances, then grown back
        eroded = (to_obj > clearance + margin + turn_radius) & (
            to_wall > wall_clearance + margin + turn_radius
        )
        free = (to_obj > clearance + margin) & (to_wall > wall_clearance + margin)
        opened = eroded
        for i in range(int(round(turn_radius / res))):
            opened = _grow(opened, diagonal=i % 2 == 1) & free  # an octagon of radius turn_radius
        region = _largest_region(opened)
        if region.sum() < 4:
            continue
        loop = lo + res * _outline(region)
        loop = _smooth_closed(loop, max(3, int(round(2 * turn_radius / res))) | 1)
        seg = np.linalg.norm(np.diff(loop, axis=0, append=loop[:1]), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        k = max(8, int(np.ceil(cum[-1] / spacing)))
        s = (rng.uniform() + np.arange(k) / k) % 1.0 * cum[-1]
        closed = np.vstack([loop, loop[:1]])
        path = np.column_stack([np.interp(s, cum, closed[:, i]) for i in range(2)])
        ok_obj = _clearance(path, rects).min() > clearance + spacing / 4  # chords cut corners a little
        ok_wall = np.all(path > lo + wall_clearance) and np.all(path < hi - wall_clearance)
        if ok_obj and ok_wall:
            if rng.random() < 0.5:
                path = path[::-1]
            path = np.vstack([path, path[:1]])
            return Trajectory(np.column_stack([path, np.full(len(path), float(height))]), speed)
        rng = np.random.default_rng(seed)  # the next margin starts the same walk
    raise ValueError(f"walk_path: no loop keeping {clearance} m from the {len(rects)} object footprints "
                     f"and {wall_clearance} m from the walls of the {size[0]:.2f} x {size[1]:.2f} m room, "
                     f"with turns of radius {turn_radius} m; use a smaller clearance or turn_radius, "
                     f"a bigger room or fewer objects")  # fmt: skip
