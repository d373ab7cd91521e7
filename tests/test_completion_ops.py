"""The completion kernels against their slow, obvious references, and on clouds with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dtpipe.completion import ops


def cloud(b: int, n: int, seed: int = 0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).normal(size=(b, n, 3)).astype(np.float32))


def test_fps_matches_the_reference_and_spreads_out():
    pts = cloud(3, 300)
    idx = ops.fps(pts, 24)
    for b in range(3):
        assert idx[b].tolist() == ops.fps_reference(pts[b], 24)
    # every chosen point is farther from the earlier ones than any later pick
    square = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0], [0.1, 0, 0]]])
    assert ops.fps(square, 4)[0].tolist() == [0, 3, 1, 2]


def test_fps_rejects_asking_for_more_points_than_there_are():
    with pytest.raises(ValueError, match="m must be in 1..5"):
        ops.fps(cloud(1, 5), 6)


def test_knn_matches_the_reference_across_chunks(monkeypatch):
    q, r = cloud(2, 40, 1), cloud(2, 70, 2)
    monkeypatch.setattr(ops, "CHUNK_BYTES", 2 * 70 * 4 * 7)  # 7 queries a chunk: several chunks
    idx, d2 = ops.knn(q, r, 5)
    for b in range(2):
        assert idx[b].tolist() == ops.knn_reference(q[b], r[b], 5)
    exact = ((q[:, :, None] - ops.gather(r, idx)) ** 2).sum(-1)
    torch.testing.assert_close(d2, exact, rtol=1e-4, atol=1e-5)
    assert torch.all(d2[..., 1:] >= d2[..., :-1])


def test_chamfer_equals_the_full_matrix_version_with_the_same_gradients():
    a = cloud(2, 64, 3).requires_grad_(True)
    b = cloud(2, 50, 4).requires_grad_(True)
    for kind in ("l2", "l1"):
        fast = ops.chamfer(a, b, kind)
        ga, gb = torch.autograd.grad(fast.sum(), (a, b))
        slow = ops.chamfer_reference(a, b, kind)
        ra, rb = torch.autograd.grad(slow.sum(), (a, b))
        torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(ga, ra, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(gb, rb, rtol=1e-4, atol=1e-6)


def test_chamfer_values_on_hand_made_clouds():
    a = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]])
    b = torch.tensor([[[0.0, 0, 0.5]]])
    # a->b: 0.25 and 1.25 (mean 0.75); b->a: 0.25. CD-l2 = 0.75 + 0.25
    assert ops.chamfer(a, b, "l2").item() == pytest.approx(1.0)
    # CD-l1: ((0.5 + sqrt(1.25)) / 2 + 0.5) / 2
    assert ops.chamfer(a, b, "l1").item() == pytest.approx(((0.5 + 1.25**0.5) / 2 + 0.5) / 2)
    assert ops.chamfer(a, a, "l2").item() == 0.0
    with pytest.raises(ValueError, match="'l2' or 'l1'"):
        ops.chamfer(a, b, "emd")


def test_pca_normals_of_a_plane_and_a_sphere():
    rng = np.random.default_rng(5)
    plane = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)].astype(np.float32)
    n = ops.pca_normals(torch.from_numpy(plane)[None], k=16)[0]
    assert torch.all(n[:, 2].abs() > 0.999)
    v = rng.normal(size=(800, 3))
    sphere = (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)
    n = ops.pca_normals(torch.from_numpy(sphere)[None], k=16)[0].numpy()
    assert np.abs(np.einsum("ij,ij->i", n, sphere)).min() > 0.97  # radial, either sign
