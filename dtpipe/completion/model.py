"""FMPNet (paper Section 4): grouping, a geometric-attention encoder with a feature pyramid, and a
query decoder with self- and cross-attention. Pure PyTorch; runs on CPU and CUDA.

Shapes (B batch, N input points, G patches, M points a patch, T tokens, Q queries):

- **Grouping** (4.1): FPS picks G centres of the cloud, each takes its M nearest points, expressed
  relative to its centre (Eq. 1): patches (B, G, M, 3), centres (B, G, 3). A mini-PointNet
  (shared MLP, max over the patch, second MLP on [point, patch max]) turns each patch into a token
  (B, G, width), and an MLP of the centre is added as its position.
- **Encoder** (4.2): `levels` blocks. Block l keeps ``ceil(T * level_ratios[l])`` tokens (FPS of
  the previous level's centres, so later levels are coarser). Each token gathers its `knn`
  nearest tokens of the previous level and applies the geometric attention layer of Eqs. 2-4:
  ``max_j MLP([F(c_i), F(p_j) - F(c_i)])`` (with ``geometric_attention=False``: ``max_j
  MLP(F(p_j))``, a plain PointNet++-style pooling). A pre-norm self-attention sub-block over the
  level's tokens follows. The level's output F_l is the concatenation of the two, 2 x width
  channels (768 in the paper preset, Table 1's lateral input).
- **Feature pyramid** (4.2.2, Table 1): lateral 1x1 convs 2*width -> fpn, top-down
  ``P_l = lateral(F_l) + Upsample(P_{l+1})`` with nearest upsampling (each token takes the value
  of the nearest token of the coarser level, in xyz), then output convs k=3 over the token
  sequence (FPS order); no activation (Eq. 5-6). ``pyramid=False`` uses the laterals alone.
  The decoder's memory is every level's tokens, (B, sum T_l, fpn), plus their positions.
- **Decoder** (4.3): each query starts at an FPS sample of the input (`input_queries`) or at a
  fixed seed in a ball (`predicted_queries`), and one MLP of [global feature (max over the top
  level, layer-normed), Fourier code of the start] moves it (zero at first; bounded to
  +-`centre_range`, the input being normalised to +-0.5). A query's feature is an MLP of the global
  feature plus a position embedding of its Fourier code, which is added again before every
  attention (as DETR's query positions): without it the residual branches drown the position,
  every query carries the same feature, and the head predicts one shape for all of them.
  `decoder_depth` blocks of self-attention (Eqs. 7-9), cross-attention to the memory (Eqs. 10-12;
  ``cross_attention=False`` drops it) and an MLP, each residual branch starting at zero; then a
  head maps each query to `points_per_query` offsets within +-`offset_range` of its centre
  (Eq. 13): the prediction (B, Q * points_per_query, 3).
  Both presets use both kinds, half and half, and the losses ask each half to explain the scan
  on its own (`losses.LossConfig.per_branch`). Queries on the input learn fast (UCD-l2 15 x 1e4 in
  300 steps, small preset) but only reproduce the scan; seeded ones are the only ones that could
  fill a side no scan saw, since a seed covers the same place of every axis-aligned object, but
  alone they stayed one blob for every input (UCD-l2 340 after 700 steps); beside input queries,
  with their own region losses, they learn (UCD-l2 269 at 250 steps, 148 at 750).

`encode` returns the memory and a global feature (B, 2*width), the "latent" of the latent-alignment
loss. Sizes are in `FMPNetConfig`; `PRESETS` has `paper` and `small`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import nn

from dtpipe.completion import ops
from dtpipe.completion.frozen import FrozenConfig


class FMPNetConfig(FrozenConfig):
    """Sizes and switches of an FMPNet, saved with every checkpoint (`to_dict`)."""

    n_points: int = Field(2048, description="Input points (the encoder takes any number at least `groups`).")
    groups: int = Field(64, description="G: patches (tokens) of a full input.")
    group_size: int = Field(32, description="M: points a patch.")
    width: int = Field(384, description="Token channels; a level outputs 2 x width.")
    embed: tuple[int, int, int] = Field(
        (128, 256, 512), description="Patch mini-PointNet: 3 -> a -> b, then 2b -> c -> width."
    )
    levels: int = Field(6, description="Geometric attention layers = pyramid levels.")
    level_ratios: tuple[float, ...] = Field(
        (1.0, 1.0, 0.75, 0.5, 0.375, 0.25), description="Tokens kept per level."
    )
    knn: int = Field(16, description="Token neighbours of the geometric attention layer.")
    heads: int = 6
    fpn: int = Field(256, description="Pyramid channels (Table 1), and the decoder's width.")
    decoder_depth: int = 8
    decoder_heads: int = 8
    mlp_ratio: float = 4.0
    global_dim: int = Field(1024, description="Query generator's hidden width.")
    input_queries: int = Field(64, description="Queries starting on FPS samples of the input.")
    predicted_queries: int = Field(64, description="Queries starting on a fixed spread of seeds.")
    points_per_query: int = 16
    centre_range: float = Field(
        0.75, description="Predicted query centres lie within +-this (the input is normalised to +-0.5)."
    )
    offset_range: float = Field(0.25, description="A query's points lie within +-this of its centre.")
    geometric_attention: bool = Field(True, description="Ablation switch (paper Table 7).")
    pyramid: bool = Field(True, description="Ablation switch (paper Table 7).")
    cross_attention: bool = Field(True, description="Ablation switch (paper Table 7).")

    @model_validator(mode="after")
    def _check(self) -> FMPNetConfig:
        q = self.input_queries + self.predicted_queries
        problems = []
        if len(self.level_ratios) != self.levels:
            problems.append(f"level_ratios has {len(self.level_ratios)} entries for {self.levels} levels")
        if any(not 0 < r <= 1 for r in self.level_ratios) or list(self.level_ratios) != sorted(
            self.level_ratios, reverse=True
        ):
            problems.append(f"level_ratios must be non-increasing in (0, 1], got {self.level_ratios}")
        if q < 1 or self.predicted_queries < 0 or self.input_queries < 0:
            problems.append(
                f"need input_queries, predicted_queries >= 0 and at least one query, got {self.input_queries}, {self.predicted_queries}"
            )
        if self.width % self.heads or self.fpn % self.decoder_heads:
            problems.append(
                f"width ({self.width}) and fpn ({self.fpn}) must divide by heads ({self.heads}) and decoder_heads ({self.decoder_heads})"
            )
        if self.groups * self.group_size < self.n_points // 2 or self.group_size > self.n_points:
            problems.append(
                f"groups x group_size ({self.groups} x {self.group_size}) must cover the {self.n_points} input points"
            )
        if problems:
            raise ValueError("FMPNetConfig: " + "; ".join(problems))
        return self

    @property
    def output_points(self) -> int:
        return (self.input_queries + self.predicted_queries) * self.points_per_query


PRESETS: dict[str, FMPNetConfig] = {
    # The paper's sizes where it gives them (6 levels, 768 -> 256 laterals, k=3 output convs);
    # PoinTr's elsewhere (384-wide tokens, 6 heads, 8 decoder blocks).
    "paper": FMPNetConfig(),
    # For a 2-core CPU: a few million parameters, 64 queries of 32 points.
    "small": FMPNetConfig(
        width=128,
        embed=(64, 128, 256),
        heads=4,
        fpn=128,
        decoder_depth=4,
        decoder_heads=4,
        mlp_ratio=2.0,
        global_dim=256,
        input_queries=32,
        predicted_queries=32,
        points_per_query=32,
    ),  # fmt: skip
}


def mlp(*dims: int, norm: bool = True, last_act: bool = False) -> nn.Sequential:
    """Shared MLP over the last axis: Linear (+ BatchNorm) + LeakyReLU between layers."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2 or last_act:
            if norm:
                layers.append(_LastAxisBN(b))
            layers.append(nn.LeakyReLU(0.2))
    return nn.Sequential(*layers)


