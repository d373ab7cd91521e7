"""A virtual terrestrial laser scanner (TLS) that ray-casts a `Scene` with open3d/Embree.

The scanner sweeps a full 360 degree azimuth at a constant angular step over an elevation band,
so point density falls with range as on a real TLS, and occlusion comes from the ray casting.
On top of the exact hits it models, in this order:

1. range limits: hits nearer than `min_range` or beyond `max_range` return nothing;
2. grazing dropout: hits at incidence angles above `grazing_dropout_deg` return nothing, and
   between `grazing_onset_deg` and it they drop with linearly rising probability;
3. mixed pixels: at a depth discontinuity between neighbouring rays of the scan grid, a
   fraction of the straddling rays returns a point part-way between the two surfaces;
4. range noise: Gaussian along the ray, sigma = range_sigma + range_sigma_per_m * range;
5. outliers: extra points in random directions of the field of view, at a range uniform
   between `min_range` and the scan's farthest hit;
6. intensity: reflectivity * cos(incidence) * exp(-range / 60 m), with 2 % noise, in 0..1.

Speed: one `cast_rays` call per 2 M rays. The default 0.25 degree grid is 1440 x 561 = 808k rays;
docs/synthetic-data.md (Speed) gives the timings, and `test_scan_speed_and_outputs_are_finite` in
tests/test_synth.py prints the figure for the machine it runs on.

The ray cast (`Caster`: world-frame rays against one RaycastingScene) and the noise model on a
(rows, cols) ray grid (`grid_returns`, `outliers`) are shared with the moving LiDAR in `lidar`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dtpipe.synth.scene import Scene

STRUCTURE, OUTLIER, MIXED = -1, -2, -3  # `Scan.object_index` codes besides scene.objects indices
MIXED_MIN_JUMP = 0.05  # m: smaller depth steps between neighbouring rays never make mixed pixels
INTENSITY_RANGE = 60.0  # m: intensity falls as exp(-range / INTENSITY_RANGE)
_CHUNK = 2_000_000  # rays per cast_rays call


@dataclass(frozen=True)
class TLS:
    """Scan pattern. Angles in degrees, ranges in metres."""

    h_res_deg: float = 0.25  # azimuth step; the sweep always covers 360 degrees
    v_res_deg: float = 0.25  # elevation step
    v_fov_deg: tuple[float, float] = (-60.0, 80.0)  # elevation range, 0 = horizontal
    min_range: float = 0.6  # nearer hits return nothing
    max_range: float = 40.0  # farther hits return nothing

    def __post_init__(self):
        lo, hi = self.v_fov_deg
        if not (self.h_res_deg > 0 and self.v_res_deg > 0 and -90 <= lo < hi <= 90):
            raise ValueError(f"TLS needs h_res_deg, v_res_deg > 0 and -90 <= v_fov_deg[0] < v_fov_deg[1] "
                             f"<= 90; got {self.h_res_deg}, {self.v_res_deg}, {self.v_fov_deg}")  # fmt: skip
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"TLS needs 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Elevations (n_el,) and azimuths (n_az,) in radians of the scan grid."""
        lo, hi = self.v_fov_deg
        n_el = int(np.floor((hi - lo) / self.v_res_deg + 1e-9)) + 1
        n_az = max(1, int(round(360.0 / self.h_res_deg)))
        return np.radians(lo + self.v_res_deg * np.arange(n_el)), np.radians(self.h_res_deg * np.arange(n_az))


