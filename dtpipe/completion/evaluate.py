"""Scoring completion (paper 4.4.6) the 3D-EPN way, next to the identity baseline.

Every pair is put in the evaluation frame (`data.EVAL_CONVENTION`: centred on the complete
shape's bounding-box centre, longest side 1). The model completes the partial through `complete`,
which renormalises it to its own bounding box (the model never sees the complete shape) and maps
the prediction back.

Two readings of a prediction are scored. **network** is the network's output as it stands.
**model** is the completion as the `complete` stage makes it: the scan, plus the predicted points
farther than three point spacings from it that its scanner could not have seen
(`freespace.FreeSpace`, from the pair's recorded sensor position; the object alone occludes, as
3D-EPN's inputs carry known free space). Pairs without sensor positions score the network's
output for both. Per sample, at batch size 1 semantics (each sample scored alone):

- CD-l2 = mean over prediction of the squared distance to the nearest ground-truth point + mean
  over ground truth of the squared distance to the nearest predicted point (summed, no 1/2);
- CD-l1 = half the sum of the two mean unsquared distances;
- UCD-l2 = mean over prediction of the squared distance to the nearest ground-truth point
  (direction prediction -> ground truth, paper Eq. 22: does the output lie on the object).

All x 1e4, averaged per class; "mean" averages the classes (as the 3D-EPN tables' Avg). Two
baselines are scored on the same samples: **identity**, the partial input itself, and **mirror**,
the partial plus its copy turned 180 degrees about the vertical axis through its bounding-box
centre (a symmetry prior that needs no learning), resampled to the same number of points and,
where sensors are known, added as the model's points are. CD-l2 alone rewards covering missing
regions even with points off the surface, so read it with UCD-l2.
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
WHO = ("model", "network", "identity", "mirror")  # the rows of a table, in order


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


def added(guess: np.ndarray, partial: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    """Which points of a completion `guess` (P, 3) the `complete` stage would add to `partial`
    (N, 3), scanned from `sensor` (3,), all in one frame -> bool (P,): farther than `freespace.FILL`
    point spacings from the partial and in no space the scanner saw empty."""
    from dtpipe.artifacts import PointCloud
    from dtpipe.completion.freespace import FILL, FreeSpace, spacing

    limit = FILL * spacing(partial)
    p, g = torch.from_numpy(partial.astype(np.float32))[None], torch.from_numpy(guess.astype(np.float32))[None]
    far = ops.nearest_sq(g, p)[0].sqrt().numpy() > limit
    pose = np.eye(4)
    pose[:3, 3] = sensor
    cloud = PointCloud(points=partial.astype(np.float32), sensors=pose[None], sensor_names=("scanner",))
    return far & FreeSpace(cloud, None).hidden(guess.astype(np.float64), limit)


def _as_added(guess: torch.Tensor, partial: torch.Tensor, sensor: np.ndarray | None) -> torch.Tensor:
    """One sample's guess (P, 3) read as the stage adds it to `partial` (N, 3): (N + k, 3)."""
    if sensor is None:
        return guess
    keep = added(guess.numpy(), partial.numpy(), sensor)
    return torch.cat([partial, guess[torch.from_numpy(keep)]])


def _scored(guesses: torch.Tensor, gt: torch.Tensor, partial: torch.Tensor | None = None,
            sensors: list | np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """(B, len(METRICS)) of guesses (B, P, 3) against gt (B, Q, 3), each sample alone; with the
    partials (B, N, 3) and sensors (B, 3, or None each), each guess read as the stage adds it."""
    rows = []
    for j, guess in enumerate(guesses):
        g = guess if partial is None else _as_added(guess, partial[j], sensors[j])
        m = metrics(g[None], gt[j : j + 1])
        rows.append([float(m[k][0]) for k in METRICS])
    return np.asarray(rows)


def score(model: FMPNet | None, pairs: PairSet, batch: int = 8, save: Path | None = None,
          progress=None) -> dict:  # fmt: skip
    """The per-class table as a dict (the `--json` format): rows `WHO` (`model` None scores the
    baselines only). `save` writes each network prediction as save/<i>.npy, i its pair's position
    in index.json."""
    if pairs.complete is None:
        raise BadInput(str(pairs.root / "index.json"), "partial scans only: nothing to score against",
                       fix="score on pairs with complete shapes (`dtpipe synth objects`)")  # fmt: skip
    per: dict[str, list[np.ndarray]] = {who: [] for who in WHO}
    if save is not None:
        save.mkdir(parents=True, exist_ok=True)
    if model is not None:
        model.eval()
    for s in range(0, len(pairs), batch):
        gt_raw, part_raw = pairs.complete[s : s + batch], pairs.partial[s : s + batch]
        frame = box_frame(gt_raw)
        gt, part = normalise(gt_raw, *frame), normalise(part_raw, *frame)
        sensors = [None] * len(part) if pairs.sensors is None else (
            (pairs.sensors[s : s + batch] - frame[0].double().numpy()) / frame[1].double().numpy()[:, None])  # fmt: skip
        per["identity"].append(_scored(part, gt))
        per["mirror"].append(_scored(mirrored(part), gt, part, sensors))
        if model is not None:
            pred = complete(model, part)
            per["network"].append(_scored(pred, gt))
            per["model"].append(_scored(pred, gt, part, sensors))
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
    added_as = ("model and mirror: the scan plus the points its scanner could not have seen"
                if pairs.sensors is not None else "no sensor positions: model = network")  # fmt: skip
    return {"convention": EVAL_CONVENTION + "; metrics x 1e4; UCD-l2: prediction -> ground truth; mean over classes; "
            + added_as, "rows": rows, "mean": mean, "pairs": len(pairs), "sensors": pairs.sensors is not None}  # fmt: skip
