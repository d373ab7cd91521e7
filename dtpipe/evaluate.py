"""Score a finished pipeline run against the ground truth of a synthetic scene (`dtpipe eval run`).

Inputs: the run's output folder (its `summary.json` names every stage's cache key) and the scene's
`truth.json` (`dtpipe.synth.dataset`). The artefacts are read back from the cache, so the run must
still be cached. What is measured, each where the run has the stage:

- registration (stage `register`): per station, the rotation (degrees) and translation (metres)
  error of its estimated pose. The run's world frame is arbitrary, so poses are compared after
  anchoring: the estimate is mapped to the truth by the transform that makes the first station's
  pose exact (`anchor`), and every other station is scored in that frame;
- denoise (stage `denoise`): of the injected outliers that reached it, the fraction removed; of
  the true surface points, the fraction kept, overall and for equipment and for floor and walls
  apart; the fraction of mixed pixels removed;
- segmentation (stage `segment`): each placed object is found when one segmented object holds at
  least half of its points and at least half of that segment's points are the object's;
- meshes (the `Mesh` collection that `export` writes): for each found object, distances between
  its mesh and the true mesh (`MESH_SAMPLES` seeded samples each way): `p95_mesh_to_truth` and
  `mean_mesh_to_truth` from the mesh's surface, sampled uniformly by area, to the true triangles
  (accuracy: is what was built where the object is), and `mean_truth_to_mesh` from the true
  object's outer surface (`synth.objects.complete_cloud`: what some viewpoint outside it could
  see, so hidden interior faces and the face it stands on do not count) to the mesh
  (completeness: occluded sides raise it until completion fills them); `chamfer_l1` is the mean
  of the two means. Metres;
- coverage (every mesh of that collection, equipment and structure): the true surface split
  into what some station saw and what none did (`synth.visibility`), and the share of each
  within 2 and 5 cm of the twin, with the twin's accuracy and F-score (`dtpipe.coverage`).

Point labels come from the scene's per-point label files: the registered cloud is the scans
concatenated in order, and every later cloud's points are exact copies of some of its points, so
each is labelled by its nearest registered point (a match farther than `MATCH_TOL` is an error).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dtpipe.coverage import TwinMesh, sample_surface, score
from dtpipe.errors import BadInput

EVAL_FORMAT = 1
MESH_SAMPLES = 20_000
MATCH_TOL = 1e-4  # m
FOUND_SHARE = 0.5


def _rotation_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r[:3, :3]) - 1) / 2, -1.0, 1.0))))


def _translate(t) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = t
    return out


def _apply(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("ij,kj->ik", np.asarray(v, np.float64), T[:3, :3]) + T[:3, 3]


def distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) unsigned distance from each point to the nearest triangle, metres."""
    from dtpipe.synth.visibility import distance, raycaster

    return distance(points, raycaster([(vertices, faces)]))


class _Run:
    """A finished run's stages and cached artefacts."""

    def __init__(self, output: Path, cache_root: Path | None) -> None:
        from dtpipe.cache import Cache

        path = output / "summary.json"
        if not path.is_file():
            raise BadInput(str(path), "no summary.json", fix="pass the output folder of a `dtpipe run`")
        self.summary = json.loads(path.read_text())
        if self.summary.get("status") != "ok":
            raise BadInput(str(path), f"the run did not finish (status {self.summary.get('status')!r})",
                           fix="score a run that finished")  # fmt: skip
        self.cache = Cache(cache_root or self.summary["cache"])
        self.stages = self.summary["stages"]
        self.by_key = {s["key"]: s for s in self.stages}
        self.path = path

    def stage(self, stage_type: str) -> dict | None:
        return next((s for s in self.stages if s["type"] == stage_type), None)

    def load(self, stage: dict):
        entry = self.cache.lookup(stage["type"], stage["key"])
        if entry is None:
            raise BadInput(str(self.path), f"stage {stage['tag']!r} is no longer in the cache at {self.cache.root}",
                           fix="rerun the pipeline (it reuses what is cached), then evaluate")  # fmt: skip
        return self.cache.load(entry)

    def inputs(self, stage: dict) -> list[dict]:
        comp = self.cache.components(stage["type"], stage["key"]) or {}
        return [self.by_key[k] for k in comp.get("inputs", []) if k in self.by_key]


