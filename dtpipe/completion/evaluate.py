"""Scoring completion (paper 4.4.6) the 3D-EPN way, next to the identity baseline.

Every pair is put in the evaluation frame (`data.EVAL_CONVENTION`: centred on the complete
shape's bounding-box centre, longest side 1). The model completes the partial through `complete`,
which renormalises it to its own bounding box (the model never sees the complete shape) and maps
the prediction back. Per sample, at batch size 1 semantics (each sample scored alone):

- CD-l2 = mean over prediction of the squared distance to the nearest ground-truth point + mean
  over ground truth of the squared distance to the nearest predicted point (summed, no 1/2);
- CD-l1 = half the sum of the two mean unsquared distances;
- UCD-l2 = mean over prediction of the squared distance to the nearest ground-truth point
  (direction prediction -> ground truth, paper Eq. 22: does the output lie on the object).

All x 1e4, averaged per class; "mean" averages the classes (as the 3D-EPN tables' Avg). Two
baselines are scored on the same samples: **identity**, the partial input itself, and **mirror**,
the partial plus its copy turned 180 degrees about the vertical axis through its bounding-box
centre (a symmetry prior that needs no learning), resampled to the same number of points. CD-l2
alone rewards covering missing regions even with points off the surface, so read it with UCD-l2.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dtpipe.completion import ops
from dtpipe.completion.data import EVAL_CONVENTION, PairSet, box_frame, denormalise, normalise
from dtpipe.completion.model import FMPNet
from dtpipe.errors import BadInput

SCALE = 1e4
METRICS = ("cd_l2", "cd_l1", "ucd_l2")


@torch.no_grad()
def complete(model: FMPNet, partial: torch.Tensor) -> torch.Tensor:
    """Complete partial clouds (B, N, 3), in whatever frame they are: -> (B, output_points, 3) there."""
    frame = box_frame(partial)
    return denormalise(model(normalise(partial, *frame)), *frame)


@torch.no_grad()
def metrics(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-sample metrics (B,) x 1e4 of predictions (B, P, 3) against ground truth (B, Q, 3)."""
    to_gt, to_pred = ops.nearest_sq(pred, gt), ops.nearest_sq(gt, pred)
    return {
        "cd_l2": SCALE * (to_gt.mean(-1) + to_pred.mean(-1)),
        "cd_l1": SCALE * (to_gt.sqrt().mean(-1) + to_pred.sqrt().mean(-1)) / 2,
        "ucd_l2": SCALE * to_gt.mean(-1),
    }


def mirrored(partial: torch.Tensor) -> torch.Tensor:
    """The mirror baseline: partial (B, N, 3) plus its half-turn about the vertical axis through its
    bounding-box centre, every second point kept: (B, N, 3)."""
    centre, _ = box_frame(partial)
    turned = partial.clone()
    turned[..., :2] = 2 * centre[:, None, :2] - partial[..., :2]
    both = torch.cat([partial, turned], 1)
    return both[:, ::2] if partial.shape[1] % 2 == 0 else both[:, : partial.shape[1]]


def score(model: FMPNet | None, pairs: PairSet, batch: int = 8, save: Path | None = None,
          progress=None) -> dict:  # fmt: skip
    """The per-class table as a dict (the `--json` format); `model` None scores the identity only.
    `save` writes each prediction as save/<i>.npy, i its pair's position in index.json."""
    if pairs.complete is None:
        raise BadInput(str(pairs.root / "index.json"), "partial scans only: nothing to score against",
                       fix="score on pairs with complete shapes (`dtpipe synth objects`)")  # fmt: skip
    per: dict[str, list[np.ndarray]] = {"model": [], "identity": [], "mirror": []}
    if save is not None:
        save.mkdir(parents=True, exist_ok=True)
    if model is not None:
        model.eval()
    for s in range(0, len(pairs), batch):
        gt_raw, part_raw = pairs.complete[s : s + batch], pairs.partial[s : s + batch]
        frame = box_frame(gt_raw)
        gt, part = normalise(gt_raw, *frame), normalise(part_raw, *frame)
        for who, guess in (("identity", part), ("mirror", mirrored(part))):
            m_b = metrics(guess, gt)
            per[who].append(np.stack([m_b[k].numpy() for k in METRICS], 1))
        if model is not None:
            pred = complete(model, part)
            m = metrics(pred, gt)
            per["model"].append(np.stack([m[k].numpy() for k in METRICS], 1))
            if save is not None:
                for j, p in enumerate(pred):
                    np.save(save / f"{pairs.positions[s + j]}.npy", p.numpy().astype(np.float32))
        if progress:
            progress(min(s + batch, len(pairs)), len(pairs))
    table = {k: np.concatenate(v) for k, v in per.items() if v}
    classes = sorted(set(pairs.classes))
    cls = np.array(pairs.classes)
    rows = []
    for c in classes:
        sel = cls == c
        row = {"class": c, "n": int(sel.sum())}
        for who, vals in table.items():
            row[who] = {k: float(vals[sel, i].mean()) for i, k in enumerate(METRICS)}
        rows.append(row)
    mean = {who: {k: float(np.mean([r[who][k] for r in rows])) for k in METRICS} for who in table}
    return {"convention": EVAL_CONVENTION + "; metrics x 1e4; UCD-l2: prediction -> ground truth; mean over classes",
            "rows": rows, "mean": mean, "pairs": len(pairs)}  # fmt: skip
