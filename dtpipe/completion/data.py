"""Completion data: the (partial, complete) pairs of `dtpipe synth objects`, their normalisation
and augmentation.

A data folder holds ``index.json`` (``{"format": 1, "n_points", "pairs": [{"partial", "complete",
"class", "object", ...}]}``) and the ``.npy`` files it names, (n_points, 3) float32 in each
object's frame. Every array is loaded once, into one tensor.

Normalisations (`normalise`):

- **model input** (training and the `complete` stage): a partial is centred on its own bounding-box
  centre and scaled so its longest side is 1, the only frame available without a complete shape;
- **evaluation** (paper 4.4.6, the 3D-EPN convention): partial and complete are centred on the
  *complete* shape's bounding-box centre and scaled by its longest side. The model still sees its
  input in the model-input frame; its output is mapped back before scoring.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dtpipe.errors import BadInput

EVAL_CONVENTION = (
    "partial and ground truth centred on the complete shape's bounding-box centre and scaled so its "
    "longest bounding-box side is 1; 2048 points each"
)


def box_frame(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre (B, 3) and scale (B,) of each cloud's axis-aligned bounding box: its longest side."""
    lo, hi = points.min(1).values, points.max(1).values
    return (lo + hi) / 2, (hi - lo).max(-1).values.clamp_min(1e-9)


def normalise(points: torch.Tensor, centre: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return (points - centre[:, None]) / scale[:, None, None]


def denormalise(points: torch.Tensor, centre: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return points * scale[:, None, None] + centre[:, None]


@dataclass(frozen=True, eq=False)
class PairSet:
    """Pairs of one data folder. partial, complete : (P, n, 3) float32 in the objects' frames;
    classes, objects : (P,) names; positions : (P,) each pair's place in index.json; root : the folder."""

    root: Path
    partial: torch.Tensor
    complete: torch.Tensor
    classes: tuple[str, ...]
    objects: tuple[str, ...]
    positions: tuple[int, ...]

    def __len__(self) -> int:
        return len(self.objects)

    @classmethod
    def load(cls, root: str | Path, objects: set[str] | None = None) -> PairSet:
        """Read `root`/index.json and its arrays; only pairs of `objects` when given."""
        root = Path(root)
        index = root / "index.json"
        if not index.is_file():
            raise BadInput(str(index), "no index.json", fix="make pairs with `dtpipe synth objects DIR`")
        doc = json.loads(index.read_text())
        if doc.get("format") != 1 or "pairs" not in doc:
            raise BadInput(str(index), f"not a pairs index (format {doc.get('format')})",
                           expected="format 1 from `dtpipe synth objects`")  # fmt: skip
        chosen = [(i, p) for i, p in enumerate(doc["pairs"]) if objects is None or p["object"] in objects]
        pairs = [p for _, p in chosen]
        if not pairs:
            raise BadInput(str(index), "no pairs" + (f" of objects {sorted(objects)}" if objects else ""))
        parts, comps = [], []
        for p in pairs:
            a, b = np.load(root / p["partial"]), np.load(root / p["complete"])
            if a.ndim != 2 or a.shape[1] != 3 or b.shape != a.shape:
                raise BadInput(str(root / p["partial"]), f"shapes {a.shape} and {b.shape}",
                               expected="partial and complete both (n_points, 3)")  # fmt: skip
            parts.append(a)
            comps.append(b)
        return cls(root, torch.from_numpy(np.stack(parts)).float(), torch.from_numpy(np.stack(comps)).float(),
                   tuple(p["class"] for p in pairs), tuple(p["object"] for p in pairs),
                   tuple(i for i, _ in chosen))  # fmt: skip

    def split(self, test_objects: set[str]) -> tuple[PairSet, PairSet]:
        """(pairs of the other objects, pairs of `test_objects`): a split by object."""
        keep = torch.tensor([o not in test_objects for o in self.objects])
        return self._subset(keep), self._subset(~keep)

    def _subset(self, mask: torch.Tensor) -> PairSet:
        idx = mask.nonzero()[:, 0].tolist()
        return PairSet(self.root, self.partial[mask], self.complete[mask], tuple(self.classes[i] for i in idx),
                       tuple(self.objects[i] for i in idx), tuple(self.positions[i] for i in idx))  # fmt: skip


@dataclass(frozen=True)
class Augment:
    """Paper 5.1's augmentation, in the model-input frame (Z up): mirror x and/or y, rotate about Z
    by a random multiple of 90 degrees (`right_angles`) plus up to +-`rotate_deg`, resample the
    points with replacement, add Gaussian noise.

    Right angles, not any angle: equipment is box-like, and completion learns far more when its
    input stays axis-aligned (the `complete` stage aligns each object's footprint with the axes
    first). Measured, small preset, 300 steps: CD-l2 300 x 1e4 without rotation against 338 with
    rotations anywhere in +-180 degrees (identity 450)."""

    mirror: float = 0.5  # probability, per axis
    right_angles: bool = True
    rotate_deg: float = 10.0
    resample: bool = True
    noise: float = 0.003  # sigma, in units of the longest side
    scale: tuple[float, float] = (0.85, 1.15)  # per-axis stretch: the evaluation frame differs a little

    def __call__(self, x: torch.Tensor, g: torch.Generator, y: torch.Tensor | None = None):
        """x (B, N, 3) normalised -> augmented x, renormalised to its bounding box; with y (B, P, 3)
        (complete shapes, for supervised training) -> (x, y), y moved exactly as x."""
        b, n, _ = x.shape
        flip = torch.where(torch.rand(b, 2, generator=g) < self.mirror, -1.0, 1.0)
        a = (torch.rand(b, generator=g) * 2 - 1) * math.radians(self.rotate_deg)
        if self.right_angles:
            a = a + torch.randint(0, 4, (b,), generator=g) * (math.pi / 2)
        c, s = torch.cos(a), torch.sin(a)
        rot = torch.zeros(b, 3, 3)
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1
        lo, hi = self.scale
        stretch = lo + (hi - lo) * torch.rand(b, 1, 3, generator=g)
        mirror = torch.cat([flip, torch.ones(b, 1)], 1)[:, None]

        def move(p: torch.Tensor) -> torch.Tensor:
            return (p * mirror) @ rot.transpose(1, 2) * stretch

        x = move(x)
        if self.resample:
            x = torch.gather(x, 1, torch.randint(0, n, (b, n, 1), generator=g).expand(-1, -1, 3))
        if self.noise:
            x = x + self.noise * torch.randn(x.shape, generator=g)
        frame = box_frame(x)
        if y is None:
            return normalise(x, *frame)
        return normalise(x, *frame), normalise(move(y), *frame)
