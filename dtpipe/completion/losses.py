"""FMPNet's training losses (paper 4.4) in the region-aware, single-partial form of P2C, whose
recipe the paper follows (shared/docs/completion-notes.md, section 1). No complete shape is ever
used by `self_supervised`; `supervised` is the comparison that uses them.

The partial cloud (B, N, 3) is grouped into G patches (FPS + kNN, as the encoder's grouping), and
one random permutation per batch splits them into `visible` patches (the encoder's only input),
`completion` patches (hidden; targets of the matching loss) and `latent` patches (hidden; targets
of the latent loss) -- P2C's [20, 40, 4] of 64, which the paper writes as "[20%, 40%, 4%]".
With `sided`, that share of the samples is split along a random direction instead (a side, or the
top): the shown patches are one end of the scan and the hidden ones lie beyond them, as a
scanner leaves a machine's back or top (`_split`; docs/model-card.md measures it).

- **recon** (alpha, Eq. 14): for each visible centre, the ``region_ratio * M`` predicted points
  nearest to it; CD-L1 between them and the visible points.
- **match** (beta, Eq. 15): the same around each hidden completion centre, against the hidden
  points: the network must put surface where the scan saw surface it was not shown.
- With `per_branch` (default), recon and match are summed over the two kinds of query (those
  started on the input, those started on seeds; `FMPNet.branches`), each scored alone.
- **latent** (gamma, Eqs. 16-17): the M predicted points nearest each latent centre, detached,
  are encoded as patches by the same encoder; Smooth-L1 between that global feature and the
  feature of the true latent patches.
- **normal** (delta, Eqs. 18-19): PCA normals of the prediction (`normal_k` neighbours); the mean
  over points of 1 - mean |cos| with its `normal_support` nearest points (|cos|: PCA normals have
  no sign).

CD-L1 is ops.chamfer(..., "l1"): half the sum of the two mean unsquared nearest distances.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from pydantic import Field, model_validator

from dtpipe.completion import ops
from dtpipe.completion.frozen import FrozenConfig
from dtpipe.completion.model import FMPNet


class LossConfig(FrozenConfig):
    """Weights (paper Table 2) and the patch split, saved with every checkpoint."""

    recon: float = 1.0
    match: float = 1000.0
    latent: float = 0.1
    normal: float = 0.01
    visible: int = 20
    completion: int = 40
    latent_patches: int = 4
    region_ratio: int = Field(2, description="Predicted points a region: region_ratio x group_size.")
    per_branch: bool = Field(
        True, description="Recon and match on input-started and seeded queries' points separately."
    )
    sided: float = Field(
        0.0, description="Share of samples whose hidden patches are one side of the scan, not a random pick."
    )
    normal_k: int = 32
    normal_support: int = 16

    @model_validator(mode="after")
    def _check(self) -> LossConfig:
        if min(self.recon, self.match, self.latent, self.normal) < 0:
            raise ValueError(
                f"loss weights must be >= 0, got {self.recon}, {self.match}, {self.latent}, {self.normal}"
            )
        if not 0 <= self.sided <= 1:
            raise ValueError(f"sided is a share of the samples, in [0, 1]; got {self.sided}")
        if self.visible < 1 or self.completion < 0 or self.latent_patches < 0:
            raise ValueError(f"need visible >= 1, completion >= 0, latent_patches >= 0; got "
                             f"{self.visible}, {self.completion}, {self.latent_patches}")  # fmt: skip
        return self


DEFAULT = LossConfig()  # the paper's


def _regions(pred: torch.Tensor, centres: torch.Tensor, k: int) -> torch.Tensor:
    """The k predicted points nearest each centre: (B, P, 3), (B, R, 3) -> (B, R, k, 3), differentiable."""
    idx, _ = ops.knn(centres, pred, min(k, pred.shape[1]))
    return ops.gather(pred, idx)


def _split(centres: torch.Tensor, sided: float, generator: torch.Generator | None) -> torch.Tensor:
    """Patch order (B, G) per sample: the first patches are shown, the next hidden for matching,
    the last for the latent loss. One random permutation for the whole batch, except for a
    `sided` share of the samples, whose patches are ordered along a random direction (a side of
    the object, or its top a quarter of the time), so that what is hidden is one contiguous
    region beyond what is shown, as a scanner leaves a machine's back or top."""
    b, g, _ = centres.shape
    order = torch.randperm(g, generator=generator).to(centres.device).expand(b, g).clone()
    if sided <= 0:
        return order
    pick = torch.rand(b, generator=generator) < sided
    azimuth = torch.rand(b, generator=generator) * (2 * math.pi)
    top = torch.rand(b, generator=generator) < 0.25
    u = torch.stack([azimuth.cos(), azimuth.sin(), torch.zeros(b)], 1)
    u[top] = torch.tensor([0.0, 0.0, 1.0])
    along = (centres * u[:, None].to(centres)).sum(-1)  # (B, G)
    along = along + 0.05 * torch.randn(b, g, generator=generator).to(centres)  # a ragged border
    sided_order = along.argsort(1)
    order[pick.to(centres.device)] = sided_order[pick.to(centres.device)]
    return order


