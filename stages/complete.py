"""Complete each segmented object with FMPNet: fill what the scanners could not see.

Runs once per object of a segmented collection (items whose meta `kind` is "structure", floor and
walls, pass through unchanged). The object's points are resampled to the model's input size
(seeded), turned about Z so that the minimum-area rectangle of their footprint is axis-aligned
(the model learns on axis-aligned objects, `data.Augment`), normalised to their bounding box,
completed, and mapped back; observed points are all
kept, and the predicted points farther than `fill_distance` from every observed point are added
(so completion only fills what is missing), unless `free_space` finds that a scanner which saw the
object would have seen them too (`_hidden`). Added points copy the intensity and colour of their
nearest observed point, and are counted in meta["completion"]. The output carries oriented normals
for the mesh stage: observed points' face the scanner that saw them, added points' face away from
the object's bounding-box centre (no scanner saw them). The model's weights file enters
the cache key by its SHA-256.

`adapt_steps` > 0 first fine-tunes a copy of the model for that many self-supervised steps on the
object's own partial scan (test-time adaptation), with augmented copies as the batch.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from pydantic import Field

from dtpipe.artifacts import PointCloud
from dtpipe.errors import BadInput
from dtpipe.stage import AssetPath, In, StageConfig

VERSION = 3
TAKES = (In(PointCloud, "cloud"),)
GIVES = PointCloud

log = logging.getLogger(__name__)


def _shipped() -> Path:
    from dtpipe.completion.shipped import SHIPPED

    return SHIPPED.with_suffix(".safetensors")


class Config(StageConfig):
    model: AssetPath = Field(
        default_factory=_shipped,
        json_schema_extra={"shown_default": "shipped"},
        description="FMPNet weights (.safetensors, with its .json beside it); default: the model shipped with dtpipe.",
    )
    fill_distance: float | None = Field(
        None,
        gt=0,
        description="Add predicted points farther than this from every observed point, metres (default: 3x the observed points' median spacing).",
    )
    free_space: bool = Field(
        True,
        description="Add only predicted points that every scanner which saw the object could not have seen: behind its observed surface, not in front of it or beside it.",
    )
    min_points: int = Field(
        64, ge=1, description="Objects with fewer observed points are passed through uncompleted."
    )
    adapt_steps: int = Field(
        0, ge=0, description="Test-time adaptation: self-supervised steps on the object's own scan first."
    )
    adapt_lr: float = Field(1e-5, gt=0, description="Learning rate of test-time adaptation.")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1, ...")
    seed: int = Field(0, description="Seed of resampling and test-time adaptation.")


def _spacing(points: np.ndarray, samples: int = 2048) -> float:
    """Median distance from a point (n, 3) to its nearest neighbour, over `samples` seeded points
    (against all of them: the work grows as n, not n^2)."""
    import torch

    from dtpipe.completion import ops

    p = torch.from_numpy(points.astype(np.float32))[None]
    pick = np.random.default_rng(0).choice(len(points), min(samples, len(points)), replace=False)
    _, d2 = ops.knn(p[:, np.sort(pick)], p, 2)
    return float(np.median(np.sqrt(d2[0, :, 1].numpy())))


def _normals(points: np.ndarray, cloud: PointCloud, observed: int, spacing: float) -> np.ndarray:
    """Unit normals (n, 3) of `points` (the cloud's frame): estimated over about 3 spacings, the
    first `observed` turned towards their scanner, the rest away from the bounding-box centre."""
    from dtpipe.stages import _o3d
    from dtpipe.stages.mesh import orient_to_sensors

    pc = _o3d.cloud(points)
    pc.estimate_normals(_o3d.o3d().geometry.KDTreeSearchParamHybrid(radius=max(spacing, 1e-3) * 2, max_nn=30))
    n = np.asarray(pc.normals).copy()
    pts = points.astype(np.float64)
    if len(cloud.sensors) and (cloud.sensor_index is not None or len(cloud.sensors) == 1):
        index = None if cloud.sensor_index is None else np.asarray(cloud.sensor_index)
        n[:observed] = orient_to_sensors(pts[:observed], n[:observed], cloud.sensors, index)
        start = observed
    else:
        start = 0
    centre = (pts.min(0) + pts.max(0)) / 2
    inward = start + np.flatnonzero(np.einsum("ij,ij->i", n[start:], pts[start:] - centre) < 0)
    n[inward] *= -1
    return n.astype(np.float32)


def _hidden(points: np.ndarray, cloud: PointCloud, min_seen: int = 32, margin: float = 0.0) -> np.ndarray:
    """Which of `points` (m, 3), in the cloud's frame, no scanner that saw the object could have
    seen -> bool (m,). Per sensor with at least `min_seen` of the cloud's points: its points make a
    depth map over (azimuth, elevation) cells of twice their median angular spacing; a point is
    seen if its cell and the eight around it are empty (the rays there passed the object) or it is
    nearer than their nearest point by more than `margin`. Sensors that saw none of the object say
    nothing (out of range, or occluded by something else). Without sensors every point counts as
    hidden. Occluders other than the object itself are not in the cloud, so a point they hide from
    a sensor that saw the object counts as seen."""
    import torch

    from dtpipe.completion import ops

    hidden = np.ones(len(points), bool)
    if not len(cloud.sensors) or (cloud.sensor_index is None and len(cloud.sensors) > 1):
        return hidden
    index = np.zeros(len(cloud), int) if cloud.sensor_index is None else np.asarray(cloud.sensor_index)
    rng = np.random.default_rng(0)

    def polar(xyz: np.ndarray, origin: np.ndarray, towards: float) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth from `towards` x cos(elevation), elevation) (n, 2) and range (n,) from `origin`."""
        v = xyz.astype(np.float64) - origin
        r = np.linalg.norm(v, axis=1)
        el = np.arcsin(np.clip(v[:, 2] / np.maximum(r, 1e-9), -1, 1))
        az = (np.arctan2(v[:, 1], v[:, 0]) - towards + np.pi) % (2 * np.pi) - np.pi
        return np.stack([az * np.cos(el), el], 1), r

    for s in range(len(cloud.sensors)):
        seen = cloud.points[index == s]
        if len(seen) < min_seen:
            continue
        origin = cloud.sensors[s, :3, 3]
        middle = seen.mean(0) - origin
        towards = float(np.arctan2(middle[1], middle[0]))
        ang, r = polar(seen, origin, towards)
        sub = ang[rng.choice(len(ang), min(len(ang), 1024), replace=False)]
        _, d2 = ops.knn(torch.from_numpy(np.pad(sub, ((0, 0), (0, 1))).astype(np.float32))[None],
                        torch.from_numpy(np.pad(ang, ((0, 0), (0, 1))).astype(np.float32))[None], 2)  # fmt: skip
        cell = 2 * max(float(np.median(np.sqrt(d2[0, :, 1].numpy()))), 1e-6)
        keys, inverse = np.unique(np.floor(ang / cell).astype(np.int64), axis=0, return_inverse=True)
        nearest = np.full(len(keys), np.inf)
        np.minimum.at(nearest, inverse.ravel(), r)
        lookup = {k: i for i, k in enumerate(map(tuple, keys.tolist()))}
        p_ang, p_r = polar(points, origin, towards)
        cells = np.floor(p_ang / cell).astype(np.int64).tolist()
        # a point's depth: the nearest return of its cell and the 8 around it (random thinning leaves
        # single cells empty; nine of them hold about 8 points)
        depth = np.array([min((nearest[lookup[k]] for k in ((a + i, b + j) for i in (-1, 0, 1) for j in (-1, 0, 1))
                               if k in lookup), default=np.inf) for a, b in cells])  # fmt: skip
        # seen: in an empty cell (depth inf, the rays there passed the object), or in front of its surface
        hidden &= np.isfinite(depth) & (p_r >= depth - margin)
    return hidden


def _adapt(model, x, config: Config):
    import copy

    import torch

    from dtpipe.completion.data import Augment
    from dtpipe.completion.losses import self_supervised

    model = copy.deepcopy(model).train()
    g = torch.Generator().manual_seed(config.seed)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=config.adapt_lr)
    aug = Augment()  # as in training: right angles, small turns, mirrors
    for _ in range(config.adapt_steps):
        loss, _ = self_supervised(model, aug(x.repeat(4, 1, 1).cpu(), g).to(x.device), generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def run(inputs: tuple[PointCloud], config: Config) -> PointCloud:
    import torch

    from dtpipe.completion import checkpoint, ops
    from dtpipe.completion.data import box_frame, denormalise, normalise, object_frame

    (cloud,) = inputs
    if cloud.meta.get("kind") == "structure":
        return cloud
    if len(cloud) < config.min_points:
        log.info(
            "%s: %d points, fewer than min_points %d: not completed",
            cloud.name,
            len(cloud),
            config.min_points,
        )
        return cloud
    try:
        device = torch.device(config.device)
        model, doc = checkpoint.load(config.model, device)
    except RuntimeError as err:
        raise BadInput(config.device, f"device unavailable: {err}", fix="set device: cpu") from None
    n = model.config.n_points
    rng = np.random.default_rng(config.seed)
    world = cloud.points.astype(np.float64) @ cloud.pose[:3, :3].T + cloud.pose[:3, 3]
    inside, centre, turn = object_frame(world, n, rng)
    x = torch.from_numpy(inside.astype(np.float32))[None].to(device)
    frame = box_frame(x)
    x = normalise(x, *frame)
    if config.adapt_steps:
        model = _adapt(model, x, config)
    with torch.no_grad():
        aligned = denormalise(model(x), *frame)[0].cpu().double().numpy()
    pred = torch.from_numpy((aligned @ turn + centre).astype(np.float32))

    obs = torch.from_numpy(world.astype(np.float32))[None]
    idx, d2 = ops.knn(pred[None], obs, 1)
    limit = config.fill_distance or 3 * _spacing(world)
    inv = np.linalg.inv(cloud.pose)
    local = pred.numpy().astype(np.float64) @ inv[:3, :3].T + inv[:3, 3]
    far = (d2[0, :, 0].sqrt() > limit).numpy()
    new = far & _hidden(local, cloud, margin=limit) if config.free_space else far
    nearest = idx[0, :, 0].numpy()[new]
    local = local[new]

    def extend(arr):
        return None if arr is None else np.concatenate([arr, arr[nearest]])

    points = np.concatenate([cloud.points, local.astype(np.float32)])
    normals = _normals(points, cloud, len(cloud), limit)
    meta = {**cloud.meta, "completion": {"added": int(new.sum()), "observed": len(cloud), "fill_distance": limit,
                                          "seen_dropped": int((far & ~new).sum()), "model": doc["weights_sha256"],
                                          "adapt_steps": config.adapt_steps}}  # fmt: skip
    log.info("%s: %d observed points, %d predicted points added, %d dropped as seen", cloud.name, len(cloud),
             int(new.sum()), int((far & ~new).sum()))  # fmt: skip
    return PointCloud(
        points=points,
        colors=extend(cloud.colors),
        intensity=extend(cloud.intensity),
        normals=normals,
        sensor_index=extend(cloud.sensor_index),
        sensors=cloud.sensors,
        sensor_names=cloud.sensor_names,
        pose=cloud.pose,
        origin=cloud.origin,
        name=cloud.name,
        pose_source=cloud.pose_source,
        meta=meta,
    )