class _LastAxisBN(nn.BatchNorm1d):
    """BatchNorm1d over the channel (last) axis of (..., C) tensors."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return super().forward(x.reshape(-1, shape[-1])).reshape(shape)


class PatchEmbed(nn.Module):
    """Patches (B, T, M, 3) centre-relative -> tokens (B, T, width): mini-PointNet."""

    def __init__(self, dims: tuple[int, int, int], width: int):
        super().__init__()
        a, b, c = dims
        self.first = mlp(3, a, b)
        self.second = mlp(2 * b, c, width)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        f = self.first(patches)  # (B, T, M, 256)
        g = f.max(2, keepdim=True).values.expand_as(f)
        return self.second(torch.cat([f, g], -1)).max(2).values


class GeometricAttention(nn.Module):
    """Eqs. 2-4: each centre token aggregates its k nearest tokens of the finer level.

    centres (B, T', 3), source tokens (B, T, C) at (B, T, 3), chosen (B, T') indices of the
    centres among the sources -> (B, T', C).
    """

    def __init__(self, width: int, k: int, geometric: bool):
        super().__init__()
        self.k, self.geometric = k, geometric
        self.net = mlp(2 * width if geometric else width, width, width, last_act=True)

    def forward(self, feats, xyz, chosen) -> torch.Tensor:
        centre_xyz = ops.gather(xyz, chosen)
        idx, _ = ops.knn(centre_xyz, xyz, min(self.k, xyz.shape[1]))  # (B, T', k)
        nb = ops.gather(feats, idx)  # (B, T', k, C)
        if self.geometric:
            c = ops.gather(feats, chosen)[:, :, None].expand_as(nb)
            nb = torch.cat([c, nb - c], -1)
        return self.net(nb).max(2).values


class SelfAttention(nn.Module):
    """Pre-norm multi-head self-attention plus MLP, residual (a ViT block)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm1, self.qkv, self.proj = nn.LayerNorm(dim), nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(b, t, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, t, c)
        x = x + self.proj(a)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Self-attention over the queries, cross-attention to the memory (optional), MLP; pre-norm."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, cross: bool):
        super().__init__()
        self.heads, self.cross = heads, cross
        self.norm_q, self.qkv, self.proj = nn.LayerNorm(dim), nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        if cross:
            self.norm_c, self.norm_m = nn.LayerNorm(dim), nn.LayerNorm(dim)
            self.q, self.kv, self.cproj = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim), nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim)
        )
        # Each residual branch starts at zero, so a new decoder passes its queries through unchanged:
        # otherwise the branches add one shared vector to every query and the head sees a single
        # query, repeated (every query then predicted the same 32 offsets, and training stalled).
        for out in (self.proj, self.mlp[-1], *((self.cproj,) if cross else ())):
            nn.init.zeros_(out.weight)
            nn.init.zeros_(out.bias)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        return x.reshape(b, t, self.heads, c // self.heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x (B, Q, C) queries, memory (B, L, C), pos (B, Q, C) the queries' position embedding,
        added before every attention (as DETR's) so that the queries stay apart."""
        b, t, c = x.shape
        q, k, v = self.qkv(self.norm_q(x)).chunk(3, -1)
        qk_pos = F.linear(pos, self.qkv.weight[: 2 * c])  # (h + pos) W for queries and keys
        q, k = q + qk_pos[..., :c], k + qk_pos[..., c:]
        a = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v))
        x = x + self.proj(a.transpose(1, 2).reshape(b, t, c))
        if self.cross:
            k, v = self.kv(self.norm_m(memory)).chunk(2, -1)
            a = F.scaled_dot_product_attention(
                self._heads(self.q(self.norm_c(x) + pos)), self._heads(k), self._heads(v)
            )
            x = x + self.cproj(a.transpose(1, 2).reshape(b, t, c))
        return x + self.mlp(self.norm2(x))


