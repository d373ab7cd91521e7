"""The algorithms behind the register stage (stages/register.py): pairwise global registration
(FPFH + mutual matching + seeded RANSAC, top-view yaw search), point-to-plane ICP with robust
weights, the free-space conflict test, loop checks, the pose graph, and the kiss-icp driver.

Written for repeatability: RANSAC draws from a seeded numpy generator in fixed-size batches, and
ICP uses open3d's exact nearest-neighbour search with sums in a fixed order, so the same inputs give
the same poses bit for bit (open3d 0.20's own RANSAC and ICP differ from run to run here).
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dtpipe import progress
from dtpipe.artifacts import PointCloud
from dtpipe.errors import BadInput
from dtpipe.stages import _o3d
from dtpipe.stages._grid import voxel_index

if TYPE_CHECKING:
    from dtpipe.stages.register import Config

log = logging.getLogger(__name__)

EDGE_SIMILARITY = 0.9  # RANSAC: a sample's edge lengths in the two scans agree within 10 %
RANSAC_BATCH = 4096  # hypotheses drawn at a time: a fixed size, so the draws never depend on threads
RANSAC_KEEP = 3  # distinct RANSAC hypotheses verified per pair
YAW_STEP_DEG = 1.0  # top-view search step
YAW_KEEP = 10  # distinct top-view hypotheses verified per pair
TOP_VIEW_CELLS = 512  # at most this many top-view cells across (coarser cells beyond)
COLUMN_POINTS = 3  # a top-view cell with this many coarse points above each other is vertical structure
CANDIDATE_ICP_ITERATIONS = 10  # coarse ICP of each candidate before it is scored
CANDIDATE_SAMPLE = 5_000  # coarse points of the moving scan in a candidate's ICP and score (it only ranks them)
FINE_SAMPLE = 30_000  # fine points of a scan that move in fine ICP and conflict tests (its whole fine
# grid is the target): a dense station's fine grid holds 100k+ points, a 30k sample as good a fit
CONFLICT_WEIGHT = 5.0  # candidate score = fitness - CONFLICT_WEIGHT * conflict
CONFLICT_RATIO = 3.0  # a pair is unused above CONFLICT_RATIO x the site's lowest conflict ...
CONFLICT_FLOOR = 0.04  # ... unless that is below CONFLICT_FLOOR
BIN_DEG = 1.0  # direction bins of the free-space test
LOOP_DEG = 1.0  # a loop of three pairs agrees when it closes within this and 2 voxels


# ---------------------------------------------------------------------------------------------------
# Geometry


def pose_matrix(numbers: list[float]) -> np.ndarray:
    """(4, 4) float64 from 16 numbers (row-major) or [x, y, z, yaw_deg] (a yaw about Z)."""
    a = np.asarray(numbers, np.float64)
    if a.size == 16:
        return a.reshape(4, 4).copy()
    x, y, z, yaw = a
    T = _yaw(math.radians(yaw))
    T[:3, 3] = x, y, z
    return T


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """points (n, 3) -> (n, 3) float64 transformed by T (4, 4)."""
    return points @ T[:3, :3].T + T[:3, 3]


def _twist(x: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform from a 6-vector (rotation vector, translation)."""
    w, T = x[:3], np.eye(4)
    angle = float(np.linalg.norm(w))
    if angle > 0:
        k = w / angle
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
    T[:3, 3] = x[3:]
    return T


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rigid transforms (k, 4, 4) taking point sets a (k, m, 3) onto b (k, m, 3) in least squares."""
    ca, cb = a.mean(1), b.mean(1)
    H = np.einsum("kmi,kmj->kij", a - ca[:, None], b - cb[:, None])
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.transpose(Vt, (0, 2, 1)), np.transpose(U, (0, 2, 1))
    D = np.tile(np.eye(3), (len(a), 1, 1))
    D[:, 2, 2] = np.where(np.linalg.det(V @ Ut) < 0, -1.0, 1.0)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = V @ D @ Ut
    T[:, :3, 3] = cb - np.einsum("kij,kj->ki", T[:, :3, :3], ca)
    return T


def _information(q: np.ndarray) -> np.ndarray:
    """(6, 6) information matrix of an alignment from its matched target points q (m, 3): the sum of
    G^T G with G = [[q]x^T | I], as open3d's get_information_matrix_from_point_clouds (rotation
    first), in closed form and summed in a fixed order."""
    s = q.sum(axis=0)
    cross = np.array([[0, -s[2], s[1]], [s[2], 0, -s[0]], [-s[1], s[0], 0]])
    info = np.zeros((6, 6))
    info[:3, :3] = np.einsum("ni,ni->", q, q) * np.eye(3) - np.einsum("ni,nj->ij", q, q)
    info[:3, 3:], info[3:, :3] = cross, cross.T
    info[3:, 3:] = len(q) * np.eye(3)
    return info


def _angle_deg(T: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(T[:3, :3]) - 1) / 2))))


def _distinct(Ts: list[np.ndarray], T: np.ndarray, angle_deg: float, shift: float) -> bool:
    return all(
        _angle_deg(np.linalg.inv(U) @ T) > angle_deg or np.linalg.norm(U[:3, 3] - T[:3, 3]) > shift
        for U in Ts
    )


class _Nearest:
    """Exact nearest neighbours in a fixed point set (any dimension); deterministic."""

    def __init__(self, o3d: Any, ref: np.ndarray):
        self._o3d = o3d
        self._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(ref, np.float64)))
        self._nns.knn_index()

    def __call__(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index (n,) int64 and squared distance (n,) of each query row's nearest reference row."""
        i, d2 = self._nns.knn_search(self._o3d.core.Tensor(np.ascontiguousarray(query, np.float64)), 1)
        return i.numpy()[:, 0], d2.numpy()[:, 0]


