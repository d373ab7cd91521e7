"""Complete each segmented object: fill what the scanners missed, as the object's own scan vouches.

Runs once per object of a segmented collection (items whose meta `kind` is "structure", floor and
walls, pass through unchanged), with the whole cleaned cloud on the optional `scene` port. The
candidates (`candidates`) each infer the object's whole surface from its observed points:

- `fmpnet`: the FMPNet model (`model`, the shipped one by default), `passes` times on seeded
  resamplings of the object turned by successive right angles (the model learns on axis-aligned
  objects, so each pass first aligns the footprint's minimum-area rectangle with the axes,
  `data.object_frame`); what at least a third of the other passes agree on is kept, moved to the
  mean of its neighbours and thinned to the observed point spacing (`_consensus`);
- `fmpnet_adapted`: the same after `adapt_steps` self-supervised steps on the object's own scan
  (test-time adaptation; slow on a CPU);
- `box`, `cylinder`, `mirror`: the shape priors of `_priors` (upright box, vertical surface of
  revolution with the scanned profile, reflections across the footprint's mid-planes, each
  only where the scan bears it out: `_priors.MIRROR_NEW`). A
  mirrored object also gets its levels (`_priors.levels`, `FINISHED`): the horizontal surfaces
  its scan shows below the scanners, its top too where it is below them, carried across it,
  each dropped where a scanner saw through; no reflection restores a top that no side shows.
  Every object, whatever was chosen, gets the undersides of the slabs its scan shows from above
  (`_priors.undersides`): no scanner above a table sees under its top; with `boards`, both faces
  of each board its scan shows from above, from below or only at its edge, carried across it
  (`_priors.boards`: a shelf board above the scanners, or at their height, a rack's deck seen
  from afar at pieces of its front edge; kept only where no
  scanner saw through `OPAQUE` of it, or, where the scan shows one face of it, cut back from
  what a scanner saw through, `TRIM`: a table's top running on into a notch); with
  `facets`, each flat face filled over the hull of what the scan shows of it, and between two
  pieces of it in line (`_priors.facets`: a side met at a grazing angle returns a few points, a
  neighbour's shadow none, a belt's middle far from every scanner hardly any); and, with
  `lids`, unless a prior that closes the object itself was chosen (`CLOSED`), the hidden top and
  sides of each solid block its walls' upper edges outline (`_priors.lids`: a machine's body and
  the head on it; a box on a shelf board, its top alone; less the cells under it where a
  scanner's ray reached the block's own wall, the notch beside an L-shaped body, and kept only
  where no scanner saw through `SOLID` of them); with `pipes`, each pipe or round column part
  of whose round the scan shows, closed all round (`_priors.pipes`: a pipe rack's above the
  scanners, a robot's base; kept only where no scanner saw through `OPAQUE` of it); with
  `beams`, the hidden back and bottom of each raised box-section beam the scan shows on one face
  and its top, and its twin's section across the object where the scan shows only the twin's
  outer face (`_priors.beams`: a conveyor's side rails; kept likewise); with `loads`, the hidden
  top of each load on a rack's shelf (its top board too) seen only in front, back to the rack's
  far side or what the scan shows behind it (`_priors.loads`: boxes on shelves above the scanners; it needs the
  scanners' positions; kept where no scanner saw through `SOLID` of it); and, with `posts`,
  unless `CLOSED`, the two hidden faces of each upright box-section post the scan shows on two
  adjacent faces (`_priors.posts`: a table's legs, a rack's uprights, a pipe rack's posts; it
  needs the scanners' positions; kept where no scanner saw through `OPAQUE` of them); boards,
  facets, lids, pipes, beams, loads and posts only where they add `SMALL_FILL` of the observed
  points; all these `FINISH_ALL`, not with `select: none`.

The **self-check** (`select: auto`) picks among them from the scan alone. It hides `trials`
patches of the observed points (the top first, as scanners miss a machine's top; `_patches`), lets
each candidate complete what is left, and scores *recall* (the share of what hiding took away
that comes back within `tolerance`) and *precision* (of what the candidate adds around the patch
where the whole scan saw, the share on the scan). *Plausibility* is the share of the candidate's
completion of the whole scan that no scanner saw through (by more than `plausible_depth`, so that
a face fitted across a shallow recess does not count against it). The score is the F1 of recall
and precision x plausibility; the best candidate passing `min_score`, `min_precision` and
`min_plausible` that adds something to the whole scan completes the object, else it is left as
scanned ("none"; the cloud goes on unchanged but for its slabs' undersides). The choice, every
score and what each finishing prior added (`finishes`) are in meta["completion"] (and so in the
USD's customData).

The winner's points farther than `fill_distance` from every observed point are added (so
completion only fills what is missing), unless `free_space` finds that a scanner which saw the
object would have seen them (`freespace.FreeSpace`: in front of the nearest return around its
ray, of the whole scene when the stage has it, so other objects occlude too; a surface the ray
would meet above `freespace.GRAZING` degrees is not ruled out, as it returns nothing). Added
points copy the intensity and colour of their nearest observed point. The output carries oriented
normals for the mesh stage: observed points' face the scanner that saw them, added points' the
way the prior's normals do (out of the box, the vessel, the slab), else away from the object's
bounding-box centre. The model's weights file enters the cache key by its SHA-256.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from dtpipe.artifacts import PointCloud
from dtpipe.completion import freespace
from dtpipe.completion.freespace import FreeSpace
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig, asset_path

VERSION = 116
TAKES = (
    In(PointCloud, "cloud"),
    In(PointCloud, "scene", optional=True, doc="the whole cleaned cloud, so that other objects occlude too"),
)
GIVES = PointCloud

log = logging.getLogger(__name__)
PRIOR = 20  # self-check: points of precision 1 every candidate starts with
SMALL_FILL = 0.02  # boards, facets, lids, pipes, beams, loads, posts: what adds fewer points than this share of the observed adds none
FINISHED = {"mirror": "levels"}  # a chosen candidate -> the prior that completes it further
FINISH_ALL = ("undersides", "boards", "facets", "lids", "pipes", "beams", "loads", "posts")  # every object, whatever was chosen (the last 7 if asked)
CLOSED = ("box", "cylinder")  # chosen, these close the object's top and sides themselves: no lids, no posts
SOLID = 0.9  # lids, loads: the least share of a lid's and its sides' (a load's top's) points off the scan no scanner saw through
OPAQUE = 0.97  # boards, pipes, beams, posts: the same for a board's faces, a pipe's round, a beam's back, a post's (each stops every ray; a plane through pipes, a desk's drawers, does not)
TRIM = 4  # boards: spacings (in plan) a board seen on one face is cut back by from what was seen through
TRIM_SHARE = 0.25  # boards: ... where that cuts at most this share of its points off the scan (else it goes)
Candidate = Literal["fmpnet", "fmpnet_adapted", "box", "cylinder", "mirror"]


def _shipped() -> Path:
    from dtpipe.completion.shipped import SHIPPED

    return SHIPPED.with_suffix(".safetensors")


class Config(StageConfig):
    model: asset_path(".safetensors", ".json") = Field(  # type: ignore[valid-type]
        default_factory=_shipped,
        json_schema_extra={"shown_default": "shipped"},
        description="FMPNet weights (.safetensors, with its .json beside it); default: the model shipped with dtpipe.",
    )
    candidates: list[Candidate] = Field(
        ["fmpnet", "box", "cylinder", "mirror"],
        min_length=1,
        description="Completions the self-check weighs for each object; where none passes, the scan stays as it is.",
    )
    select: Literal["auto", "none", "fmpnet", "fmpnet_adapted", "box", "cylinder", "mirror"] = Field(
        "auto",
        description="auto: the candidate that best restores hidden patches of the object's own scan; or always this one.",
    )
    trials: int = Field(
        3, ge=1, le=8, description="Self-check: patches hidden per object (the top first)."
    )
    min_score: float = Field(
        0.3,
        ge=0,
        le=1,
        description="Self-check: the lowest score that completes; below it the scan is left as it is.",
    )
    min_precision: float = Field(
        0.5,
        ge=0,
        le=1,
        description="Self-check: the least precision times plausibility (the share of its completion no scanner saw through) that completes.",
    )
    min_plausible: float = Field(
        0.5,
        ge=0,
        le=1,
        description="Self-check: the least share of a candidate's completion that no scanner saw through.",
    )
    plausible_depth: float = Field(
        0.1,
        ge=0,
        description="Self-check: a candidate's point counts as seen through only this far in front of what a scanner saw, metres (a face fitted across a shallow recess is not).",
    )
    tolerance: float | None = Field(
        None,
        gt=0,
        description="Self-check: a point is restored within this distance, metres (default: a point spacing, at least 1.5 cm).",
    )
    passes: int = Field(
        8,
        ge=1,
        le=16,
        description="FMPNet passes per object, resampled and turned by right angles; what a third of the others agree on is kept.",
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
    boards: bool = Field(
        True,
        description="Carry each board an object's scan shows (from above, from below or at its edge: shelf boards, decks, table tops) across it, both faces; not with select: none.",
    )
    facets: bool = Field(
        True,
        description="Fill every flat face of each object over the hull of what its scan shows of it (grazing stretches, shadows); not with select: none.",
    )
    lids: bool = Field(
        True,
        description="Close the hidden top and sides of each solid block of an object (a machine's body, its head, a cabinet; a box on a shelf, its top) where its walls' upper edges outline it; not with select: none.",
    )
    pipes: bool = Field(
        True,
        description="Close each pipe or round column part of whose round an object's scan shows (a pipe rack's pipes above the scanners, a robot's base) all round; not with select: none.",
    )
    beams: bool = Field(
        True,
        description="Close each raised box-section beam an object's scan shows on one face and its top (a conveyor's side rails) behind and under, and its twin across the object seen only on its outer face; not with select: none.",
    )
    loads: bool = Field(
        True,
        description="Close the hidden top of each load on a rack's shelf (under another, or a rack's top board: a box above the scanners, seen only in front) back to the rack's far side; needs the scanners' positions; not with select: none.",
    )
    posts: bool = Field(
        True,
        description="Close each upright box-section post an object's scan shows on two adjacent faces (a table's leg, a rack's upright, a pipe rack's post) behind; needs the scanners' positions; not with select: none.",
    )
    min_points: int = Field(
        64, ge=1, description="Objects with fewer observed points are passed through uncompleted."
    )
    adapt_steps: int = Field(
        10, ge=1, description="fmpnet_adapted: self-supervised steps on the object's own scan first."
    )
    adapt_lr: float = Field(1e-5, gt=0, description="fmpnet_adapted: learning rate of test-time adaptation.")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1, ...")
    seed: int = Field(0, description="Seed of resampling, the self-check's patches and test-time adaptation.")

    @model_validator(mode="after")
    def _adaptation_is_used(self) -> Config:
        asked = {"adapt_steps", "adapt_lr"} & self.model_fields_set
        used = (
            "fmpnet_adapted" in self.candidates if self.select == "auto" else self.select == "fmpnet_adapted"
        )
        if asked and not used:
            raise ValueError(f"{', '.join(sorted(asked))} only apply to the fmpnet_adapted candidate: "
                             "add it to candidates (or select it)")  # fmt: skip
        return self


def _nearest(query: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into `points` (m, 3) of each query's (n, 3) nearest point, and the distance."""
    import open3d as o3d

    if not len(query):
        return np.zeros(0, np.int64), np.zeros(0)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points.astype(np.float32)))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(query.astype(np.float32)), 1)
    return idx.numpy()[:, 0].astype(np.int64), np.sqrt(d2.numpy()[:, 0].astype(np.float64))