def _station_poses(truth: dict) -> dict[str, np.ndarray]:
    return {s["name"]: np.asarray(s["pose"], np.float64) for s in truth["stations"]}


def _registration(cloud, truth: dict, source: str) -> tuple[dict, np.ndarray]:
    """Per-station pose errors and M: truth world -> the run's frame (anchored on the first station)."""
    true = _station_poses(truth)
    est = {
        n: _translate(cloud.origin) @ cloud.pose @ s
        for n, s in zip(cloud.sensor_names, cloud.sensors, strict=True)
    }
    common = [n for n in true if n in est]
    if not common:
        raise BadInput(source, f"no station of the truth ({sorted(true)}) is in the run ({sorted(est)})",
                       fix="evaluate the run of this scene's scans")  # fmt: skip
    ref = common[0]
    anchor = true[ref] @ np.linalg.inv(est[ref])  # run world -> truth world
    rows = []
    for n in true:
        if n not in est:
            rows.append({"station": n, "registered": False})
            continue
        err = np.linalg.inv(true[n]) @ anchor @ est[n]
        rows.append({"station": n, "registered": True, "rotation_deg": _rotation_deg(err),
                     "translation_m": float(np.linalg.norm(err[:3, 3]))})  # fmt: skip
    done = [r for r in rows if r["registered"]]
    report = {
        "anchor": ref,
        "stations": rows,
        "registered": len(done),
        "max_rotation_deg": max(r["rotation_deg"] for r in done),
        "max_translation_m": max(r["translation_m"] for r in done),
    }
    to_run = np.linalg.inv(_translate(cloud.origin) @ cloud.pose) @ np.linalg.inv(anchor)
    return report, to_run


class _Labeller:
    """Labels any cloud of the run by its nearest point in the registered cloud."""

    def __init__(self, cloud, truth: dict, root: Path) -> None:
        per_station = {s["name"]: np.load(root / s["labels"]) for s in truth["stations"]}
        names = list(cloud.sensor_names)
        index = (
            np.asarray(cloud.sensor_index) if cloud.sensor_index is not None else np.zeros(len(cloud), int)
        )
        labels = np.full(len(cloud), -9, np.int32)
        files = {s["name"]: root / s["file"] for s in truth["stations"] if s.get("file")}
        for j, name in enumerate(names):
            rows = np.flatnonzero(index == j)
            lab = per_station.get(name)
            if lab is not None and len(lab) > len(rows) and name in files:  # thinned by ingest.voxel
                in_file = _apply(np.linalg.inv(cloud.sensors[j]), cloud.points[rows])
                lab = lab[_kept(files[name], in_file, name)]
            if lab is None or len(lab) != len(rows):
                raise BadInput(str(root / "truth.json"),
                               f"scan {name!r} has {len(rows)} points in the run but {None if lab is None else len(lab)} in the truth",
                               fix="evaluate the run of this scene's own scans, unfiltered before registration")  # fmt: skip
            labels[rows] = lab
        import open3d as o3d

        self.labels = labels
        self._o3d = o3d
        self._nns = o3d.core.nns.NearestNeighborSearch(
            o3d.core.Tensor(_apply(cloud.pose, cloud.points).astype(np.float32))
        )
        self._nns.knn_index()

    def __call__(self, cloud) -> np.ndarray:
        if len(cloud) == 0:
            return np.zeros(0, np.int32)
        q = self._o3d.core.Tensor(_apply(cloud.pose, cloud.points).astype(np.float32))
        idx, d2 = self._nns.knn_search(q, 1)
        idx, d = idx.numpy()[:, 0].astype(np.int64), np.sqrt(d2.numpy()[:, 0].astype(np.float64))
        if d.max() > MATCH_TOL:
            raise BadInput(cloud.name, f"{int((d > MATCH_TOL).sum())} points are not points of the registered cloud "
                           f"(up to {d.max():.3g} m away)", fix="a stage between register and here moved points; "
                           "evaluate a pipeline whose cleaning stages only drop points")  # fmt: skip
        return self.labels[idx]