def normal_consistency(pred: torch.Tensor, k: int = 32, support: int = 16) -> torch.Tensor:
    """(B, P, 3) -> scalar: mean over points of 1 - mean |cos| between a point's PCA normal and its
    `support` nearest points' normals (itself included, as in P2C)."""
    k, support = min(k, pred.shape[1]), min(support, k, pred.shape[1])
    idx, _ = ops.knn(pred.detach(), pred.detach(), k)  # nearest first: the support is a prefix
    n = ops.pca_normals_of(pred, idx)
    cos = (n[:, :, None] * ops.gather(n, idx[..., :support])).sum(-1).abs()
    return (1 - cos.mean(-1)).mean()


def self_supervised(model: FMPNet, partial: torch.Tensor, config: LossConfig = DEFAULT,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:  # fmt: skip
    """The total loss of one batch of partial scans (B, N, 3), and each weighted term."""
    c = config
    groups = c.visible + c.completion + c.latent_patches
    patches, centres = model.group(partial, groups)
    if patches.shape[1] < groups:
        raise ValueError(
            f"{partial.shape[1]} points make only {patches.shape[1]} patches; the split needs {groups}"
        )
    m = patches.shape[2]
    order = _split(centres, c.sided, generator)  # (B, groups): visible, completion, latent
    vis, com = order[:, : c.visible], order[:, c.visible : c.visible + c.completion]
    lat = order[:, c.visible + c.completion :]
    absolute = patches + centres[:, :, None]

    def patches_of(idx: torch.Tensor) -> torch.Tensor:  # (B, K) -> (B, K, M, 3), centre-relative
        return ops.gather(patches.flatten(2), idx).unflatten(-1, (m, 3))

    def centres_of(idx: torch.Tensor) -> torch.Tensor:  # (B, K) -> (B, K, 3)
        return ops.gather(centres, idx)

    memory, _, feat = model.encode(patches_of(vis), centres_of(vis))
    seen = ops.gather(absolute.flatten(2), vis).reshape(partial.shape[0], -1, 3)
    pred = model.decode(memory, feat, seen)

    terms: dict[str, torch.Tensor] = {}
    k = c.region_ratio * m
    # with per_branch, each kind of query must explain the scan by itself: otherwise the regions
    # always pick the points of the queries that start on the scan, and the seeded ones never learn
    parts = [p for p in model.branches(pred) if p.shape[1]] if c.per_branch else [pred]

    def region_cd(targets_at: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return sum(ops.chamfer(_regions(p, targets_at, k).flatten(1, 2), targets, "l1").mean() for p in parts)

    terms["recon"] = c.recon * region_cd(centres_of(vis), seen)
    if c.completion and c.match:
        hidden = ops.gather(absolute.flatten(2), com).reshape(partial.shape[0], -1, 3)
        terms["match"] = c.match * region_cd(centres_of(com), hidden)
    if c.latent_patches and c.latent:
        guess = _regions(pred, centres_of(lat), m).detach() - centres_of(lat)[:, :, None]
        _, _, f_true = model.encode(patches_of(lat), centres_of(lat))
        _, _, f_pred = model.encode(guess, centres_of(lat))
        terms["latent"] = c.latent * F.smooth_l1_loss(f_pred, f_true)
    if c.normal:
        terms["normal"] = c.normal * normal_consistency(pred, c.normal_k, c.normal_support)
    total = sum(terms.values())
    return total, {name: float(v.detach()) for name, v in terms.items()}


def supervised(model: FMPNet, partial: torch.Tensor, complete: torch.Tensor,
               config: LossConfig = DEFAULT) -> tuple[torch.Tensor, dict[str, float]]:  # fmt: skip
    """For comparison, with complete shapes (B, P, 3): CD-L1 of the prediction of the whole partial
    against them (weight `recon`), plus the normal term."""
    pred = model(partial)
    terms = {"complete": config.recon * ops.chamfer(pred, complete, "l1").mean()}
    if config.normal:
        terms["normal"] = config.normal * normal_consistency(pred, config.normal_k, config.normal_support)
    return sum(terms.values()), {name: float(v.detach()) for name, v in terms.items()}
