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
on a 2-core CPU a 5-object workshop scans in ~0.25-0.35 s end to end (2.3-3.6 M rays/s; the
cast itself is ~40 ms, the rest is numpy noise modelling). `test_scan_speed_and_outputs_are_finite`
in tests/test_synth.py prints the figure for the machine it runs on.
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
    """One station's points.

    points : (n, 3) float64 in the sensor frame (``pose @ [p, 1]`` is the world position), in
        scan-grid order (elevation-major), injected outliers last
    intensity : (n,) float32 in 0..1, or None when `Noise.intensity` is off
    pose : (4, 4) float64 sensor -> world
    object_index : (n,) int32 index into `scene.objects`; -1 structure (floor, walls),
        -2 injected outlier, -3 mixed pixel
    rays : number of rays cast
    """

    points: np.ndarray
    intensity: np.ndarray | None
    pose: np.ndarray
    object_index: np.ndarray
    rays: int


def _edges(t: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (a, b) of flat indices of 4-neighbours on the (n_el, n_az) grid, azimuth wrapping,
    where both rays hit and their depths differ by more than MIXED_MIN_JUMP."""
    idx = np.arange(t.size).reshape(shape)
    a = np.concatenate([idx.ravel(), idx[:-1].ravel()])
    b = np.concatenate([np.roll(idx, -1, axis=1).ravel(), idx[1:].ravel()])
    keep = np.abs(t[a] - t[b]) > MIXED_MIN_JUMP  # False where either is NaN
    return a[keep], b[keep]


def scan(scene: Scene, pose: np.ndarray, tls: TLS = TLS(), noise: Noise = Noise(), seed: int = 0) -> Scan:
    """Scan `scene` from a station at `pose` (4, 4) sensor -> world. Deterministic in `seed`."""
    import open3d as o3d

    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite (4, 4) sensor->world matrix, got shape {pose.shape}")
    meshes = [*scene.objects, *scene.structure]
    if not meshes:
        raise ValueError("scene has no objects and no structure: nothing to scan")
    rng = np.random.default_rng(seed)

    # Cast in the sensor frame: rays start at the origin and hits are t * direction.
    world_to_sensor = np.linalg.inv(pose)
    rc = o3d.t.geometry.RaycastingScene()
    labels = np.empty(len(meshes), np.int32)
    for i, m in enumerate(meshes):
        v = m.vertices @ world_to_sensor[:3, :3].T + world_to_sensor[:3, 3]
        gid = rc.add_triangles(
            o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32))
        )
        labels[gid] = i if i < len(scene.objects) else STRUCTURE

    el, az = tls.grid()
    ce = np.cos(el)[:, None]
    d = np.stack(
        [ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(el)[:, None], (len(el), len(az)))], -1
    )
    shape, n = d.shape[:2], d.shape[0] * d.shape[1]
    rays = np.concatenate([np.zeros((n, 3), np.float32), d.reshape(n, 3).astype(np.float32)], 1)
    t = np.empty(n, np.float32)
    gid = np.empty(n, np.uint32)
    nrm = np.empty((n, 3), np.float32)
    for s in range(0, n, _CHUNK):
        hit = rc.cast_rays(o3d.core.Tensor(rays[s : s + _CHUNK]))
        t[s : s + _CHUNK] = hit["t_hit"].numpy()
        gid[s : s + _CHUNK] = hit["geometry_ids"].numpy()
        nrm[s : s + _CHUNK] = hit["primitive_normals"].numpy()

    # Fixed-size random draws in a fixed order, so results do not depend on which rays hit.
    eps_range = rng.standard_normal(n)
    u_drop, u_mix, u_where = rng.random(n), rng.random(n), rng.random(n)
    eps_int = rng.standard_normal(n)

    t = t.astype(np.float64)
    d = d.reshape(n, 3)
    valid = np.isfinite(t) & (t >= tls.min_range) & (t <= tls.max_range)
    t = np.where(valid, t, np.nan)
    cos_nd = np.einsum("ij,ij->i", nrm.astype(np.float64), d)  # signed: normals may face either way
    cos_i = np.abs(cos_nd)

    # 2. grazing dropout
    if noise.grazing_dropout_deg < 90:
        inc = np.degrees(np.arccos(np.clip(cos_i, 0, 1)))
        span = max(noise.grazing_dropout_deg - noise.grazing_onset_deg, 1e-9)
        p_drop = np.clip((inc - noise.grazing_onset_deg) / span, 0, 1)
        valid &= (inc < noise.grazing_dropout_deg) & (u_drop >= p_drop)

    label = np.where(valid, labels[np.minimum(gid, len(labels) - 1)], STRUCTURE).astype(np.int32)
    refl = np.array([m.reflectivity for m in meshes])[np.minimum(gid, len(meshes) - 1)]
    intensity = refl * cos_i * np.exp(-np.nan_to_num(t) / INTENSITY_RANGE) * (1 + 0.02 * eps_int)

    # 3. mixed pixels: grid neighbours (a, b) whose depths jump, the farther hit lying behind the
    # plane of the nearer one (a silhouette, not a slanted surface); both rays straddle the edge.
    r_true = t.copy()  # per-ray range before noise; mixed pixels change it
    if noise.mixed_pixel_fraction > 0:
        a, b = _edges(t, shape)
        near = np.where(t[a] <= t[b], a, b)
        far = a + b - near
        jump = t[far] - t[near]
        with np.errstate(divide="ignore", invalid="ignore"):  # far ray meets the near plane at pred
            pred = t[near] * cos_nd[near] / np.einsum("ij,ij->i", nrm[near].astype(np.float64), d[far])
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
    keep = valid & (r > 0)
    points = d[keep] * r[keep, None]
    inten = intensity[keep]
    label = label[keep]

    # 5. outliers: random directions in the field of view, range uniform up to the farthest hit
    n_out = int(round(noise.outlier_fraction * len(points)))
    if n_out:
        r_max = float(np.nanmax(t)) if np.any(valid) else tls.max_range
        e = rng.uniform(el[0], el[-1], n_out)
        a = rng.uniform(0, 2 * np.pi, n_out)
        ro = rng.uniform(tls.min_range, max(r_max, tls.min_range + 1e-3), n_out)
        dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], 1)
        points = np.vstack([points, dirs * ro[:, None]])
        inten = np.concatenate([inten, rng.uniform(0, 0.3, n_out)])
        label = np.concatenate([label, np.full(n_out, OUTLIER, np.int32)])

    return Scan(
        points=np.ascontiguousarray(points, np.float64),
        intensity=np.clip(inten, 0, 1).astype(np.float32) if noise.intensity else None,
        pose=pose.copy(),
        object_index=label.astype(np.int32),
        rays=n,
    )
