"""How much of a synthetic scene's true surface a twin's meshes cover, and how close they lie to it.

The truth is sampled and split into *seen* and *hidden* surface by `synth.visibility`; the twin
is every mesh the run exported (equipment and structure), in the truth's world frame. Two
directions, each at the distances in `THRESHOLDS`:

- **coverage** (recall, completeness): the share of a true surface's area within the distance of
  the twin, for its seen part, its hidden part and all of it. Per object, per class, per
  structure role, and over all equipment (area-weighted, and the mean over objects);
- **accuracy** (precision): the twin's meshes, sampled by area, against every true surface:
  mean and 95th-percentile distance and the share within each distance, for equipment meshes,
  structure meshes and all. The F-score of the two (Tanks and Temples' convention) keeps a twin
  from scoring by adding surface everywhere.

Metres; shares in 0..1, None where a part has no area (an object without hidden surface).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

THRESHOLDS = (0.02, 0.05)  # m
TWIN_DENSITY = 2500.0  # twin samples per m^2
TWIN_SAMPLES = (500, 60_000)  # per mesh, at least and at most


def label(t: float) -> str:
    """The key of a distance in the scores: 0.05 -> '5cm'."""
    return f"{t * 100:g}cm"


@dataclass(frozen=True, eq=False)
class TwinMesh:
    """One exported mesh in the truth's world frame: name, kind ('object' or 'structure'), role
    (e.g. 'floor', 'wall'; the mesh's meta), vertices (v, 3) float64, faces (f, 3)."""

    name: str
    kind: str
    role: str | None
    vertices: np.ndarray
    faces: np.ndarray


def _within(d: np.ndarray, w: np.ndarray | None = None) -> dict[str, float | None]:
    if not len(d):
        return {label(t): None for t in THRESHOLDS}
    return {label(t): float(np.average(d <= t, weights=w)) for t in THRESHOLDS}


def _parts(d: np.ndarray, seen: np.ndarray, w: np.ndarray | None = None) -> dict[str, Any]:
    """Coverage of one group of samples: seen, hidden and all, with the seen share of the area."""
    ws = None if w is None else w[seen]
    wh = None if w is None else w[~seen]
    return {
        "seen_share": float(np.average(seen, weights=w)) if len(d) else None,
        "seen": _within(d[seen], ws),
        "hidden": _within(d[~seen], wh),
        "all": _within(d, w),
    }


def _group(rows: list[dict], dists: list[np.ndarray], seens: list[np.ndarray]) -> dict[str, Any]:
    """Area-weighted coverage of several surfaces together."""
    if not rows:
        return {}
    w = np.concatenate(
        [np.full(len(d), r["area_m2"] / max(len(d), 1)) for r, d in zip(rows, dists, strict=True)]
    )
    out = {"surfaces": len(rows), "area_m2": float(sum(r["area_m2"] for r in rows))}
    return out | _parts(np.concatenate(dists), np.concatenate(seens), w)


def _mean_over(rows: list[dict], part: str) -> dict[str, float | None]:
    out = {}
    for t in THRESHOLDS:
        v = [r[part][label(t)] for r in rows if r[part][label(t)] is not None]
        out[label(t)] = float(np.mean(v)) if v else None
    return out


def _accuracy(d: np.ndarray, w: np.ndarray) -> dict[str, Any]:
    if not len(d):
        return {}
    order = np.argsort(d)
    cum = np.cumsum(w[order]) / w.sum()
    return {"area_m2": float(w.sum()), "mean_m": float(np.average(d, weights=w)),
            "p95_m": float(d[order][np.searchsorted(cum, 0.95)]), "within": _within(d, w)}  # fmt: skip


def _f_score(precision: dict, recall: dict) -> dict[str, float | None]:
    out = {}
    for t in THRESHOLDS:
        p, r = precision.get(label(t)), recall.get(label(t))
        out[label(t)] = None if p is None or r is None else (2 * p * r / (p + r) if p + r > 0 else 0.0)
    return out


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform by area on a triangle mesh (vertices (v, 3), faces (f, 3)), seeded."""
    rng = np.random.default_rng(seed)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if len(tri) == 0 or area.sum() <= 0:
        return np.zeros((0, 3))
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def score(surfaces: Sequence, twin: Sequence[TwinMesh], truth_meshes: Sequence[tuple[np.ndarray, np.ndarray]],
          seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """Coverage and accuracy of `twin` against the true `surfaces` (`visibility.Surface`) and
    meshes (vertices (v, 3), faces (f, 3)), all in the truth's world frame; see the module docstring."""
    from dtpipe.synth.visibility import distance, mesh_area, raycaster

    to_twin = raycaster([(m.vertices, m.faces) for m in twin])
    rows, dists, seens = [], [], []
    for s in surfaces:
        d = distance(s.points, to_twin) if twin else np.full(len(s.points), np.inf)
        rows.append({"surface": s.id, "class": s.cls, "kind": s.kind, "area_m2": s.area, **_parts(d, s.seen)})
        dists.append(d)
        seens.append(s.seen)

    def pick(which) -> tuple[list, list, list]:
        k = [i for i, r in enumerate(rows) if which(r)]
        return [rows[i] for i in k], [dists[i] for i in k], [seens[i] for i in k]

    objects = pick(lambda r: r["kind"] == "object")
    equipment = _group(*objects)
    if objects[0]:
        equipment["mean_over_objects"] = {p: _mean_over(objects[0], p) for p in ("seen", "hidden", "all")}
    classes = {c: _group(*pick(lambda r, c=c: r["kind"] == "object" and r["class"] == c))
               for c in sorted({r["class"] for r in objects[0]})}  # fmt: skip
    roles = sorted({r["class"] for r in rows if r["kind"] == "structure"})
    structure = {c: _group(*pick(lambda r, c=c: r["kind"] == "structure" and r["class"] == c)) for c in roles}
    if roles:
        structure["all"] = _group(*pick(lambda r: r["kind"] == "structure"))

    to_truth = raycaster(list(truth_meshes))
    acc_d: dict[str, list] = {"object": [], "structure": []}
    acc_w: dict[str, list] = {"object": [], "structure": []}
    meshes = []
    for k, m in enumerate(twin):
        area = mesh_area(m.vertices, m.faces) if len(m.faces) else 0.0
        if area <= 0:
            continue
        n = int(np.clip(round(area * TWIN_DENSITY), *TWIN_SAMPLES))
        d = distance(sample_surface(m.vertices, m.faces, n, seed=seed + k), to_truth)
        w = np.full(n, area / n)
        kind = m.kind if m.kind in acc_d else "object"
        acc_d[kind].append(d)
        acc_w[kind].append(w)
        meshes.append({"mesh": m.name, "kind": m.kind, "role": m.role, **_accuracy(d, w)})
    accuracy = {k: _accuracy(np.concatenate(acc_d[k]), np.concatenate(acc_w[k])) if acc_d[k] else {}
                for k in acc_d}  # fmt: skip
    every = acc_d["object"] + acc_d["structure"]
    accuracy["all"] = (
        _accuracy(np.concatenate(every), np.concatenate(acc_w["object"] + acc_w["structure"]))
        if every
        else {}
    )
    total = _group(*pick(lambda r: True))
    f_score = {
        "equipment": _f_score(accuracy["object"].get("within", {}), equipment.get("all", {})),
        "structure": _f_score(
            accuracy["structure"].get("within", {}), structure.get("all", {}).get("all", {})
        ),
        "all": _f_score(accuracy["all"].get("within", {}), total.get("all", {})),
    }
    return {
        "thresholds_m": list(THRESHOLDS),
        "equipment": equipment,
        "classes": classes,
        "structure": structure,
        "surfaces": rows,
        "accuracy": {
            "equipment": accuracy["object"],
            "structure": accuracy["structure"],
            "all": accuracy["all"],
            "meshes": meshes,
        },  # fmt: skip
        "f_score": f_score,
    }