def _kept(path: Path, points: np.ndarray, name: str) -> np.ndarray:
    """Which points of the scan file `path` a thinned scan kept: (n,) their indices, the nearest
    file point to each of `points` (n, 3), the run's points of that scan in the file's frame, metres."""
    import open3d as o3d

    from dtpipe.io import read_scans

    (scan,) = [s for s in read_scans(path) if s.name == name] or read_scans(path)[:1]
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.nan_to_num(scan.points, nan=1e9)))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(np.asarray(points, np.float64)), 1)
    idx, d = idx.numpy()[:, 0].astype(np.int64), np.sqrt(d2.numpy()[:, 0])
    if len(d) and d.max() > MATCH_TOL:
        raise BadInput(str(path), f"{int((d > MATCH_TOL).sum())} of the run's points of scan {name!r} are not "
                       f"points of this file (up to {d.max():.3g} m away)",
                       fix="evaluate the run of this scene's own scans")  # fmt: skip
    return idx


def _denoise(before: np.ndarray, after: np.ndarray) -> dict:
    def count(lab, which):
        return int(which(lab).sum())

    out: dict[str, Any] = {}
    groups = {
        "outliers": lambda x: x == -2,
        "surface": lambda x: (x >= 0) | (x == -1),
        "equipment": lambda x: x >= 0,
        "structure": lambda x: x == -1,
        "mixed": lambda x: x == -3,
    }
    for name, which in groups.items():
        out[name] = {"before": count(before, which), "after": count(after, which)}

    def share(name: str, kept: bool) -> float | None:
        b, a = out[name]["before"], out[name]["after"]
        return None if not b else (a / b if kept else 1 - a / b)

    out["outliers_removed"] = share("outliers", False)
    out["surface_kept"] = share("surface", True)
    out["equipment_kept"] = share("equipment", True)
    out["structure_kept"] = share("structure", True)
    out["mixed_removed"] = share("mixed", False)
    return out


def _segmentation(items: list, item_labels: list[np.ndarray], input_labels: np.ndarray, truth: dict) -> dict:
    rows = []
    objects = [i for i, c in enumerate(items) if c.meta.get("kind", "object") == "object"]
    for k, obj in enumerate(truth["objects"]):
        total = int((input_labels == k).sum())
        best, share, purity = None, 0.0, 0.0
        for i in objects:
            hits = int((item_labels[i] == k).sum())
            if total and hits / total > share:
                best, share, purity = items[i].name, hits / total, hits / max(len(item_labels[i]), 1)
        found = best is not None and share >= FOUND_SHARE and purity >= FOUND_SHARE
        predicted = next((items[i].meta.get("class") for i in objects if items[i].name == best), None) if found else None
        rows.append({"object": obj["id"], "class": obj["class"], "points": total, "found": found,
                     "segment": best if found else None, "recall": share, "purity": purity,
                     "predicted_class": predicted})  # fmt: skip
    classed = [r for r in rows if r["predicted_class"] is not None]
    return {
        "placed": len(truth["objects"]),
        "found": sum(r["found"] for r in rows),
        "segments": len(objects),
        "classified": len(classed),  # found objects the segment stage gave a class
        "class_correct": sum(r["predicted_class"] == r["class"] for r in classed),
        "objects": rows,
    }


