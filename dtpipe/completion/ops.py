"""Point-cloud kernels in pure PyTorch (CPU and CUDA): farthest point sampling, k nearest
neighbours, Chamfer distances and PCA normals.

Each fast kernel has a slow, obvious `*_reference` twin that the tests compare it against. The
fast ones follow what is quick on a 2-core CPU (shared/docs/completion-notes.md, section 6):
neighbours are searched without gradients, in query chunks that keep each distance matrix under
`CHUNK_BYTES`, and only the gathered pairs are differentiated, which gives the usual Chamfer
gradients (except at exact ties).

Shapes: points (B, N, 3); indices are int64.
"""

from __future__ import annotations

import torch

CHUNK_BYTES = 256 * 2**20  # largest distance matrix one knn step builds


def gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, ...) -> (B, ..., C): points[b, idx[b, ...]]."""
    b = points.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(points, 1, flat.unsqueeze(-1).expand(-1, -1, points.shape[-1]))
    return out.reshape(*idx.shape, points.shape[-1])


@torch.no_grad()
def fps(points: torch.Tensor, m: int, start: torch.Tensor | None = None) -> torch.Tensor:
    """Farthest point sampling: (B, N, 3) -> (B, m) indices, starting at `start` (B,) (default 0).

    Each step adds the point farthest from those chosen; ties go to the lowest index.
    """
    b, n, _ = points.shape
    if not 0 < m <= n:
        raise ValueError(f"fps: m must be in 1..{n}, got {m}")
    idx = torch.empty(b, m, dtype=torch.long, device=points.device)
    idx[:, 0] = 0 if start is None else start
    rows = torch.arange(b, device=points.device)
    dist = torch.full((b, n), float("inf"), dtype=points.dtype, device=points.device)
    for i in range(1, m):
        last = points[rows, idx[:, i - 1]]  # (B, 3)
        dist = torch.minimum(dist, ((points - last[:, None]) ** 2).sum(-1))
        idx[:, i] = dist.argmax(-1)
    return idx


def fps_reference(points, m: int, start: int = 0) -> list[int]:
    """The obvious FPS of one cloud (N, 3), in Python: the oracle for `fps`."""
    pts = [tuple(float(c) for c in p) for p in points]
    chosen = [start]
    best = [float("inf")] * len(pts)
    for _ in range(m - 1):
        cx, cy, cz = pts[chosen[-1]]
        far, far_d = 0, -1.0
        for j, (x, y, z) in enumerate(pts):
            d = (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2
            if d < best[j]:
                best[j] = d
            if best[j] > far_d:
                far, far_d = j, best[j]
        chosen.append(far)
    return chosen


def sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances (B, M, N) between a (B, M, 3) and b (B, N, 3), as |a|^2 + |b|^2 - 2 a.b
    in one batched matmul (no square root, unlike cdist), clamped at 0."""
    aa, bb = (a * a).sum(-1), (b * b).sum(-1)
    return torch.baddbmm(bb[:, None, :], a, b.transpose(1, 2), alpha=-2).add_(aa[:, :, None]).clamp_min_(0)


@torch.no_grad()
def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest `ref` points of each query: (B, M, 3), (B, N, 3) -> indices (B, M, k) and
    squared distances (B, M, k), nearest first. No gradient: gather and recompute what needs one."""
    b, m, _ = query.shape
    n = ref.shape[1]
    if not 0 < k <= n:
        raise ValueError(f"knn: k must be in 1..{n}, got {k}")
    step = max(1, CHUNK_BYTES // max(1, b * n * query.element_size()))
    out_i, out_d = [], []
    for s in range(0, m, step):
        d = sq_dist(query[:, s : s + step], ref)
        if k == 1:
            dd, ii = d.min(-1, keepdim=True)
        else:
            dd, ii = d.topk(k, dim=-1, largest=False, sorted=True)
        out_i.append(ii)
        out_d.append(dd)
    return torch.cat(out_i, 1), torch.cat(out_d, 1)


def knn_reference(query, ref, k: int) -> list[list[int]]:
    """The obvious kNN of one query set (M, 3) in one reference (N, 3): sorted lists of indices."""
    out = []
    for q in query.tolist():
        d = [sum((a - b) ** 2 for a, b in zip(q, r, strict=True)) for r in ref.tolist()]
        out.append(sorted(range(len(d)), key=lambda j: (d[j], j))[:k])
    return out


def nearest_sq(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N) squared distance from each point of a (B, N, 3) to its nearest in b (B, M, 3),
    differentiable in both (the neighbour is found without gradient, the distance recomputed)."""
    idx, _ = knn(a.detach(), b.detach(), 1)
    return ((a - gather(b, idx[..., 0])) ** 2).sum(-1)


def chamfer(a: torch.Tensor, b: torch.Tensor, kind: str = "l2") -> torch.Tensor:
    """Chamfer distance per sample, (B, N, 3) and (B, M, 3) -> (B,).

    kind "l2": mean squared NN distance a->b plus b->a (summed, no 1/2: the 3D-EPN CD-l2);
    "l1": half the sum of the mean unsquared NN distances (PoinTr/P2C's CD-L1).
    """
    da, db = nearest_sq(a, b), nearest_sq(b, a)
    if kind == "l2":
        return da.mean(-1) + db.mean(-1)
    if kind == "l1":
        return (_sqrt(da).mean(-1) + _sqrt(db).mean(-1)) / 2
    raise ValueError(f"chamfer kind must be 'l2' or 'l1', got {kind!r}")


def _sqrt(d2: torch.Tensor) -> torch.Tensor:
    """sqrt, exact at 0 with gradient 0 there (not NaN): the inner where keeps sqrt off 0."""
    pos = d2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, d2, torch.ones_like(d2))), torch.zeros_like(d2))


def chamfer_reference(a: torch.Tensor, b: torch.Tensor, kind: str = "l2") -> torch.Tensor:
    """`chamfer` from the full distance matrix: the oracle."""
    d = ((a[:, :, None] - b[:, None]) ** 2).sum(-1)  # (B, N, M)
    da, db = d.min(2).values, d.min(1).values
    if kind == "l2":
        return da.mean(-1) + db.mean(-1)
    return (_sqrt(da).mean(-1) + _sqrt(db).mean(-1)) / 2


def pca_normals(points: torch.Tensor, k: int = 32) -> torch.Tensor:
    """Unit normals (B, N, 3): the least-variance axis of each point's k nearest neighbours
    (itself included). Sign is arbitrary, as for any PCA normal; gradients flow through `points`."""
    return pca_normals_of(points, knn(points.detach(), points.detach(), k)[0])


def pca_normals_of(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """`pca_normals` with the neighbourhoods given: idx (B, N, k) from `knn(points, points, k)`."""
    k = idx.shape[-1]
    nb = gather(points, idx)  # (B, N, k, 3)
    c = nb - nb.mean(2, keepdim=True)
    cov = c.transpose(-1, -2) @ c / k  # (B, N, 3, 3)
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    _, vecs = torch.linalg.eigh(cov + 1e-9 * eye)  # ascending eigenvalues; tiny jitter keeps eigh stable
    return vecs[..., 0]
