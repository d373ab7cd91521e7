"""Completion data: the (partial, complete) pairs of `dtpipe synth objects`, their normalisation
and augmentation.

A data folder holds ``index.json`` (``{"format": 1, "n_points", "pairs": [{"partial", "complete",
"class", "object", ...}]}``) and the ``.npy`` files it names, (n_points, 3) float32 in each
object's frame. Every array is loaded once, into one tensor. A folder of real scans has no
complete shapes (no pair names one: `dtpipe objects` writes such folders); it serves
self-supervised training and fine-tuning, not supervised training or scoring.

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
from pydantic import Field

from dtpipe.completion.frozen import FrozenConfig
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


def footprint_turn(points: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) about Z that aligns the minimum-area rectangle of the points' XY footprint
    (n, 3) with the axes, by the smallest such turn (within +-45 degrees): a search over angles,
    0.5 degrees apart, then 0.02 around the best."""
    xy = points[:, :2]

    def best(angles: np.ndarray) -> float:
        c, s = np.cos(angles), np.sin(angles)
        u = xy[:, :1] * c + xy[:, 1:] * s  # (n, angles): the footprint turned by -angle
        v = -xy[:, :1] * s + xy[:, 1:] * c
        area = np.ptp(u, 0) * np.ptp(v, 0)
        return float(angles[np.argmin(area)])

    coarse = best(np.radians(np.arange(-45.0, 45.0, 0.5)))
    a = best(coarse + np.radians(np.arange(-0.5, 0.5, 0.02)))
    a = (a + math.pi / 4) % (math.pi / 2) - math.pi / 4
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def object_frame(
    world: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An object's points (m, 3), world frame, Z up, as the model takes them: `n` of them drawn
    (with replacement when m < n), centred on their mean and turned about Z so the footprint's
    minimum-area rectangle is axis-aligned. Returns (inside (n, 3), centre (3,), turn (3, 3)):
    inside = (world[pick] - centre) @ turn.T. The `complete` stage and `dtpipe objects` share it."""
    pick = rng.choice(len(world), n, replace=len(world) < n)
    centre = world[pick].mean(0)
    turn = footprint_turn(world[pick] - centre)  # on the resampled points: (n, 180) at most
    return (world[pick] - centre) @ turn.T, centre, turn


def _sensors(pairs: list[dict], index: Path) -> np.ndarray | None:
    """(P, 3) scanner positions of the pairs, or None when some pair records none."""
    if not all("sensor" in p for p in pairs):
        return None
    try:
        sensors = np.asarray([p["sensor"] for p in pairs], dtype=np.float64)
    except (TypeError, ValueError):
        sensors = np.zeros(0)
    if sensors.shape != (len(pairs), 3) or not np.isfinite(sensors).all():
        raise BadInput(str(index), f"sensor positions of shape {sensors.shape}, or not finite",
                       expected="one finite [x, y, z] per pair")  # fmt: skip
    return sensors


@dataclass(frozen=True, eq=False)
class PairSet:
    """Pairs of one data folder. partial, complete : (P, n, 3) float32 in the objects' frames
    (complete None for partial scans only); classes, objects : (P,) names; positions : (P,) each
    pair's place in index.json; root : the folder; sensors : (P, 3) float64, where the scanner of
    each partial stood (objects' frames), or None unless every pair records one."""

    root: Path
    partial: torch.Tensor
    complete: torch.Tensor | None
    classes: tuple[str, ...]
    objects: tuple[str, ...]
    positions: tuple[int, ...]
    sensors: np.ndarray | None = None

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
        having = {bool(p.get("complete")) for p in pairs}
        if len(having) > 1:
            raise BadInput(str(index), "some pairs name a complete shape and some do not",
                           fix="keep synthetic pairs and real partial scans in separate folders")  # fmt: skip
        parts, comps = [], []
        for p in pairs:
            a = np.load(root / p["partial"])
            b = np.load(root / p["complete"]) if p.get("complete") else None
            want = parts[0].shape if parts else (a.shape[0] if a.ndim else 0, 3)
            if a.shape != want or (b is not None and b.shape != want):
                found = f"shape {a.shape}" + (f" and {b.shape}" if b is not None else "")
                raise BadInput(str(root / p["partial"]), found, expected=f"every partial and complete {want}")
            parts.append(a)
            if b is not None:
                comps.append(b)
        complete = torch.from_numpy(np.stack(comps)).float() if comps else None
        sensors = _sensors(pairs, index)
        return cls(root, torch.from_numpy(np.stack(parts)).float(), complete, tuple(p["class"] for p in pairs),
                   tuple(p["object"] for p in pairs), tuple(i for i, _ in chosen), sensors)  # fmt: skip

    def split(self, test_objects: set[str]) -> tuple[PairSet, PairSet]:
        """(pairs of the other objects, pairs of `test_objects`): a split by object."""
        keep = torch.tensor([o not in test_objects for o in self.objects])
        return self._subset(keep), self._subset(~keep)

    def _subset(self, mask: torch.Tensor) -> PairSet:
        idx = mask.nonzero()[:, 0].tolist()
        complete = None if self.complete is None else self.complete[mask]
        sensors = None if self.sensors is None else self.sensors[mask.numpy()]
        return PairSet(self.root, self.partial[mask], complete, tuple(self.classes[i] for i in idx),
                       tuple(self.objects[i] for i in idx), tuple(self.positions[i] for i in idx), sensors)  # fmt: skip


class Augment(FrozenConfig):
    """Paper 5.1's augmentation, in the model-input frame (Z up): mirror x and/or y, rotate about Z
    by a random multiple of 90 degrees (`right_angles`) plus up to +-`rotate_deg`, resample the
    points with replacement, add Gaussian noise.

    Right angles, not any angle: equipment is box-like, and completion learns far more when its
    input stays axis-aligned (the `complete` stage aligns each object's footprint with the axes
    first). Measured, small preset, 300 steps: CD-l2 300 x 1e4 without rotation against 338 with
    rotations anywhere in +-180 degrees (identity 450)."""

    mirror: float = Field(0.5, description="Probability, per axis.")
    right_angles: bool = True
    rotate_deg: float = 10.0
    resample: bool = True
    noise: float = Field(0.003, description="Sigma, in units of the longest side.")
    scale: tuple[float, float] = Field(
        (0.85, 1.15), description="Per-axis stretch: the evaluation frame differs a little."
    )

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


# ---------------------------------------------------------------- partial scans of real runs


def objects_of_run(output: str | Path, cache_root: str | Path | None = None) -> list:
    """The segmented objects of a finished `dtpipe run` (its OUTPUT folder): the last `segment`
    stage's PointClouds of kind "object", read from the cache the run used (or `cache_root`)."""
    from dtpipe.cache import Cache
    from dtpipe.engine import SUMMARY, previous_summary

    output = Path(output)
    summary = previous_summary(output)
    if summary is None:
        raise BadInput(
            str(output / SUMMARY), "no summary of a run", fix="give the OUTPUT folder of a `dtpipe run`"
        )
    if summary.get("status") != "ok":
        raise BadInput(
            str(output / SUMMARY), f"the run failed: {summary.get('error')}", fix="fix it and run it again"
        )
    segs = [st for st in summary.get("stages", []) if st.get("type") == "segment" and st.get("key")]
    if not segs:
        raise BadInput(str(output / SUMMARY), "the run has no segment stage",
                       fix="run a pipeline that segments the scene, e.g. pipelines/workshop.yaml")  # fmt: skip
    cache = Cache(cache_root or summary["cache"])
    entry = cache.lookup("segment", segs[-1]["key"])
    if entry is None:
        raise BadInput(str(output / SUMMARY), f"its segment output is no longer in the cache {cache.root}",
                       fix="run the pipeline again (or give --cache)")  # fmt: skip
    return [c for c in cache.load(entry) if c.meta.get("kind") == "object"]


def write_partials(dest: str | Path, runs: list[tuple[str, list]], *, n_points: int = 2048, min_points: int = 200,
                   seed: int = 0) -> dict:  # fmt: skip
    """Write the objects of `runs` ((label, PointClouds) each) as a data folder of partial scans
    only: each object with at least `min_points` points, as `object_frame` puts it, (n_points, 3)
    float32, in `dest`/<label>_<object>.npy; index.json last (atomically), so a folder is never read
    half-written. Returns the index document, with the objects left out under "skipped"."""
    from dtpipe.atomic import write_atomic

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "index.json").unlink(missing_ok=True)  # its files are about to be rewritten
    rng = np.random.default_rng(seed)
    pairs, skipped = [], []
    for label, clouds in runs:
        for c in clouds:
            name = f"{label}/{c.name}"
            if len(c) < min_points:
                skipped.append({"object": name, "points": len(c)})
                continue
            world = c.points.astype(np.float64) @ c.pose[:3, :3].T + c.pose[:3, 3]
            inside, _, _ = object_frame(world, n_points, rng)
            file = f"{label.replace('/', '_')}_{c.name}.npy"
            np.save(dest / file, inside.astype(np.float32))
            pairs.append(
                {"partial": file, "class": c.meta.get("class", "object"), "object": name, "points": len(c)}
            )
    doc = {"format": 1, "n_points": n_points, "source": "real scans", "pairs": pairs, "skipped": skipped}
    if not pairs:
        raise BadInput(str(dest), f"no object with at least {min_points} points in {len(runs)} run(s)",
                       fix="lower --min-points or check the segment stage's output")  # fmt: skip
    write_atomic(dest / "index.json", json.dumps(doc, indent=1).encode())
    return doc
