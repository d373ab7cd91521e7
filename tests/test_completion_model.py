"""FMPNet's shapes, presets and switches, and its losses on clouds with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dtpipe.completion import ops
from dtpipe.completion.losses import LossConfig, normal_consistency, self_supervised, supervised
from dtpipe.completion.model import (
    PRESETS,
    FMPNet,
    FMPNetConfig,
    count_macs,
    count_parameters,
    set_bn_momentum,
)

TINY = FMPNetConfig(n_points=256, groups=16, group_size=16, width=32, embed=(16, 32, 64), heads=2, fpn=32,
                    decoder_depth=2, decoder_heads=2, mlp_ratio=2.0, global_dim=64, input_queries=8,
                    predicted_queries=8, points_per_query=16)  # fmt: skip
TINY_LOSS = LossConfig(visible=5, completion=9, latent_patches=2)


def box_surface(n: int, seed: int = 0, size=(1.0, 0.6, 0.4)) -> np.ndarray:
    """n points uniform by area on the surface of an axis-aligned box centred on the origin."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = size
    areas = np.array([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = rng.choice(6, n, p=areas / areas.sum())
    p = rng.uniform(-0.5, 0.5, (n, 3)) * size
    axis = face // 2
    p[np.arange(n), axis] = np.where(face % 2, 0.5, -0.5) * np.array(size)[axis]
    return p.astype(np.float32)


def test_presets_build_with_their_sizes_and_give_2048_points():
    small = FMPNet(PRESETS["small"]).eval()
    assert 2e6 < count_parameters(small) < 5e6  # "a few million"
    with torch.no_grad():
        out = small(torch.randn(2, 2048, 3))
    assert out.shape == (2, 2048, 3) and torch.isfinite(out).all()
    paper = FMPNet(PRESETS["paper"])
    assert paper.lateral[0].in_channels == 768 and paper.lateral[0].out_channels == 256  # Table 1
    assert paper.smooth[0].kernel_size == (3,) and len(paper.lateral) == 6
    assert count_parameters(paper) > 20e6


def test_macs_count_matmuls_and_grow_with_batch():
    m = FMPNet(TINY)
    one, two = count_macs(m, 1), count_macs(m, 2)
    assert one > 0 and two == pytest.approx(2 * one, rel=0.01)


def test_the_encoder_takes_any_number_of_patches_and_the_pyramid_coarsens():
    m = FMPNet(TINY).eval()
    pts = torch.from_numpy(box_surface(256))[None]
    for t in (5, 16):
        patches, centres = m.group(pts, t)
        memory, xyz, g = m.encode(patches, centres)
        expected = sum(math.ceil(t * r) for r in TINY.level_ratios)
        assert (
            memory.shape == (1, expected, TINY.fpn) and xyz.shape == (1, expected, 3) and g.shape == (1, 64)
        )


@pytest.mark.parametrize("switch", ["geometric_attention", "pyramid", "cross_attention"])
def test_each_ablation_switch_changes_the_network_and_still_runs(switch):
    full, ablated = FMPNet(TINY), FMPNet(TINY.replace(**{switch: False}))
    x = torch.from_numpy(box_surface(256))[None].repeat(2, 1, 1)
    if switch == "pyramid":  # same weights, other wiring: the decoder's memory differs
        ablated.load_state_dict(full.state_dict())
        patches, centres = full.group(x)
        assert not torch.allclose(
            full.eval().encode(patches, centres)[0], ablated.eval().encode(patches, centres)[0]
        )
    else:
        assert count_parameters(ablated) < count_parameters(full)
    assert ablated(x).shape == (2, TINY.output_points, 3)


def test_config_round_trips_and_rejects_bad_sizes():
    assert FMPNetConfig.from_dict(PRESETS["small"].to_dict()) == PRESETS["small"]
    with pytest.raises(ValueError, match="level_ratios has 2 entries for 6 levels"):
        FMPNetConfig(level_ratios=(1.0, 0.5))
    with pytest.raises(ValueError, match="divide by heads"):
        FMPNetConfig(width=100, heads=6)
    with pytest.raises(ValueError, match="unknown keys"):
        FMPNetConfig.from_dict({"depth": 3})


def test_bn_momentum_reaches_every_batch_norm():
    m = FMPNet(TINY)
    set_bn_momentum(m, 0.05)
    bns = [x for x in m.modules() if isinstance(x, torch.nn.BatchNorm1d)]
    assert bns and all(b.momentum == 0.05 for b in bns)


def test_normal_consistency_is_zero_on_a_plane_and_large_on_noise():
    rng = np.random.default_rng(1)
    plane = torch.from_numpy(np.c_[rng.uniform(-1, 1, (512, 2)), np.zeros(512)].astype(np.float32))[None]
    assert normal_consistency(plane).item() < 1e-3
    noise = torch.from_numpy(rng.normal(size=(1, 512, 3)).astype(np.float32))
    assert normal_consistency(noise).item() > 0.25


class Oracle(FMPNet):
    """A 'network' whose decoder returns a fixed cloud (plus a learnable shift), so the losses of
    known predictions can be read off."""

    def __init__(self, config, cloud: torch.Tensor):
        super().__init__(config)
        self.cloud, self.shift = cloud, torch.nn.Parameter(torch.zeros(3))

    def decode(self, memory, global_feat, points):
        return self.cloud.expand(points.shape[0], -1, -1) + self.shift + 0 * global_feat.sum()


def test_matching_loss_rewards_surface_where_the_scan_saw_what_the_encoder_did_not():
    partial = torch.from_numpy(box_surface(256, seed=2))[None]
    cfg = LossConfig(visible=5, completion=9, latent_patches=2, latent=0.0, normal=0.0, per_branch=False)
    g = torch.Generator().manual_seed(0)
    _, knows_all = self_supervised(Oracle(TINY, partial), partial, cfg, torch.Generator().manual_seed(0))
    # A prediction that only repeats the points the encoder was shown: recon as good, match far worse.
    m = Oracle(TINY, partial)
    patches, centres = m.group(partial, 16)
    perm = torch.randperm(16, generator=g)
    seen = (patches + centres[:, :, None])[:, perm[:5]].reshape(1, -1, 3)
    _, knows_seen = self_supervised(Oracle(TINY, seen), partial, cfg, torch.Generator().manual_seed(0))
    assert knows_all["recon"] < 0.05 and knows_seen["recon"] < 0.05
    assert knows_seen["match"] > 5 * knows_all["match"]


def test_per_branch_regions_ask_the_seeded_queries_to_explain_the_scan_too():
    partial = torch.from_numpy(box_surface(256, seed=2))[None]
    cfg = LossConfig(visible=5, completion=9, latent_patches=2, latent=0.0, normal=0.0)
    n_seeded = TINY.predicted_queries * TINY.points_per_query
    # the input-started queries' points lie on the scan, the seeded queries' far off it
    far = torch.full((1, n_seeded, 3), 5.0)
    pred = torch.cat(
        [partial[:, : 256 - n_seeded].repeat(1, 2, 1)[:, : TINY.output_points - n_seeded], far], 1
    )
    m = Oracle(TINY, pred)
    assert m.branches(pred)[1].shape == (1, n_seeded, 3)
    _, pooled = self_supervised(m, partial, cfg.replace(per_branch=False), torch.Generator().manual_seed(0))
    _, each = self_supervised(m, partial, cfg, torch.Generator().manual_seed(0))
    assert pooled["match"] < 0.2 * each["match"]  # pooled, the far half is never picked


@pytest.mark.slow
def test_losses_are_finite_weighted_and_reach_the_parameters():
    m = FMPNet(TINY)
    partial = torch.from_numpy(np.stack([box_surface(256, s) for s in range(2)]))
    total, parts = self_supervised(m, partial, TINY_LOSS, torch.Generator().manual_seed(0))
    assert set(parts) == {"recon", "match", "latent", "normal"}
    assert total.item() == pytest.approx(sum(parts.values()), rel=1e-5)
    total.backward()
    grads = [p.grad for p in m.parameters()]
    assert all(torch.isfinite(g).all() for g in grads if g is not None)
    assert m.embed.first[0].weight.grad.abs().sum() > 0 and m.head[-1].weight.grad.abs().sum() > 0
    heavier, _ = self_supervised(m, partial, LossConfig(**{**TINY_LOSS.__dict__, "match": 2000.0}),
                                 torch.Generator().manual_seed(0))  # fmt: skip
    assert heavier.item() > total.item()
    sup, sparts = supervised(m, partial, partial)
    assert set(sparts) == {"complete", "normal"} and torch.isfinite(sup)


def test_a_sided_split_hides_one_side_of_the_scan_and_a_random_one_scatters():
    from dtpipe.completion.losses import _split

    x = torch.linspace(-0.5, 0.5, 64)
    centres = torch.stack([x, torch.zeros(64), torch.zeros(64)], 1).expand(200, 64, 3)  # patches on a line
    span = lambda order: x[order[:, :20]].amax(1) - x[order[:, :20]].amin(1)  # noqa: E731  visible extent

    random = _split(centres, 0.0, torch.Generator().manual_seed(0))
    assert (random == random[0]).all()  # one permutation for the whole batch, as P2C's
    assert span(random)[0] > 0.8
    sided = span(_split(centres, 1.0, torch.Generator().manual_seed(0)))
    # sideways the shown third is one end of the line; from the top (a quarter) the order is the noise's
    assert 0.6 < (sided < 0.6).float().mean() < 0.85
    half = span(_split(centres, 0.5, torch.Generator().manual_seed(0)))
    assert 0.2 < (half < 0.6).float().mean() < 0.5
    with pytest.raises(ValueError, match="sided"):
        LossConfig(sided=1.5)


def test_the_split_must_fit_the_patches():
    with pytest.raises(ValueError, match="the split needs 64"):
        self_supervised(FMPNet(TINY), torch.randn(1, 40, 3), LossConfig())


def test_region_of_a_centre_is_its_nearest_predicted_points():
    from dtpipe.completion.losses import _regions

    pred = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]]])
    r = _regions(pred, torch.tensor([[[1.9, 0, 0]]]), 2)
    assert sorted(r[0, 0, :, 0].tolist()) == [1.0, 2.0]
    assert ops.chamfer(r.flatten(1, 2), pred[:, 1:3], "l1").item() == 0.0


def test_a_new_decoder_starts_its_input_queries_on_the_scan_and_keeps_them_apart():
    torch.manual_seed(0)
    m = FMPNet(TINY).eval()
    x = torch.from_numpy(box_surface(256))[None]
    seen = {}
    m.query_pos.register_forward_pre_hook(lambda mod, args: seen.update(xyz=args[0][..., :3]))
    with torch.no_grad():
        out = m(x).reshape(1, -1, TINY.points_per_query, 3)
    q_xyz = seen["xyz"][0]  # the query centres, the first 3 channels of their Fourier code
    to_scan = torch.cdist(q_xyz[: TINY.input_queries], x[0]).min(1).values
    assert q_xyz.shape == (TINY.input_queries + TINY.predicted_queries, 3) and to_scan.max() < 1e-3
    # every query predicts its own shape, not one template shared by all
    spread = out - out.mean(2, keepdim=True)
    assert spread.std(1).mean() > 0.1 * spread.std(2).mean()