def _thin(points: np.ndarray, spacing: float) -> np.ndarray:
    """One point per cube of side `spacing` (the first), so predictions reach the scan's density."""
    if not len(points):
        return points
    from dtpipe.stages._grid import voxel_index

    first, _ = voxel_index(points, spacing)
    return points[np.sort(first)]


def _consensus(passes: list[np.ndarray], radius: float, spacing: float) -> np.ndarray:
    """What several predictions (k of (m, 3) each) agree on: each point with neighbours of at least a
    third of the other passes within `radius`, moved to the centroid of those neighbours (the
    passes scatter independently about the surface, so their mean lies closer to it), thinned to
    `spacing`."""
    import open3d as o3d

    union = np.concatenate(passes)
    if len(passes) < 2:
        return _thin(union, spacing)
    which = np.concatenate([np.full(len(p), k) for k, p in enumerate(passes)])
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(union.astype(np.float32)))
    nns.hybrid_index(radius)
    idx, _, counts = nns.hybrid_search(o3d.core.Tensor(union.astype(np.float32)), radius, 8 * len(passes))
    idx, counts = idx.numpy(), counts.numpy()
    valid = np.arange(idx.shape[1])[None] < counts[:, None]
    safe = np.where(valid, idx, 0)
    votes = np.zeros((len(union), len(passes)), bool)
    rows = np.broadcast_to(np.arange(len(union))[:, None], safe.shape)
    votes[rows[valid], which[safe[valid]]] = True
    agree = votes.sum(1) - 1 >= (len(passes) - 1) / 3
    w = valid[..., None]
    mean = (union[safe] * w).sum(1) / np.maximum(counts, 1)[:, None]
    return _thin(mean[agree], spacing)


