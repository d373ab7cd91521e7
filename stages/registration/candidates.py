"""Candidate alignments of one scan onto another with no guess: seeded RANSAC over matched
features, and a search over every yaw of the top views of levelled scans."""

from __future__ import annotations

import math

import numpy as np

from dtpipe.stages.registration.geometry import distinct, kabsch, moved, yaw

EDGE_SIMILARITY = 0.9  # RANSAC: a sample's edge lengths in the two scans agree within 10 %
RANSAC_BATCH = 4096  # hypotheses drawn at a time: a fixed size, so the draws never depend on threads
RANSAC_KEEP = 3  # distinct RANSAC hypotheses verified per pair
YAW_STEP_DEG = 1.0  # top-view search step
YAW_KEEP = 10  # distinct top-view hypotheses verified per pair
TOP_VIEW_CELLS = 512  # at most this many top-view cells across (coarser cells beyond)
COLUMN_POINTS = 3  # a top-view cell with this many coarse points above each other is vertical structure


def ransac(
    ps: np.ndarray,
    pt: np.ndarray,
    dist: float,
    iterations: int,
    confidence: float,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """Up to RANSAC_KEEP distinct rigid transforms (4, 4) taking ps onto pt (m, 3, matched pairs), best first.

    Each hypothesis comes from 3 pairs whose edge lengths agree (EDGE_SIMILARITY) and that land
    within `dist`; it scores the share of all pairs within `dist`, then their RMSE. At most
    `iterations` hypotheses, fewer once a better one is less likely than 1 - `confidence`.
    """
    m = len(ps)
    found: list[tuple[float, float, np.ndarray]] = []  # (inlier share, rmse, T)
    done, need = 0, iterations
    while done < need and m >= 3:
        k = min(RANSAC_BATCH, iterations - done)
        idx = rng.integers(0, m, (k, 3))
        done += k
        T = _hypotheses(ps[idx], pt[idx], idx, dist)
        if T is None:
            continue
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
            need = min(need, math.ceil(math.log(1 - confidence) / math.log(miss)))
    return _verified(ps, pt, dist, found)


def _hypotheses(a: np.ndarray, b: np.ndarray, idx: np.ndarray, dist: float) -> np.ndarray | None:
    """Transforms (h, 4, 4) from the samples a -> b (k, 3, 3) of pairs idx (k, 3) that pass the
    edge-length and landing checks; None when no sample has consistent edges."""
    ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
    for u, v in ((0, 1), (0, 2), (1, 2)):
        ds, dt = np.linalg.norm(a[:, u] - a[:, v], axis=1), np.linalg.norm(b[:, u] - b[:, v], axis=1)
        ok &= (ds >= EDGE_SIMILARITY * dt) & (dt >= EDGE_SIMILARITY * ds) & (ds > 0)
    if not ok.any():
        return None
    T = kabsch(a[ok], b[ok])
    land = np.linalg.norm(np.einsum("kij,knj->kni", T[:, :3, :3], a[ok]) + T[:, None, :3, 3] - b[ok], axis=2)
    return T[(land <= dist).all(axis=1)]


def _verified(
    ps: np.ndarray, pt: np.ndarray, dist: float, found: list[tuple[float, float, np.ndarray]]
) -> list[np.ndarray]:
    """The best distinct hypotheses of `found`, each refitted in least squares on all its inliers."""
    out: list[np.ndarray] = []
    for fit, _, T in found:
        inl = np.linalg.norm(moved(ps, T) - pt, axis=1) <= dist
        if fit > 0 and inl.sum() >= 3:
            T = kabsch(ps[inl][None], pt[inl][None])[0]  # least squares on all its inliers
        if fit > 0 and distinct(out, T, 5.0, 2 * dist):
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


def top_view(pj: np.ndarray, pi: np.ndarray, cell: float) -> list[np.ndarray]:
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
        imgs = np.stack([raster(cj @ yaw(y)[:2, :2].T) for y in batch])
        corr = np.fft.irfft2(Fi[None] * np.conj(np.fft.rfft2(imgs)), s=(n, n))
        for y, c in zip(batch, corr, strict=True):
            R2 = yaw(y)[:2, :2]
            for _ in range(2):  # the two best shifts at this yaw, 7 cells apart at least
                a, b = np.unravel_index(int(np.argmax(c)), c.shape)
                shift = np.array([(a + half) % n - half, (b + half) % n - half]) * step
                t = mi + shift - R2 @ mj  # p_i = R (p_j - mj) + shift + mi
                peaks.append((float(c[a, b]), float(y), float(t[0]), float(t[1])))
                c[np.ix_(np.arange(a - 3, a + 4) % n, np.arange(b - 3, b + 4) % n)] = -np.inf
    peaks.sort(key=lambda p: (-p[0], p[1]))
    tz = _height(pj, pi, cell)
    out: list[np.ndarray] = []
    for _, y, tx, ty in peaks:
        T = yaw(y)
        T[:3, 3] = tx, ty, tz
        if distinct(out, T, 4.0, 3 * step):
            out.append(T)
        if len(out) == YAW_KEEP:
            break
    return out


def _height(pj: np.ndarray, pi: np.ndarray, cell: float) -> float:
    """The height shift j -> i that best overlaps the two scans' height histograms (`cell` / 4 bins)."""
    lo = min(pi[:, 2].min(), pj[:, 2].min())
    bins = np.arange(lo, max(pi[:, 2].max(), pj[:, 2].max()) + 2 * cell, cell / 4)
    hi_, hj = np.histogram(pi[:, 2], bins)[0], np.histogram(pj[:, 2], bins)[0]
    zc = np.correlate(hi_.astype(float), hj.astype(float), "full")
    return (int(np.argmax(zc)) - (len(hj) - 1)) * cell / 4