@dataclass
class _Grid:
    """A scan on one voxel grid: points and normals (n, 3) in one frame, and their neighbour index."""

    points: np.ndarray
    normals: np.ndarray
    nearest: _Nearest


@dataclass(frozen=True)
class _Fit:
    """One alignment: T (4, 4) source -> target, fitness, RMSE (m), matched target points (m, 3)."""

    T: np.ndarray
    fitness: float
    rmse: float
    matched: np.ndarray


class _Diverged(Exception):
    """ICP found no unique answer (degenerate geometry) or a non-finite one."""


def _grid(o3d: Any, points: np.ndarray, voxel: float, eye: np.ndarray | None) -> _Grid:
    """Voxel centroids with normals (turned towards `eye`, the scanner, when known)."""
    pc = _o3d.cloud(points).voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    if eye is not None:
        pc.orient_normals_towards_camera_location(eye)
    pts = np.asarray(pc.points).copy()
    return _Grid(pts, np.asarray(pc.normals).copy(), _Nearest(o3d, pts))


def _held(points: np.ndarray, eye: np.ndarray | None, voxel: float) -> np.ndarray:
    """Which of a scan's points (n, 3) have company: another return in their `voxel` cube (the grid
    anchored at the origin) -> bool (n,). A lone return is a stray (an outlier, a mixed pixel) where
    the scan is dense; where it is not (far from the scanner `eye`, 1 m range bands in which fewer
    than half the points have company) every point counts. With no scanner, the test holds over the
    whole scan or not at all."""
    _, cell = voxel_index(points.astype(np.float64), voxel)
    held = np.bincount(cell)[cell] >= 2
    if eye is None:
        return held if held.mean() >= 0.5 else np.ones(len(points), bool)
    band = np.linalg.norm(points - eye, axis=1).astype(np.int64)
    share = np.bincount(band, weights=held) / np.maximum(np.bincount(band), 1)
    return held | (share[band] < 0.5)


def _evaluate(src: np.ndarray, target: _Grid, T: np.ndarray, dist: float) -> _Fit:
    j, d2 = target.nearest(_moved(src, T))
    ok = d2 <= dist * dist
    rmse = float(np.sqrt(d2[ok].mean())) if ok.any() else 0.0
    return _Fit(T, float(ok.mean()) if len(ok) else 0.0, rmse, target.points[j[ok]])


def _icp(src: np.ndarray, target: _Grid, T0: np.ndarray, dist: float, iterations: int) -> _Fit:
    """Point-to-plane ICP of src (n, 3) onto `target` from T0 (4, 4), matching within `dist`; residuals
    are weighted by Tukey's biweight at dist / 3, so that mixed pixels, partial overlap and the far
    side of thin parts do not pull the answer.

    Fitness 0 when fewer than 6 points match; _Diverged when the matches leave a motion free (a
    plane, a line) or the step is not finite.
    """
    T = T0.copy()
    for _ in range(iterations):
        p = _moved(src, T)
        j, d2 = target.nearest(p)
        ok = d2 <= dist * dist
        if ok.sum() < 6:
            return _Fit(T, 0.0, 0.0, np.zeros((0, 3)))
        p, q, n = p[ok], target.points[j[ok]], target.normals[j[ok]]
        r = np.einsum("ij,ij->i", p - q, n)
        w = np.clip(1 - (r * (3 / dist)) ** 2, 0, None) ** 2  # Tukey's biweight at dist / 3
        J = np.concatenate([np.cross(p, n), n], axis=1)
        A = np.einsum("ni,n,nj->ij", J, w, J)
        b = -np.einsum("ni,n->i", J, w * r)
        eig = np.linalg.eigvalsh(A)
        if not eig[0] > 1e-10 * eig[-1]:
            raise _Diverged(f"degenerate geometry: {int(ok.sum())} matches leave a motion unconstrained")
        x = np.linalg.solve(A, b)
        if not np.isfinite(x).all():
            raise _Diverged("the ICP step is not finite")
        T = _twist(x) @ T
        if np.linalg.norm(x[:3]) < 1e-6 and np.linalg.norm(x[3:]) < 1e-5:  # 0.2 arcsec, 0.01 mm
            break
    return _evaluate(src, target, T, dist)