@dataclass(frozen=True)
class Noise:
    """Sensor imperfections. `Noise.ideal()` turns all of them off."""

    range_sigma: float = 0.002  # m, range noise at zero range
    range_sigma_per_m: float = 0.0003  # m of extra sigma per m of range
    grazing_dropout_deg: float = 82.0  # incidence beyond this returns nothing; >= 90 disables dropout
    grazing_onset_deg: float = 70.0  # dropout probability rises linearly from 0 here to 1 at the cutoff
    mixed_pixel_fraction: float = 0.3  # fraction of rays straddling a depth discontinuity that mix
    outlier_fraction: float = 0.005  # extra random points (flagged -2), as a fraction of the returns
    intensity: bool = True  # compute `Scan.intensity`

    def __post_init__(self):
        if min(self.range_sigma, self.range_sigma_per_m) < 0:
            raise ValueError(f"range sigmas must be >= 0, got {self.range_sigma}, {self.range_sigma_per_m}")
        for name in ("mixed_pixel_fraction", "outlier_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"Noise.{name} must be in [0, 1], got {getattr(self, name)}")

    @classmethod
    def ideal(cls, intensity: bool = True) -> Noise:
        """Exact hits: no range noise, dropout, mixed pixels or outliers."""
        return cls(0.0, 0.0, 90.0, 90.0, 0.0, 0.0, intensity)


@dataclass(frozen=True, eq=False)
class Scan:
    """One station's (or one mobile frame's) points.

    points : (n, 3) float64 in the sensor frame (``pose @ [p, 1]`` is the world position), in
        scan-grid order (elevation-major), injected outliers last. For a `lidar.sweep` frame
        each point is in the sensor frame at its own firing time (see `time`), as a raw
        LiDAR frame is, so ``pose @ [p, 1]`` is only exact for a sensor that stood still
    intensity : (n,) float32 in 0..1, or None when `Noise.intensity` is off
    pose : (4, 4) float64 sensor -> world (a mobile frame's: at the frame's start)
    object_index : (n,) int32 index into `scene.objects`; -1 structure (floor, walls),
        -2 injected outlier, -3 mixed pixel
    rays : number of rays cast
    time : (n,) float64 seconds since the start of the sweep at which each point was measured,
        or None for a static TLS scan
    """

    points: np.ndarray
    intensity: np.ndarray | None
    pose: np.ndarray
    object_index: np.ndarray
    rays: int
    time: np.ndarray | None = None


def directions(el: np.ndarray, az: np.ndarray) -> np.ndarray:
    """Unit ray directions (n_el, n_az, 3) float64 for elevations and azimuths in radians:
    azimuth 0 along +x, pi/2 along +y, elevation up from the xy plane."""
    ce = np.cos(el)[:, None]
    return np.stack(
        [ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(el)[:, None], (len(el), len(az)))], -1
    )