def _normals(points: np.ndarray, cloud: PointCloud, observed: int, spacing: float,
             outward: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Unit normals (n, 3) of `points` (the cloud's frame): estimated over about 3 spacings, the
    first `observed` turned towards their scanner, the rest the way `outward` (n - observed, 3)
    says (a prior's normals, out of the object; NaN rows where unknown), else away from the
    bounding-box centre."""
    from dtpipe.stages import _o3d
    from dtpipe.stages.mesh import orient_to_sensors

    pc = _o3d.cloud(points)
    pc.estimate_normals(_o3d.o3d().geometry.KDTreeSearchParamHybrid(radius=max(spacing, 1e-3) * 2, max_nn=30))
    n = np.asarray(pc.normals).copy()
    pts = points.astype(np.float64)
    index = cloud.point_sensors()
    if index is not None:
        n[:observed] = orient_to_sensors(pts[:observed], n[:observed], cloud.sensors, index)
        start = observed
    else:
        start = 0
    centre = (pts.min(0) + pts.max(0)) / 2
    away = pts - centre
    if outward is not None:
        known = np.flatnonzero(np.isfinite(outward).all(1))
        away[observed + known] = outward[known]
    inward = start + np.flatnonzero(np.einsum("ij,ij->i", n[start:], away[start:]) < 0)
    n[inward] *= -1
    return n.astype(np.float32)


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


class _Completer:
    """The candidates for one object: each maps observed world points (n, 3) to surface points.
    With `views` (the object's FreeSpace) and `pose` (its cloud's), a prior's parts that stand
    mostly where a scanner saw through are dropped; `eye` is the lowest height of the scanners
    that saw the object (world z; inf where unknown), below which `levels` looks for levels."""

    def __init__(self, config: Config, spacing: float, limit: float, views: FreeSpace | None = None,
                 pose: np.ndarray | None = None, eye: float = np.inf,
                 origins: np.ndarray | None = None) -> None:  # fmt: skip
        self.config, self.spacing, self.limit, self.views, self.pose = config, spacing, limit, views, pose
        self.eye, self.origins = eye, origins
        self._models: dict[str, object] = {}
        self.doc: dict | None = None

    def _model(self, name: str, world: np.ndarray):
        import torch

        from dtpipe.completion import checkpoint

        if "fmpnet" not in self._models:
            try:
                device = torch.device(self.config.device)
                self._models["fmpnet"], self.doc = checkpoint.load(self.config.model, device)
            except RuntimeError as err:
                raise BadInput(
                    self.config.device, f"device unavailable: {err}", fix="set device: cpu"
                ) from None
        # adapted once, on the whole scan: the self-check's hidden patches are then not hidden from
        # it, so its scores flatter it (adapting per patch would cost `trials` times the steps)
        if name == "fmpnet_adapted" and name not in self._models:
            from dtpipe.completion.data import box_frame, normalise, object_frame

            model = self._models["fmpnet"]
            inside, _, _ = object_frame(world, model.config.n_points, np.random.default_rng(self.config.seed))
            x = torch.from_numpy(inside.astype(np.float32))[None].to(torch.device(self.config.device))
            self._models[name] = _adapt(model, normalise(x, *box_frame(x)), self.config)
        return self._models[name]

    def fmpnet(self, world: np.ndarray, name: str = "fmpnet") -> np.ndarray:
        import torch

        from dtpipe.completion.data import box_frame, denormalise, normalise, object_frame

        model = self._model(name, world)
        device = torch.device(self.config.device)
        rng = np.random.default_rng(self.config.seed)
        out = []
        for k in range(self.config.passes):
            inside, centre, turn = object_frame(world, model.config.n_points, rng)
            c, s = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
            quarter = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            x = torch.from_numpy((inside @ quarter.T).astype(np.float32))[None].to(device)
            frame = box_frame(x)
            with torch.no_grad():
                y = denormalise(model(normalise(x, *frame)), *frame)[0].cpu().double().numpy()
            out.append((y @ quarter) @ turn + centre)
        return _consensus(out, max(3 * self.spacing, 0.03), self.spacing)

    def __call__(self, name: str, world: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Candidate `name`'s surface points (m, 3) for observed points `world` (n, 3), their unit
        normals (m, 3) (estimated where the candidate does not know them), and whether those face
        out of the object (a prior's do; estimated ones may face either way)."""
        from dtpipe.stages import _priors

        if name == "none":
            return np.zeros((0, 3)), np.zeros((0, 3)), False
        if name.startswith("fmpnet"):
            points, normals, parts = self.fmpnet(world, name), None, []
        else:
            needs_eye = name in ("levels", "undersides", "boards", "loads", "lids")  # they need the scanners' height
            extra: dict = {"eye": self.eye} if needs_eye else {}
            if name in ("facets", "loads", "posts") and self.origins is not None and len(self.origins) == len(world):
                extra["origins"] = self.origins  # and these where each point's scanner stood
            if name == "lids" and self.views is not None:  # where the rays through a block's inside ended
                extra["through"] = self._through
            points, normals, *parts = _priors.PRIORS[name](world, self.spacing, **extra)
        oriented = normals is not None
        if normals is None and len(points):
            normals = _priors._normals(points)
        elif normals is None:  # a candidate with nothing to add
            points, normals = np.zeros((0, 3)), np.zeros((0, 3))
        normals = np.asarray(normals, np.float64).reshape(-1, 3)
        if parts and self.views is not None and len(points):
            need = {"lids": SOLID, "loads": SOLID, "boards": OPAQUE, "pipes": OPAQUE, "beams": OPAQUE, "posts": OPAQUE}.get(name, self.config.min_plausible)
            keep = self._plausible_parts(world, points, normals, parts[0], need, trim=name == "boards")
            points, normals = points[keep], normals[keep]
        return points, normals, oriented

    def _through(self, points: np.ndarray) -> np.ndarray:
        """Where the rays of the scanners that saw the object ended that passed the world points
        (m, 3) by more than `plausible_depth` -> world points (scanners, m, 3), NaN where none."""
        inv = np.linalg.inv(self.pose)
        ends = self.views.returns(points @ inv[:3, :3].T + inv[:3, 3], max(self.limit, self.config.plausible_depth))
        return ends @ self.pose[:3, :3].T + self.pose[:3, 3]

    def _plausible_parts(self, world: np.ndarray, points: np.ndarray, normals: np.ndarray,
                         parts: np.ndarray, need: float, trim: bool = False) -> np.ndarray:  # fmt: skip
        """(m,) bool: the points of the parts (numbers (m,)) whose points away from the scan `world`
        (n, 3) stand where no scanner saw through (`_fill`'s plausibility, part by part) in at least
        `need` of cases. With `trim` (boards), a part one of whose faces (the points of one normal
        direction) lies on the scan for at least half its points (a table's top seen from above:
        its extent is known but for its hull's overshoot) is instead cut back in plan to `TRIM`
        spacings from what was seen through (a notch its hull ran into), where that cuts off at
        most `TRIM_SHARE` of its points away from the scan."""
        far = _nearest(points, world)[1] > self.limit
        deep = _hidden(self.views, self.pose, points, normals, max(self.limit, self.config.plausible_depth))
        keep = np.ones(len(points), bool)
        flat = points * [1.0, 1.0, 0.0]  # in plan (`trim`): a board's two faces together
        for part in np.unique(parts):
            mine = parts == part
            at = mine & far
            if not at.any() or (deep & at).sum() >= need * at.sum():
                continue
            keep[mine] = False
            if not trim:
                continue
            faces = [mine & (np.sign(normals[:, 2]) == up) for up in (1.0, -1.0)]
            if not any(f.any() and (f & ~far).sum() >= f.sum() / 2 for f in faces):
                continue
            through = np.flatnonzero(at & ~deep)
            cut = np.zeros(len(points), bool)
            cut[mine] = _nearest(flat[mine], flat[through])[1] <= TRIM * self.spacing
            if (cut & at).sum() <= TRIM_SHARE * at.sum():
                keep[mine & ~cut] = True
        return keep


def _hidden(
    views: FreeSpace, pose: np.ndarray, points: np.ndarray, normals: np.ndarray, margin: float
) -> np.ndarray:
    """`views.hidden` of world points (m, 3) with normals (m, 3) or None, for an object cloud at `pose`."""
    inv = np.linalg.inv(pose)
    turned = None if normals is None else normals @ inv[:3, :3].T
    return views.hidden(points @ inv[:3, :3].T + inv[:3, 3], margin, turned)


def _eye(cloud: PointCloud) -> float:
    """The lowest height (world z) of the scanners that saw `cloud`; inf where they are not known."""
    index = cloud.point_sensors()
    if index is None or not len(cloud):
        return float("inf")
    origins = cloud.sensors[np.unique(index), :3, 3] @ cloud.pose[:3, :3].T + cloud.pose[:3, 3]
    return float(origins[:, 2].min())


def _origins(cloud: PointCloud) -> np.ndarray | None:
    """(n, 3): the world position of the scanner that saw each point of `cloud`; None where unknown."""
    index = cloud.point_sensors()
    if index is None:
        return None
    return cloud.sensors[index, :3, 3] @ cloud.pose[:3, :3].T + cloud.pose[:3, 3]


def _patches(world: np.ndarray, trials: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Masks (n,) bool of patches of the observed points to hide, as a neighbour's shadow or a
    scanner's blind top would: balls a quarter of the footprint's longest side across, the first
    about the middle of the top, the others about seeded observed points. A patch with over 40 % of
    the points (it would leave too little to complete from) or under 16 is skipped."""
    from dtpipe.stages._priors import footprint

    c, _, h, _, z1 = footprint(world)
    radius = max(0.5 * float(h.max()), 0.05)
    top = int(np.argmin(np.linalg.norm(world - [c[0], c[1], z1], axis=1)))
    centres = [top] + rng.choice(len(world), 4 * trials, replace=len(world) < 4 * trials).tolist()
    out = []
    for k in centres:
        mask = np.linalg.norm(world - world[k], axis=1) < radius
        if 16 <= mask.sum() <= 0.4 * len(world):
            out.append(mask)
        if len(out) == trials:
            break
    return out


def _f1(p: float, r: float) -> float:
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def _fill(name: str, world: np.ndarray, cloud: PointCloud, views: FreeSpace, complete: _Completer, limit: float,
          config: Config) -> dict:  # fmt: skip
    """Candidate `name` on the whole scan: its points `pred` (m, 3) world, `normals` (m, 3), the
    nearest observed point `idx` (m,) of each, `far` (m,): farther than `limit` from every observed
    point, `new` (m,): far and not seen by any scanner (or far only, without `free_space`), and
    `plausible`: the share of its far points that no scanner saw through by more than
    `plausible_depth` (a box face across a recess is plausible, a box around a robot arm is not),
    `oriented` (m,): whether the normal faces out of the object."""
    pred, normals, oriented = complete(name, world)
    idx, dist = _nearest(pred, world)
    far = dist > limit
    new = far & _hidden(views, cloud.pose, pred, normals, limit) if config.free_space else far
    deep = _hidden(views, cloud.pose, pred, normals, max(limit, config.plausible_depth))
    plausible = float((far & deep).sum() / far.sum()) if far.any() else 1.0
    return {"pred": pred, "normals": normals, "idx": idx, "far": far, "new": new, "plausible": plausible,
            "oriented": np.full(len(pred), oriented)}  # fmt: skip


def _join(fill: dict, more: dict, limit: float) -> dict:
    """Two `_fill`s as one; `more`'s points within `limit` of what `fill` adds are left out (as
    if they lay on the scan: neither added nor counted as seen)."""
    near = np.zeros(len(more["pred"]), bool)
    if fill["new"].any() and len(near):
        near = _nearest(more["pred"], fill["pred"][fill["new"]])[1] <= limit
    new, far = more["new"] & ~near, more["far"] & ~near
    joined = {k: np.concatenate([fill[k], more[k]]) for k in ("pred", "normals", "idx", "oriented")}
    return joined | {"far": np.concatenate([fill["far"], far]), "new": np.concatenate([fill["new"], new]),
                     "plausible": fill["plausible"], "finish_added": int(new.sum())}  # fmt: skip


def _self_check(world: np.ndarray, cloud: PointCloud, views: FreeSpace, complete: _Completer, names: list[str],
                config: Config, spacing: float, limit: float, plausible: dict[str, float]) -> dict[str, dict]:  # fmt: skip
    """Per candidate: mean recall and precision over the hidden patches, the share of its
    whole completion no scanner contradicts (`plausible`), and the score: the F1 of the recall and
    the precision times the plausibility."""
    tol = config.tolerance or max(spacing, 0.015)
    reach = max(3 * tol, 0.1)  # an added point this near the hidden patch is judged by it
    scores: dict[str, list] = {n: [] for n in names}
    for held in _patches(world, config.trials, np.random.default_rng(config.seed)):
        kept, lost = world[~held], world[held]
        lost = lost[_nearest(lost, kept)[1] > tol]  # what hiding the patch took away
        if len(kept) < config.min_points or len(lost) < 8:
            continue
        for name in names:
            pred, normals, _ = complete(name, kept)
            far = _nearest(pred, kept)[1] > limit
            add, normals = pred[far], normals[far]
            recall = float((_nearest(lost, add)[1] <= tol).mean()) if len(add) else 0.0
            # what it adds about the patch, where the whole scan saw, must lie on the scan
            close = _nearest(add, lost)[1] <= reach
            near, normals = add[close], normals[close]
            checkable = near[~_hidden(views, cloud.pose, near, normals, limit)] if len(near) else near
            on = int((_nearest(checkable, world)[1] <= tol).sum()) if len(checkable) else 0
            precision = (on + PRIOR) / (len(checkable) + PRIOR)  # a few checkable points say little
            scores[name].append((recall, precision))
    out = {}
    for name, rows in scores.items():
        r = float(np.mean([x[0] for x in rows])) if rows else 0.0
        p = float(np.mean([x[1] for x in rows])) if rows else 1.0
        q = plausible.get(name, 1.0)
        out[name] = {"recall": round(r, 4), "precision": round(p, 4), "plausible": round(q, 4),
                     "score": round(_f1(p * q, r), 4), "trials": len(rows)}  # fmt: skip
    return out


def run(inputs: tuple[PointCloud], config: Config) -> PointCloud:
    cloud, scene = inputs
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
    world = cloud.points.astype(np.float64) @ cloud.pose[:3, :3].T + cloud.pose[:3, 3]
    spacing = freespace.spacing(world)
    limit = config.fill_distance or freespace.FILL * spacing
    views = FreeSpace(cloud, scene)
    complete = _Completer(config, spacing, limit, views, cloud.pose, _eye(cloud), _origins(cloud))
    chosen, scores, fills = _choose(world, cloud, views, complete, config, spacing, limit)
    fill = fills.get(chosen) or _fill(chosen, world, cloud, views, complete, limit, config)
    # the levels close what no reflection restores (a top no side shows); a slab's underside no
    # scanner above it sees, whatever else completes the object (unless told to add nothing)
    finishes = {}
    finishers = [FINISHED[chosen]] if chosen in FINISHED else []
    asked = {n: getattr(config, n) for n in FINISH_ALL if n in Config.model_fields}  # each switch of its own
    finishers += [n for n in FINISH_ALL if asked.get(n, True) and not (n in ("lids", "posts") and chosen in CLOSED)
                  ] if config.select != "none" else []  # fmt: skip
    for name in finishers:
        joined = _join(fill, _fill(name, world, cloud, views, complete, limit, config), limit)
        if name in asked and joined["finish_added"] < SMALL_FILL * len(cloud):
            finishes[name] = 0  # a few points across a face change the mesh more than they fill
            continue
        fill = joined
        finishes[name] = fill["finish_added"]
    far, new = fill["far"], fill["new"]
    meta = {**cloud.meta, "completion": {
        "method": chosen, "scores": scores, "added": int(new.sum()), "observed": len(cloud), "fill_distance": limit,
        "seen_dropped": int((far & ~new).sum()), "spacing": spacing,
        "model": complete.doc["weights_sha256"] if complete.doc else None,
        "finishes": finishes,
    }}  # fmt: skip
    log.info("%s: %s (self-check %s); %d observed points, %d added, %d dropped as seen", cloud.name, chosen,
             ", ".join(f"{k} {v['score']:.2f}" for k, v in scores.items()) or "not run", len(cloud), int(new.sum()),
             int((far & ~new).sum()))  # fmt: skip
    if not new.any():  # nothing to add: the scan goes on as it came, so its mesh is the one without completion
        return cloud.replace(meta=meta)
    return _completed(cloud, fill, limit, meta)


def _choose(
    world: np.ndarray,
    cloud: PointCloud,
    views: FreeSpace,
    complete: _Completer,
    config: Config,
    spacing: float,
    limit: float,
) -> tuple[str, dict[str, dict], dict[str, dict]]:
    """The candidate that completes the object (`select`, or with auto the best the self-check lets
    through, else "none"), every candidate's self-check scores, and the fills computed on the way."""
    if config.select != "auto":
        return config.select, {}, {}
    names = list(dict.fromkeys(config.candidates))
    fills = {n: _fill(n, world, cloud, views, complete, limit, config) for n in names}
    scores = _self_check(world, cloud, views, complete, names, config, spacing, limit,
                         {n: f["plausible"] for n, f in fills.items()})  # fmt: skip
    # a candidate that adds nothing to the whole scan (a prior that finds no shape there) is no choice
    fit = [n for n in names if scores[n]["precision"] * scores[n]["plausible"] >= config.min_precision
           and scores[n]["plausible"] >= config.min_plausible and scores[n]["score"] >= config.min_score
           and fills[n]["new"].any()]  # fmt: skip
    return (max(fit, key=lambda n: scores[n]["score"]) if fit else "none"), scores, fills


def _completed(cloud: PointCloud, fill: dict, limit: float, meta: dict) -> PointCloud:
    """`cloud` with the points `fill` adds (in the cloud's frame, each with the attributes of the
    observed point nearest it), and normals for all (the added ones as their prior knows them)."""
    new = fill["new"]
    nearest = fill["idx"][new]
    inv = np.linalg.inv(cloud.pose)
    local = fill["pred"][new] @ inv[:3, :3].T + inv[:3, 3]

    def extend(arr):
        return None if arr is None else np.concatenate([arr, arr[nearest]])

    points = np.concatenate([cloud.points, local.astype(np.float32)])
    outward = np.where(fill["oriented"][new][:, None], fill["normals"][new] @ inv[:3, :3].T, np.nan)
    normals = _normals(points, cloud, len(cloud), limit, outward)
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