def _ransac(
    ps: np.ndarray, pt: np.ndarray, dist: float, config: Config, rng: np.random.Generator
) -> list[np.ndarray]:
    """Up to RANSAC_KEEP distinct rigid transforms (4, 4) taking ps onto pt (m, 3, matched pairs), best first.

    Each hypothesis comes from 3 pairs whose edge lengths agree (EDGE_SIMILARITY) and that land
    within `dist`; it scores the share of all pairs within `dist`, then their RMSE.
    """
    m = len(ps)
    found: list[tuple[float, float, np.ndarray]] = []  # (inlier share, rmse, T)
    done, need = 0, config.ransac_iterations
    while done < need and m >= 3:
        k = min(RANSAC_BATCH, config.ransac_iterations - done)
        idx = rng.integers(0, m, (k, 3))
        done += k
        a, b = ps[idx], pt[idx]
        ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        for u, v in ((0, 1), (0, 2), (1, 2)):
            ds, dt = np.linalg.norm(a[:, u] - a[:, v], axis=1), np.linalg.norm(b[:, u] - b[:, v], axis=1)
            ok &= (ds >= EDGE_SIMILARITY * dt) & (dt >= EDGE_SIMILARITY * ds) & (ds > 0)
        if not ok.any():
            continue
        T = _kabsch(a[ok], b[ok])
        land = np.linalg.norm(
            np.einsum("kij,knj->kni", T[:, :3, :3], a[ok]) + T[:, None, :3, 3] - b[ok], axis=2
        )
        T = T[(land <= dist).all(axis=1)]
        chunk = max(1, min(256, 2**20 // m))  # hypotheses scored at once, a few tens of MB
        for s in range(0, len(T), chunk):
            Tc = T[s : s + chunk]
            r2 = ((np.einsum("kij,nj->kni", Tc[:, :3, :3], ps) + Tc[:, None, :3, 3] - pt) ** 2).sum(2)
            inl = r2 <= dist * dist
            fit = inl.sum(1) / m
            rmse = np.sqrt(np.where(inl, r2, 0).sum(1) / np.maximum(inl.sum(1), 1))
            for i in np.lexsort((rmse, -fit))[: 4 * RANSAC_KEEP]:
                found.append((float(fit[i]), float(rmse[i]), Tc[i]))
        found.sort(key=lambda f: (-f[0], f[1]))
        del found[16 * RANSAC_KEEP :]
        if found and found[0][0] > 0:
            miss = 1 - found[0][0] ** 3
            if miss <= 0:
                break
            need = min(need, math.ceil(math.log(1 - config.ransac_confidence) / math.log(miss)))
    out: list[np.ndarray] = []
    for fit, _, T in found:
        inl = np.linalg.norm(_moved(ps, T) - pt, axis=1) <= dist
        if fit > 0 and inl.sum() >= 3:
            T = _kabsch(ps[inl][None], pt[inl][None])[0]  # least squares on all its inliers
        if fit > 0 and _distinct(out, T, 5.0, 2 * dist):
            out.append(T)
        if len(out) == RANSAC_KEEP:
            break
    return out


def _columns(points: np.ndarray, cell: float) -> np.ndarray:
    """xy centres (m, 2) of the `cell` top-view cells holding vertical structure (>= COLUMN_POINTS points)."""
    ij = np.floor(points[:, :2] / cell).astype(np.int64)
    cells, count = np.unique(ij, axis=0, return_counts=True)
    return (cells[count >= COLUMN_POINTS] + 0.5) * cell


def _fft_size(need: int) -> int:
    """The smallest even n >= need whose only prime factors are 2, 3 and 5 (fast FFT sizes)."""
    n = need + need % 2
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 2


def _top_view(pj: np.ndarray, pi: np.ndarray, cell: float) -> list[np.ndarray]:
    """Up to YAW_KEEP distinct yaw-and-shift transforms (4, 4) taking levelled scan j onto scan i.

    pj, pi : (n, 3) coarse-grid points. Every YAW_STEP_DEG, the top views of their vertical structure
    (`cell` cells) are cross-correlated (FFT); the best shifts are the candidates, and the height comes
    from the cross-correlation of their height histograms (floors and ceilings).
    """
    cj, ci = _columns(pj, cell), _columns(pi, cell)
    if len(cj) < 3 or len(ci) < 3:
        return []
    # Each top view centred on its structure, j's turned about its centre: the images hold both
    # scans' reach, so a shift never wraps around (a huge site gets coarser top-view cells).
    mj, mi = np.median(cj, axis=0), np.median(ci, axis=0)
    cj, ci = cj - mj, ci - mi
    reach = float(
        np.quantile(np.linalg.norm(ci, axis=1), 0.99) + np.quantile(np.linalg.norm(cj, axis=1), 0.99)
    )
    step = max(cell, 2 * reach / (TOP_VIEW_CELLS - 4))
    n = _fft_size(math.ceil(2 * reach / step) + 4)
    half = n // 2

    def raster(xy: np.ndarray) -> np.ndarray:
        ij = np.floor(xy / step).astype(np.int64) + half
        ok = ((ij >= 0) & (ij < n)).all(axis=1)
        img = np.zeros((n, n), np.float32)
        img[ij[ok, 0], ij[ok, 1]] = 1.0
        return img

    Fi = np.fft.rfft2(raster(ci))
    yaws = np.radians(np.arange(0.0, 360.0, YAW_STEP_DEG))
    peaks: list[tuple[float, float, float, float]] = []  # (overlap, yaw, tx, ty)
    for s in range(0, len(yaws), 30):
        batch = yaws[s : s + 30]
        imgs = np.stack([raster(cj @ _yaw(y)[:2, :2].T) for y in batch])
        corr = np.fft.irfft2(Fi[None] * np.conj(np.fft.rfft2(imgs)), s=(n, n))
        for y, c in zip(batch, corr, strict=True):
            R2 = _yaw(y)[:2, :2]
            for _ in range(2):  # the two best shifts at this yaw, 7 cells apart at least
                a, b = np.unravel_index(int(np.argmax(c)), c.shape)
                shift = np.array([(a + half) % n - half, (b + half) % n - half]) * step
                t = mi + shift - R2 @ mj  # p_i = R (p_j - mj) + shift + mi
                peaks.append((float(c[a, b]), float(y), float(t[0]), float(t[1])))
                c[np.ix_(np.arange(a - 3, a + 4) % n, np.arange(b - 3, b + 4) % n)] = -np.inf
    peaks.sort(key=lambda p: (-p[0], p[1]))
    # height: the shift that best overlaps the two height histograms
    lo = min(pi[:, 2].min(), pj[:, 2].min())
    bins = np.arange(lo, max(pi[:, 2].max(), pj[:, 2].max()) + 2 * cell, cell / 4)
    hi_, hj = np.histogram(pi[:, 2], bins)[0], np.histogram(pj[:, 2], bins)[0]
    zc = np.correlate(hi_.astype(float), hj.astype(float), "full")
    tz = (int(np.argmax(zc)) - (len(hj) - 1)) * cell / 4
    out: list[np.ndarray] = []
    for _, y, tx, ty in peaks:
        T = _yaw(y)
        T[:3, 3] = tx, ty, tz
        if _distinct(out, T, 4.0, 3 * step):
            out.append(T)
        if len(out) == YAW_KEEP:
            break
    return out


class _FreeSpace:
    """What one scanner saw through: per BIN_DEG direction bin, the nearest return; nearer is empty."""

    def __init__(self, points: np.ndarray):
        """points : (n, 3) in the scanner's own frame."""
        self.near = np.full(self._size(), np.inf)
        r, key = self._bins(points)
        np.minimum.at(self.near, key, r)

    @staticmethod
    def _size() -> int:
        return int(math.ceil(360 / BIN_DEG) + 1) * int(math.ceil(180 / BIN_DEG) + 1)

    @staticmethod
    def _bins(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.linalg.norm(points, axis=1)
        step = math.radians(BIN_DEG)
        az = np.floor((np.arctan2(points[:, 1], points[:, 0]) + math.pi) / step).astype(np.int64)
        el = np.floor((np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-12), -1, 1)) + math.pi / 2) / step)
        return r, az * int(math.ceil(180 / BIN_DEG) + 1) + el.astype(np.int64)

    def conflicts(self, points: np.ndarray, tol: float) -> float:
        """Share of points (n, 3, this scanner's frame) nearer than its nearest return by more than tol."""
        if not len(points):
            return 0.0
        r, key = self._bins(points)
        near = self.near[key]
        return float(((r < near - tol) & np.isfinite(near)).mean())