def _edges(t: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (a, b) of flat indices of 4-neighbours on the (n_el, n_az) grid, azimuth wrapping,
    where both rays hit and their depths differ by more than MIXED_MIN_JUMP."""
    idx = np.arange(t.size).reshape(shape)
    a = np.concatenate([idx.ravel(), idx[:-1].ravel()])
    b = np.concatenate([np.roll(idx, -1, axis=1).ravel(), idx[1:].ravel()])
    keep = np.abs(t[a] - t[b]) > MIXED_MIN_JUMP  # False where either is NaN
    return a[keep], b[keep]


class Caster:
    """The scene's meshes in one world-frame RaycastingScene, with per-geometry labels and
    reflectivities; built once and cast many times."""

    def __init__(self, scene: Scene):
        import open3d as o3d

        meshes = [*scene.objects, *scene.structure]
        if not meshes:
            raise ValueError("scene has no objects and no structure: nothing to scan")
        self._o3d = o3d
        self.rc = o3d.t.geometry.RaycastingScene()
        self.labels = np.empty(len(meshes), np.int32)
        self.refl = np.empty(len(meshes), np.float64)
        for i, m in enumerate(meshes):
            gid = self.rc.add_triangles(
                o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                o3d.core.Tensor(np.asarray(m.faces, np.uint32)),
            )
            self.labels[gid] = i if i < len(scene.objects) else STRUCTURE
            self.refl[gid] = m.reflectivity

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-frame rays, origins (n, 3) or (3,) and unit directions (n, 3) -> hit distance t
        (n,) float32 (inf for a miss), geometry id (n,) uint32 and unit normal (n, 3) float32."""
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        return self.cast_rays(rays)

    def cast_rays(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`cast` for rays (n, 6) float32 C-contiguous, origin then direction."""
        o3d = self._o3d
        n = len(rays)
        t = np.empty(n, np.float32)
        gid = np.empty(n, np.uint32)
        nrm = np.empty((n, 3), np.float32)
        for s in range(0, n, _CHUNK):
            hit = self.rc.cast_rays(o3d.core.Tensor.from_numpy(rays[s : s + _CHUNK]))
            t[s : s + _CHUNK] = hit["t_hit"].numpy()
            gid[s : s + _CHUNK] = hit["geometry_ids"].numpy()
            nrm[s : s + _CHUNK] = hit["primitive_normals"].numpy()
        return t, gid, nrm


@dataclass(frozen=True, eq=False)
class Returns:
    """What the rays of one scan grid return: `keep` (n,) bool rays giving a point, `r` (n,) its
    noisy range along the ray, `intensity` (n,), `label` (n,) int32, `r_max` the farthest valid
    hit (None when nothing was hit)."""

    keep: np.ndarray
    r: np.ndarray
    intensity: np.ndarray
    label: np.ndarray
    r_max: float | None


def grid_returns(
    hits: tuple[np.ndarray, np.ndarray, np.ndarray],
    d: np.ndarray,
    shape: tuple[int, int],
    caster: Caster,
    noise: Noise,
    rng: np.random.Generator,
    min_range: float,
    max_range: float,
    origins: np.ndarray | None = None,
) -> Returns:
    """Steps 1-4 and 6 of the noise model for the rays of a (rows, cols) grid, row-major, azimuth
    wrapping along cols. `hits` from `Caster.cast`; `d` (n, 3) float64 unit directions and
    `origins` (n, 3) (None: one common origin) in the frame of the hits' normals."""
    t, gid, nrm = hits
    n = t.size
    # Fixed-size random draws in a fixed order, so results do not depend on which rays hit.
    eps_range = rng.standard_normal(n)
    u_drop, u_mix, u_where = rng.random(n), rng.random(n), rng.random(n)
    eps_int = rng.standard_normal(n)

    t = t.astype(np.float64)
    valid = np.isfinite(t) & (t >= min_range) & (t <= max_range)
    t = np.where(valid, t, np.nan)
    nrm = nrm.astype(np.float64)
    cos_nd = np.einsum("ij,ij->i", nrm, d)  # signed: normals may face either way
    cos_i = np.abs(cos_nd)

    # 2. grazing dropout
    if noise.grazing_dropout_deg < 90:
        inc = np.degrees(np.arccos(np.clip(cos_i, 0, 1)))
        span = max(noise.grazing_dropout_deg - noise.grazing_onset_deg, 1e-9)
        p_drop = np.clip((inc - noise.grazing_onset_deg) / span, 0, 1)
        valid &= (inc < noise.grazing_dropout_deg) & (u_drop >= p_drop)

    g = np.minimum(gid, len(caster.labels) - 1)
    label = np.where(valid, caster.labels[g], STRUCTURE).astype(np.int32)
    intensity = caster.refl[g] * cos_i * np.exp(-np.nan_to_num(t) / INTENSITY_RANGE) * (1 + 0.02 * eps_int)

    # 3. mixed pixels: grid neighbours (a, b) whose depths jump, the farther hit lying behind the
    # plane of the nearer one (a silhouette, not a slanted surface); both rays straddle the edge.
    r_true = t.copy()  # per-ray range before noise; mixed pixels change it
    if noise.mixed_pixel_fraction > 0:
        a, b = _edges(t, shape)
        near = np.where(t[a] <= t[b], a, b)
        far = a + b - near
        jump = t[far] - t[near]
        num = t[near] * cos_nd[near]  # the far ray meets the near hit's plane at pred
        if origins is not None:
            num = num + np.einsum("ij,ij->i", origins[near] - origins[far], nrm[near])
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = num / np.einsum("ij,ij->i", nrm[near], d[far])
        tol = 0.02 + 0.01 * t[far]
        disc = (jump > np.maximum(MIXED_MIN_JUMP, tol)) & (~(pred > 0) | (t[far] - pred > tol))
        ray = np.concatenate([a[disc], b[disc]])
        partner = np.concatenate([b[disc], a[disc]])
        order = np.lexsort((-np.tile(jump[disc], 2), ray))  # per ray, its biggest jump first
        ray, first = np.unique(ray[order], return_index=True)
        partner = partner[order][first]
        pick = valid[ray] & (u_mix[ray] < noise.mixed_pixel_fraction)
        ray, o = ray[pick], partner[pick]
        w = u_where[ray]
        r_true[ray] = t[ray] + w * (t[o] - t[ray])
        intensity[ray] = (1 - w) * intensity[ray] + w * intensity[o]
        label[ray] = MIXED

    # 4. range noise
    r = r_true + eps_range * (noise.range_sigma + noise.range_sigma_per_m * r_true)
    r_max = float(np.nanmax(t)) if np.any(valid) else None
    return Returns(valid & (r > 0), r, intensity, label, r_max)


def outliers(
    rng: np.random.Generator,
    n_returns: int,
    noise: Noise,
    el_range: tuple[float, float],
    min_range: float,
    r_max: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """5. outliers: `noise.outlier_fraction * n_returns` random directions with elevation uniform in
    `el_range` (radians) and azimuth in 0..2 pi, at a range uniform in min_range..r_max. Returns
    sensor-frame points (k, 3), their azimuths (k,) and intensities (k,), or None when k is 0."""
    n_out = int(round(noise.outlier_fraction * n_returns))
    if not n_out:
        return None
    e = rng.uniform(el_range[0], el_range[1], n_out)
    a = rng.uniform(0, 2 * np.pi, n_out)
    ro = rng.uniform(min_range, max(r_max, min_range + 1e-3), n_out)
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], 1)
    return dirs * ro[:, None], a, rng.uniform(0, 0.3, n_out)


def scan(scene: Scene, pose: np.ndarray, tls: TLS = TLS(), noise: Noise = Noise(), seed: int = 0) -> Scan:
    """Scan `scene` from a station at `pose` (4, 4) sensor -> world. Deterministic in `seed`."""
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite (4, 4) sensor->world matrix, got shape {pose.shape}")
    caster = Caster(scene)
    rng = np.random.default_rng(seed)

    el, az = tls.grid()
    d = directions(el, az)
    shape = d.shape[:2]
    d = d.reshape(-1, 3)
    d_world = np.einsum("ij,kj->ik", d, pose[:3, :3])  # not BLAS: its threads stall a busy 2-core CPU
    ret = grid_returns(caster.cast(pose[:3, 3], d_world), d_world, shape, caster, noise, rng,
                   tls.min_range, tls.max_range)  # fmt: skip
    keep = ret.keep
    points, inten, label = d[keep] * ret.r[keep, None], ret.intensity[keep], ret.label[keep]

    r_max = tls.max_range if ret.r_max is None else ret.r_max
    out = outliers(rng, len(points), noise, (el[0], el[-1]), tls.min_range, r_max)
    if out is not None:
        points = np.vstack([points, out[0]])
        inten = np.concatenate([inten, out[2]])
        label = np.concatenate([label, np.full(len(out[0]), OUTLIER, np.int32)])

    return Scan(
        points=np.ascontiguousarray(points, np.float64),
        intensity=np.clip(inten, 0, 1).astype(np.float32) if noise.intensity else None,
        pose=pose.copy(),
        object_index=label.astype(np.int32),
        rays=len(d),
    )