def _meshes(meshes: dict, segmentation: dict, true_meshes: list, to_run: np.ndarray) -> dict:
    """true_meshes : each placed object's (vertices (v, 3), faces (f, 3)), in the truth's order."""
    from dtpipe.synth.objects import complete_cloud
    from dtpipe.synth.shapes import Part

    rows = []
    for k, r in enumerate(segmentation["objects"]):
        mesh = meshes.get(r["segment"]) if r["found"] else None
        if mesh is None or len(mesh.faces) == 0:
            continue
        t_vertices, tf = true_meshes[k]
        tv = _apply(to_run, t_vertices)
        mv, mf = _apply(mesh.pose, mesh.vertices), np.asarray(mesh.faces)
        acc = distance_to_mesh(sample_surface(mv, mf, MESH_SAMPLES, seed=k), tv, tf)
        outer = complete_cloud(Part(r["class"], t_vertices, tf), MESH_SAMPLES,
                               np.random.default_rng(k), name=r["object"])  # fmt: skip
        comp = distance_to_mesh(_apply(to_run, outer), mv, mf)
        rows.append({"object": r["object"], "segment": r["segment"], "triangles": int(len(mf)),
                     "p95_mesh_to_truth": float(np.percentile(acc, 95)), "mean_mesh_to_truth": float(acc.mean()),
                     "mean_truth_to_mesh": float(comp.mean()), "chamfer_l1": float((acc.mean() + comp.mean()) / 2)})  # fmt: skip
    out: dict[str, Any] = {"objects": rows}
    if rows:
        out["max_p95_mesh_to_truth"] = max(r["p95_mesh_to_truth"] for r in rows)
        out["mean_chamfer_l1"] = float(np.mean([r["chamfer_l1"] for r in rows]))
    return out


def evaluate(
    output: str | Path, truth_path: str | Path, cache: str | Path | None = None, surfaces: tuple | None = None
) -> dict:
    """Score the run in `output` against `truth_path`; returns what `dtpipe eval run` writes to eval.json.

    surfaces : `synth.visibility.true_surfaces` of this truth, when the caller scores several runs
    of one scene (they are computed here otherwise, once the run has exported meshes)."""
    from dtpipe.artifacts import Collection, Mesh
    from dtpipe.synth.dataset import read_truth

    output, truth_path = Path(output), Path(truth_path)
    truth = read_truth(truth_path)
    root = truth_path.parent
    run = _Run(output, Path(cache) if cache else None)
    result: dict[str, Any] = {
        "format": EVAL_FORMAT,
        "run": run.summary.get("run_id"),
        "pipeline": run.summary.get("pipeline"),
        "truth": str(truth_path),
        "units": "m, degrees",
    }
    reg = run.stage("register")
    if reg is None:
        result["skipped"] = ["register: the run has no register stage, so no point can be labelled"]
        return result
    registered = run.load(reg)
    result["registration"], to_run = _registration(registered, truth, str(truth_path))
    label = _Labeller(registered, truth, root)

    den = run.stage("denoise")
    if den is not None:
        before = run.load(run.inputs(den)[0])
        result["denoise"] = _denoise(label(before), label(run.load(den)))

    seg = run.stage("segment")
    if seg is not None:
        items = run.load(seg)
        source = run.load(run.inputs(seg)[0])
        result["segmentation"] = _segmentation(list(items.items), [label(c) for c in items.items],
                                               label(source), truth)  # fmt: skip

    exp = run.stage("export")
    if exp is not None and "segmentation" in result:
        for s in run.inputs(exp):
            art = run.load(s)
            if isinstance(art, Collection) and art.item_kind == Mesh.kind:
                from dtpipe.synth.visibility import true_surfaces

                samples, true_meshes = surfaces if surfaces is not None else true_surfaces(truth, root)
                meshes = {m.name: m for m in art.items}
                result["meshes"] = _meshes(meshes, result["segmentation"], true_meshes, to_run)
                result["meshes"]["stage"] = s["tag"]
                result["coverage"] = _coverage(list(art.items), samples, true_meshes, to_run)
                result["coverage"]["stage"] = s["tag"]
                break
        else:
            result.setdefault("skipped", []).append("meshes: export writes no collection of meshes")
    return result


def _coverage(meshes: list, samples: list, true_meshes: list, to_run: np.ndarray) -> dict:
    """`coverage.score` of the run's meshes against the truth's surfaces split seen / hidden."""
    to_truth = np.linalg.inv(to_run)
    twin = [TwinMesh(m.name, m.meta.get("kind", "object"), m.meta.get("role"),
                     _apply(to_truth, _apply(m.pose, m.vertices)), np.asarray(m.faces))
            for m in meshes]  # fmt: skip
    return score(samples, twin, true_meshes)