# ---------------------------------------------------------------------------------------------------
# Methods


def _sensor(cloud: PointCloud) -> np.ndarray | None:
    """The one scanner pose (4, 4) in the cloud's frame, or None (none or several)."""
    return cloud.sensors[0] if len(cloud.sensors) == 1 else None


@dataclass
class Scan:
    """A scan being registered: its cloud, its starting pose and its grids (built on demand)."""

    cloud: PointCloud
    pose: np.ndarray
    coarse: _Grid | None = None
    fine: _Grid | None = None
    features: tuple[np.ndarray, _Nearest] | None = None
    free: _FreeSpace | None = None
    held: np.ndarray | None = None
    sample: np.ndarray | None = None

    @property
    def name(self) -> str:
        return self.cloud.name


@dataclass
class _Pair:
    i: int
    j: int
    fit: _Fit | None  # scan j onto scan i; None when nothing aligned
    conflict: float
    why: str = ""


class Registration:
    """The methods and what they share: open3d, the config, the scans, and the report they fill in."""

    def __init__(self, o3d: Any, config: Config, scans: list[Scan]):
        self.o3d, self.config, self.scans = o3d, config, scans
        self.dist = config.max_correspondence or 2 * config.fine_voxel
        self.pairs: list[dict[str, Any]] = []
        self.refinement: list[dict[str, Any]] = []
        self.failed: dict[int, str] = {}  # scan index -> why it did not register

    # ---- per-scan data

    def points(self, s: Scan) -> np.ndarray:
        """The scan's points that have company (`_held` on the fine grid): what every grid is built
        from. Strays left in would weigh most in scans thinned while read (ingest.voxel), which keep
        every lone return but thin the surfaces, and mislead features, top views and free space."""
        if s.held is None:
            S = _sensor(s.cloud)
            eye = None if S is None else S[:3, 3]
            s.held = s.cloud.points[_held(s.cloud.points, eye, self.config.fine_voxel)]
        return s.held

    def coarse(self, s: Scan) -> _Grid:
        if s.coarse is None:
            S = _sensor(s.cloud)
            s.coarse = _grid(self.o3d, self.points(s), self.config.voxel, None if S is None else S[:3, 3])
        return s.coarse

    def fine(self, s: Scan) -> _Grid:
        if s.fine is None:
            s.fine = _grid(self.o3d, self.points(s), self.config.fine_voxel, None)
        return s.fine

    def sample(self, s: Scan) -> np.ndarray:
        """At most FINE_SAMPLE of the scan's fine points, evenly through the grid: what moves in fine ICP."""
        if s.sample is None:
            pts = self.fine(s).points
            s.sample = pts[:: -(-len(pts) // FINE_SAMPLE)] if len(pts) > FINE_SAMPLE else pts
        return s.sample

    def features(self, s: Scan) -> tuple[np.ndarray, _Nearest]:
        if s.features is None:
            g = self.coarse(s)
            f = self.o3d.pipelines.registration.compute_fpfh_feature(
                _o3d.cloud(g.points, g.normals),
                self.o3d.geometry.KDTreeSearchParamHybrid(radius=5 * self.config.voxel, max_nn=100),
            )
            data = np.asarray(f.data).T.copy()
            s.features = (data, _Nearest(self.o3d, data))
        return s.features

    def conflict(self, i: int, j: int, T: np.ndarray) -> float:
        """Mean share of each scan's fine points in the other scanner's seen free space, T: j -> i."""
        si, sj = self.scans[i], self.scans[j]
        Si, Sj = _sensor(si.cloud), _sensor(sj.cloud)
        if Si is None or Sj is None:
            return 0.0
        for s, S in ((si, Si), (sj, Sj)):
            if s.free is None:
                s.free = _FreeSpace(_moved(self.fine(s).points, np.linalg.inv(S)))
        tol = 2 * self.config.voxel
        a = sj.free.conflicts(_moved(self.sample(si), np.linalg.inv(T @ Sj)), tol)  # type: ignore[union-attr]
        b = si.free.conflicts(_moved(self.sample(sj), np.linalg.inv(Si) @ T), tol)  # type: ignore[union-attr]
        return (a + b) / 2

    # ---- shared steps

    def two_step_icp(self, s: Scan, coarse: _Grid, fine: _Grid, T0: np.ndarray) -> _Fit:
        """ICP of scan s (its own frame) from T0: on the coarse grid within 2 voxels, then on the fine grid."""
        c = self.config
        T = _icp(self.coarse(s).points, coarse, T0, 2 * c.voxel, c.icp_iterations).T
        return _icp(self.sample(s), fine, T, self.dist, c.icp_iterations)

    def world_grid(self, indices: list[int], poses: dict[int, np.ndarray], fine: bool) -> _Grid:
        """The grids of scans `indices`, moved into the world frame by `poses`, as one target."""
        grids = [(self.fine if fine else self.coarse)(self.scans[i]) for i in indices]
        pts = np.concatenate([_moved(g.points, poses[i]) for g, i in zip(grids, indices, strict=True)])
        nrm = np.concatenate([g.normals @ poses[i][:3, :3].T for g, i in zip(grids, indices, strict=True)])
        return _Grid(pts, nrm, _Nearest(self.o3d, pts))

    def onto(self, k: int, others: list[int], poses: dict[int, np.ndarray], T0: np.ndarray) -> _Fit:
        return self.two_step_icp(
            self.scans[k], self.world_grid(others, poses, False), self.world_grid(others, poses, True), T0
        )

    def refine_onto_rest(self, poses: dict[int, np.ndarray], fixed: int) -> None:
        """One ICP per scan (but `fixed`) onto all the other kept scans, in order; updates `poses`."""
        for k in progress.track([k for k in poses if k != fixed], note="refining"):
            name = self.scans[k].name
            try:
                fit = self.onto(k, [o for o in poses if o != k], poses, poses[k])
            except _Diverged as e:
                log.warning("%s: refinement onto the other scans skipped: %s", name, e)
                continue
            self.refinement.append({"scan": name, "onto": "rest", "fitness": fit.fitness, "rmse": fit.rmse})
            if fit.fitness >= self.config.min_fitness:
                poses[k] = fit.T
            else:
                log.warning("%s: refinement fitness %.2f is below min_fitness; pose kept", name, fit.fitness)

    # ---- tls

    def pair(self, i: int, j: int) -> _Pair:
        """Register scan j onto scan i globally (T: j's frame -> i's frame)."""
        si, sj, c = self.scans[i], self.scans[j], self.config
        ci, cj = self.coarse(si), self.coarse(sj)
        if min(len(ci.points), len(cj.points)) < 6:
            return _Pair(i, j, None, 0.0, "fewer than 6 points on the coarse grid")
        (fi, index_i), (fj, index_j) = self.features(si), self.features(sj)
        j_to_i, _ = index_i(fj)
        i_to_j, _ = index_j(fi)
        src = np.arange(len(fj))
        mutual = i_to_j[j_to_i] == src
        if mutual.sum() >= 9:  # as open3d does: all matches when too few are mutual
            src = src[mutual]
        rng = np.random.default_rng([c.seed, i, j])
        candidates = _ransac(cj.points[src], ci.points[j_to_i[src]], 1.5 * c.voxel, c, rng)
        if c.levelled:
            candidates += _top_view(cj.points, ci.points, c.voxel)
        fine_i = self.fine(si)
        moving = cj.points[:: -(-len(cj.points) // CANDIDATE_SAMPLE)]
        best: tuple[float, np.ndarray] | None = None
        for T0 in candidates:
            try:
                T = _icp(moving, ci, T0, 2 * c.voxel, CANDIDATE_ICP_ITERATIONS).T
            except _Diverged:
                continue
            score = _evaluate(moving, fine_i, T, self.dist).fitness - CONFLICT_WEIGHT * self.conflict(
                i, j, T
            )
            if best is None or score > best[0]:
                best = (score, T)
        if best is None:
            return _Pair(i, j, None, 0.0, "no candidate alignment")
        try:
            fit = self.two_step_icp(sj, ci, fine_i, best[1])
        except _Diverged as e:
            return _Pair(i, j, None, 0.0, str(e))
        return _Pair(i, j, fit, self.conflict(i, j, fit.T))

    def tls(self) -> dict[int, np.ndarray]:
        c, n = self.config, len(self.scans)
        edges: dict[tuple[int, int], _Fit] = {}
        best = np.zeros(n)  # each scan's best pair fitness (among pairs without conflicts)
        clashes = np.zeros(n)  # each scan's worst conflict among pairs fit enough but conflicting
        scores: dict[tuple[int, int], float] = {}
        all_pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
        with progress.scaled(0.0, 0.8):
            results = [self.pair(i, j) for i, j in progress.track(all_pairs, note="pairs")]
        # Conflicts have a floor set by the scanner (mixed pixels, outliers, moving things): a pair far
        # above this site's best pair is a mirror image, even when below max_conflict.
        typical = [p.conflict for p in results if p.fit is not None and p.fit.fitness >= c.min_fitness]
        limit = c.max_conflict
        if typical:
            limit = min(limit, max(CONFLICT_FLOOR, CONFLICT_RATIO * min(typical)))
        for p in results:
            i, j = p.i, p.j
            a, b = self.scans[i].name, self.scans[j].name
            if p.fit is None:
                log.info("%s <- %s: not registered (%s)", a, b, p.why)
                self.pairs.append(
                    {"a": a, "b": b, "fitness": 0.0, "rmse": 0.0, "conflict": 0.0, "used": False}
                )
                continue
            f = p.fit
            ok = f.fitness >= c.min_fitness and p.conflict <= limit
            log.info(
                "%s <- %s: fitness %.2f, RMSE %.3f m, conflict %.3f%s",
                a,
                b,
                f.fitness,
                f.rmse,
                p.conflict,
                "" if ok else " (not used)",
            )
            self.pairs.append(
                {"a": a, "b": b, "fitness": f.fitness, "rmse": f.rmse, "conflict": p.conflict, "used": False}
            )
            if p.conflict <= limit:
                best[[i, j]] = np.maximum(best[[i, j]], f.fitness)
            elif f.fitness >= c.min_fitness:
                clashes[[i, j]] = np.maximum(clashes[[i, j]], p.conflict)
            if ok:
                edges[(i, j)] = f
                scores[(i, j)] = f.fitness - CONFLICT_WEIGHT * p.conflict

        contradicted: set[int] = set()
        for i, j, k in self.inconsistent(edges, scores):
            a, b = self.scans[i].name, self.scans[j].name
            log.info("%s <- %s: not used, contradicted by its loops through %s", a, b, self.scans[k].name)
            del edges[(i, j)]
            contradicted |= {i, j}

        # The scans linked to the first one or, if it links to none, the largest linked group.
        groups = _components(n, list(edges))
        group = groups[0]
        if len(group) == 1 and n > 1:
            group = max(groups, key=len)
        ref = min(group)
        for k in range(n):
            if k in group:
                continue
            if best[k] < c.min_fitness and clashes[k] > 0:
                why = (
                    f"its alignments that fit put up to {clashes[k]:.0%} of the points where the other "
                    f"scanner saw empty space (more than {limit:.0%})"
                )
            elif best[k] < c.min_fitness:
                why = f"fitness {best[k]:.2f} against every other scan, below min_fitness {c.min_fitness}"
            elif k in contradicted:
                why = (
                    f"its pairs (best fitness {best[k]:.2f}) disagree with the loops through the other scans"
                )
            else:
                why = f"its pairs link it only to scans outside the group of {self.scans[ref].name}"
            self.failed[k] = why
        edges = {e: f for e, f in edges.items() if e[0] in group}
        tree = _spanning_tree(ref, {e: scores[e] for e in edges})
        poses = {ref: self.scans[ref].pose.copy()}
        for i, j in tree:  # in the order they join the tree
            if i in poses:
                poses[j] = poses[i] @ edges[(i, j)].T
            else:
                poses[i] = poses[j] @ np.linalg.inv(edges[(i, j)].T)
        used = set(tree)
        if len(edges) > len(tree):
            poses, used = self.pose_graph(poses, ref, edges, used)
        names = {s.name: k for k, s in enumerate(self.scans)}
        for p in self.pairs:
            p["used"] = (names[p["a"]], names[p["b"]]) in used
        progress.report(0.85, "pose graph")
        if c.refine and len(poses) > 2:
            with progress.scaled(0.85, 0.15):
                self.refine_onto_rest(poses, ref)
        return poses

    def inconsistent(
        self, edges: dict[tuple[int, int], _Fit], scores: dict[tuple[int, int], float]
    ) -> list[tuple[int, int, int]]:
        """Pairs to drop because the loops of three scans they close disagree: (i, j, a third scan).

        One at a time, the pair with the most disagreeing loops beyond agreeing ones (ties: the lower
        score) goes, until no pair has more disagreeing loops than agreeing ones.
        """
        edges = dict(edges)
        T = {e: f.T for e, f in edges.items()}
        T.update({(j, i): np.linalg.inv(f.T) for (i, j), f in edges.items()})
        dropped = []
        while True:
            votes = {e: [0, 0, -1] for e in edges}  # agree, disagree, a disagreeing third scan
            nodes = sorted({k for e in edges for k in e})
            for a, b, c in itertools.combinations(nodes, 3):
                if (a, b) not in edges or (b, c) not in edges or (a, c) not in edges:
                    continue
                D = np.linalg.inv(T[(a, c)]) @ T[(a, b)] @ T[(b, c)]
                ok = _angle_deg(D) <= LOOP_DEG and np.linalg.norm(D[:3, 3]) <= 2 * self.config.voxel
                for e, third in (((a, b), c), ((b, c), a), ((a, c), b)):
                    votes[e][0 if ok else 1] += 1
                    if not ok:
                        votes[e][2] = third
            worst = max(edges, key=lambda e: (votes[e][1] - votes[e][0], -scores[e]), default=None)
            if worst is None or votes[worst][1] <= votes[worst][0]:
                return dropped
            dropped.append((*worst, votes[worst][2]))
            del edges[worst]

    def pose_graph(
        self, poses: dict[int, np.ndarray], ref: int, edges: dict[tuple[int, int], _Fit], tree: set
    ) -> tuple[dict[int, np.ndarray], set]:
        """Optimise `poses` over every kept pair: tree edges certain, the others loop closures that
        the line process may prune. Returns the poses and the pairs left in the graph."""
        reg = self.o3d.pipelines.registration
        order = sorted(poses, key=lambda k: (k != ref, k))  # the reference is node 0
        node = {k: i for i, k in enumerate(order)}
        world = poses[ref]
        graph = reg.PoseGraph()
        for k in order:
            graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(world) @ poses[k]))
        for (i, j), f in edges.items():  # source j, target i
            graph.edges.append(
                reg.PoseGraphEdge(
                    node[j], node[i], f.T, _information(f.matched), uncertain=(i, j) not in tree
                )
            )
        reg.global_optimization(
            graph,
            reg.GlobalOptimizationLevenbergMarquardt(),
            reg.GlobalOptimizationConvergenceCriteria(),
            reg.GlobalOptimizationOption(
                max_correspondence_distance=self.dist, edge_prune_threshold=0.25, reference_node=0
            ),
        )
        kept = {(order[e.target_node_id], order[e.source_node_id]) for e in graph.edges}
        pruned = sorted(set(edges) - kept)
        if pruned:
            log.info(
                "pose graph pruned %s",
                ", ".join(f"{self.scans[i].name} <- {self.scans[j].name}" for i, j in pruned),
            )
        return {k: world @ np.asarray(graph.nodes[node[k]].pose) for k in order}, kept

    # ---- icp

    def icp(self) -> dict[int, np.ndarray]:
        """Each scan from its given pose onto the kept scans before it (the first stays), then onto the rest."""
        c = self.config
        poses = {0: self.scans[0].pose.copy()}
        with progress.scaled(0.0, 0.5):
            for k in progress.track(range(1, len(self.scans)), note="ICP"):
                s, before = self.scans[k], list(poses)
                try:
                    fit = self.onto(k, before, poses, s.pose)
                except _Diverged as e:
                    self.failed[k] = f"ICP onto the scans before it diverged: {e}"
                    continue
                self.refinement.append(
                    {"scan": s.name, "onto": "previous", "fitness": fit.fitness, "rmse": fit.rmse}
                )
                log.info(
                    "%s onto the %d scans before it: fitness %.2f, RMSE %.3f m",
                    s.name,
                    len(before),
                    fit.fitness,
                    fit.rmse,
                )
                if fit.fitness < c.min_fitness:
                    self.failed[k] = (
                        f"fitness {fit.fitness:.2f} against the scans before it, below min_fitness {c.min_fitness}"
                    )
                else:
                    poses[k] = fit.T

        if c.refine and len(poses) > 2:
            with progress.scaled(0.5, 0.5):
                self.refine_onto_rest(poses, 0)
        return poses

    # ---- kiss-icp

    def kiss(self) -> dict[int, np.ndarray]:
        """KISS-ICP over the scans in order, each then checked against the previous kept one."""
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import (
            AdaptiveThresholdConfig,
            DataConfig,
            MappingConfig,
            RegistrationConfig,
        )
        from kiss_icp.kiss_icp import KissICP

        c = self.config
        sensors = [_sensor(s.cloud) for s in self.scans]
        sensors = [np.eye(4) if S is None else S for S in sensors]
        voxel = c.kiss_voxel_size or _kiss_voxel(self.scans[0].cloud.points, sensors[0], c.kiss_max_range)
        odometry = KissICP(
            KISSConfig(  # every section given, so no kiss_icp_* environment variable changes it
                out_dir="results",
                data=DataConfig(max_range=c.kiss_max_range, min_range=c.kiss_min_range, deskew=False),
                mapping=MappingConfig(voxel_size=voxel, max_points_per_voxel=20),
                registration=RegistrationConfig(
                    max_num_iterations=500, convergence_criterion=1e-4, max_num_threads=1
                ),
                adaptive_threshold=AdaptiveThresholdConfig(initial_threshold=2.0, min_motion_th=0.1),
            )
        )
        world = self.scans[0].pose @ sensors[0]
        poses = {}
        with progress.scaled(0.0, 0.8):
            for k, s in enumerate(progress.track(self.scans, note="kiss-icp")):
                frame = _moved(s.cloud.points.astype(np.float64), np.linalg.inv(sensors[k]))
                odometry.register_frame(frame, np.zeros(len(frame)))
                poses[k] = world @ odometry.last_pose @ np.linalg.inv(sensors[k])
                if not np.isfinite(poses[k]).all():
                    raise BadInput(
                        s.name,
                        "kiss-icp diverged (a non-finite pose)",
                        fix="check kiss_voxel_size and the frame order",
                    )
        dist = max(self.dist, voxel)
        kept, prev = {0: poses[0]}, 0
        for k in range(1, len(self.scans)):
            a, b = self.scans[prev], self.scans[k]
            target = self.world_grid([prev], poses, True)
            fit = _evaluate(self.fine(b).points, target, poses[k], dist)
            ok = fit.fitness >= c.min_fitness
            log.info("%s <- %s: fitness %.2f, RMSE %.3f m", a.name, b.name, fit.fitness, fit.rmse)
            self.pairs.append(
                {"a": a.name, "b": b.name, "fitness": fit.fitness, "rmse": fit.rmse, "used": ok}
            )
            if ok:
                kept[k], prev = poses[k], k
            else:
                self.failed[k] = (
                    f"fitness {fit.fitness:.2f} against {a.name} after kiss-icp, below min_fitness {c.min_fitness}"
                )
        return kept


def _kiss_voxel(points: np.ndarray, sensor: np.ndarray, max_range: float) -> float:
    """kiss-icp's map voxel from the data: 1 % of the first frame's 95th-percentile range (capped at
    max_range), as kiss-icp's max_range / 100 but for the ranges the sensor actually sees, so an
    indoor frame (walls ~10 m away) gets 0.1 m voxels, not 1 m."""
    r = np.linalg.norm(np.asarray(points, np.float64) - sensor[:3, 3], axis=1)
    return max(0.02, min(max_range, float(np.percentile(r, 95)) if len(r) else max_range) / 100.0)


def _components(n: int, edges: list[tuple[int, int]]) -> list[set[int]]:
    """Connected groups of 0..n-1, ordered by their first member."""
    parent = list(range(n))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for i, j in edges:
        parent[root(i)] = root(j)
    groups: dict[int, set[int]] = {}
    for k in range(n):
        groups.setdefault(root(k), set()).add(k)
    return sorted(groups.values(), key=min)


def _spanning_tree(ref: int, weights: dict[tuple[int, int], float]) -> list[tuple[int, int]]:
    """Maximum spanning tree from `ref` (Prim): edges (i, j), i < j, in the order they join."""
    inside, tree = {ref}, []
    while True:
        cands = [(w, e) for e, w in weights.items() if (e[0] in inside) != (e[1] in inside)]
        if not cands:
            return tree
        _, e = max(cands, key=lambda c: (c[0], -c[1][0], -c[1][1]))
        tree.append(e)
        inside |= set(e)