class FMPNet(nn.Module):
    """The completion network. `forward(points (B, N, 3)) -> (B, output_points, 3)`."""

    def __init__(self, config: FMPNetConfig):
        super().__init__()
        c = self.config = config
        w = c.width
        self.embed = PatchEmbed(c.embed, w)
        self.pos = mlp(3, 128, w, norm=False)
        self.geo = nn.ModuleList(GeometricAttention(w, c.knn, c.geometric_attention) for _ in range(c.levels))
        self.attn = nn.ModuleList(SelfAttention(w, c.heads, 2.0) for _ in range(c.levels))
        self.down = nn.ModuleList(
            nn.Linear(2 * w, w) for _ in range(c.levels - 1)
        )  # level output -> next input
        self.lateral = nn.ModuleList(nn.Conv1d(2 * w, c.fpn, 1) for _ in range(c.levels))
        self.smooth = nn.ModuleList(nn.Conv1d(c.fpn, c.fpn, 3, padding=1) for _ in range(c.levels))
        self.mem_pos = mlp(3, 128, c.fpn, norm=False)
        self.global_mlp = nn.Sequential(mlp(2 * w, c.global_dim, c.global_dim), nn.LayerNorm(c.global_dim))
        if c.predicted_queries:  # a fixed spread of seeds in a ball
            self.register_buffer("seeds", _fibonacci_ball(c.predicted_queries, 0.4))
        # One MLP moves every query's starting point (input sample or seed); it starts at zero, so
        # input queries start on the scan and seeds in their ball.
        self.centres = mlp(c.global_dim + FOURIER, c.global_dim, c.global_dim // 2, 3, norm=False)
        nn.init.zeros_(self.centres[-1].weight)
        nn.init.zeros_(self.centres[-1].bias)
        self.query = mlp(c.global_dim, c.global_dim, c.fpn, norm=False)
        self.query_pos = mlp(FOURIER, c.fpn, c.fpn, norm=False)
        self.blocks = nn.ModuleList(
            DecoderBlock(c.fpn, c.decoder_heads, c.mlp_ratio, c.cross_attention)
            for _ in range(c.decoder_depth)
        )
        self.head_norm = nn.LayerNorm(c.fpn)
        self.head = nn.Sequential(
            nn.Linear(c.fpn, c.fpn), nn.GELU(), nn.Linear(c.fpn, 3 * c.points_per_query)
        )

    # --- grouping -------------------------------------------------------------------------

    def group(self, points: torch.Tensor, groups: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """points (B, N, 3) -> patches (B, G, M, 3) centre-relative, centres (B, G, 3)."""
        g = min(groups or self.config.groups, points.shape[1])
        centres = ops.gather(points, ops.fps(points, g))
        idx, _ = ops.knn(centres, points, min(self.config.group_size, points.shape[1]))
        return ops.gather(points, idx) - centres[:, :, None], centres

    # --- encoder --------------------------------------------------------------------------

    def encode(
        self, patches: torch.Tensor, centres: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Patches (B, T, M, 3) and centres (B, T, 3) -> memory (B, L, fpn), its xyz (B, L, 3),
        global feature (B, 2 * width)."""
        c = self.config
        x = self.embed(patches) + self.pos(centres)
        xyz = centres
        outs, coords = [], []
        for lvl in range(c.levels):
            t = max(1, math.ceil(centres.shape[1] * c.level_ratios[lvl]))
            chosen = (
                ops.fps(xyz, t)
                if t < xyz.shape[1]
                else torch.arange(t, device=xyz.device).expand(xyz.shape[0], t)
            )
            geo = self.geo[lvl](x, xyz, chosen)
            xyz = ops.gather(xyz, chosen)
            att = self.attn[lvl](ops.gather(x, chosen))
            level = torch.cat([geo, att], -1)  # (B, t, 2w)
            outs.append(level)
            coords.append(xyz)
            if lvl < c.levels - 1:
                x = self.down[lvl](level)
        # feature pyramid, top-down
        pyr = [None] * c.levels
        for lvl in reversed(range(c.levels)):
            p = self.lateral[lvl](outs[lvl].transpose(1, 2))  # (B, fpn, t)
            if c.pyramid and lvl < c.levels - 1:
                idx, _ = ops.knn(coords[lvl], coords[lvl + 1], 1)
                up = ops.gather(pyr[lvl + 1].transpose(1, 2), idx[..., 0]).transpose(1, 2)
                p = p + up
            pyr[lvl] = p
        mem = [self.smooth[lvl](pyr[lvl]).transpose(1, 2) for lvl in range(c.levels)]
        memory, mem_xyz = torch.cat(mem, 1), torch.cat(coords, 1)
        return memory + self.mem_pos(mem_xyz), mem_xyz, outs[-1].max(1).values

    # --- decoder --------------------------------------------------------------------------

    def decode(self, memory: torch.Tensor, global_feat: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """-> (B, Q * points_per_query, 3); input queries are FPS samples of `points` (B, N, 3)."""
        c = self.config
        g = self.global_mlp(global_feat)  # (B, global_dim)
        starts = []
        if c.input_queries:
            starts.append(ops.gather(points, ops.fps(points, min(c.input_queries, points.shape[1]))))
        if c.predicted_queries:
            starts.append(self.seeds.expand(g.shape[0], -1, -1))
        start = torch.cat(starts, 1)  # (B, Q, 3)
        moved = self.centres(torch.cat([g[:, None].expand(-1, start.shape[1], -1), fourier(start)], -1))
        r = c.centre_range
        q_xyz = r * torch.tanh(torch.atanh((start / r).clamp(-0.999, 0.999)) + moved)
        pos = self.query_pos(fourier(q_xyz))  # (B, Q, fpn)
        x = self.query(g)[:, None] + pos
        for blk in self.blocks:
            x = blk(x, memory, pos)
        off = self.head(self.head_norm(x) + pos)
        off = c.offset_range * torch.tanh(off).reshape(x.shape[0], x.shape[1], c.points_per_query, 3)
        return (q_xyz[:, :, None] + off).reshape(x.shape[0], -1, 3)

    def branches(self, pred: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A prediction (B, P, 3) split into the points of the queries that started on the input and
        of those that started on seeds, (B, P_in, 3) and (B, P_seed, 3); either may be empty."""
        k = pred.shape[1] - self.config.predicted_queries * self.config.points_per_query
        return pred[:, :k], pred[:, k:]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        patches, centres = self.group(points)
        memory, _, g = self.encode(patches, centres)
        return self.decode(memory, g, points)


FOURIER_OCTAVES = 6
FOURIER = 3 + 6 * FOURIER_OCTAVES


def fourier(xyz: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., FOURIER): xyz with sines and cosines of 2^k pi xyz, k < FOURIER_OCTAVES, so
    that nearby points get distinct codes next to a wide global feature."""
    f = xyz[..., None] * (math.pi * 2.0 ** torch.arange(FOURIER_OCTAVES, device=xyz.device))
    return torch.cat([xyz, f.sin().flatten(-2), f.cos().flatten(-2)], -1)


def _fibonacci_ball(n: int, radius: float) -> torch.Tensor:
    """n points (n, 3) spread evenly through a ball: Fibonacci directions, radii by cube root."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    r_xy = torch.sqrt(1 - z**2)
    a = i * math.pi * (3 - math.sqrt(5))
    u = torch.stack([r_xy * torch.cos(a), r_xy * torch.sin(a), z], 1)
    r = radius * ((i / n) ** (1 / 3))[torch.randperm(n, generator=torch.Generator().manual_seed(0))]
    return (u * r[:, None]).float()


def set_bn_momentum(model: nn.Module, momentum: float) -> None:
    """The batch-norm momentum schedule of the paper's training (P2C's), applied to every BN layer."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.momentum = momentum


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model: FMPNet, batch: int = 1) -> int:
    """Multiply-accumulates of one forward pass on `batch` clouds of `n_points` (torch's FLOP
    counter, which counts matmuls, convolutions and attention: FLOPs / 2)."""
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.randn(batch, model.config.n_points, 3)
    was = model.training
    model.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(x)
    model.train(was)
    return counter.get_total_flops() // 2
