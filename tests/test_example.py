"""The shipped example, end to end on CPU, as `make demo` runs it: generate the scene, run
examples/workshop.yaml, score the twin against the scene's truth. This is the regression suite of
the example: its bounds say how good the twin of a known workshop must be."""

from __future__ import annotations

import io
import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from validators import assert_clicks_name_each_object, assert_valid_glb, check_fbx_in_blender, check_twin

pytestmark = pytest.mark.slow  # the example's whole pipeline runs once for the module

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "workshop.yaml"


def example_scene_args() -> list[str]:
    """The `dtpipe synth scene` arguments of the example, from the Makefile that `make demo` uses."""
    m = re.search(r"^EXAMPLE_SCENE := (.+)$", (REPO / "Makefile").read_text(), re.M)
    assert m, "Makefile lost EXAMPLE_SCENE"
    return shlex.split(m.group(1))


def dtpipe(*args: str, env: dict, cwd: Path | None = None) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, env=env,
                       cwd=cwd, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """`make demo` in a temporary copy: the scene generated, the example run twice on an empty cache,
    then scored. Returns (first summary, second summary, output folder, eval.json)."""
    tmp = tmp_path_factory.mktemp("example")
    env = {"DTPIPE_CACHE": str(tmp / "cache"), "PATH": "/usr/bin:/bin", "HOME": str(tmp)}
    shutil.copy(EXAMPLE, tmp / "workshop.yaml")
    dtpipe("synth", "scene", str(tmp / "scans"), *example_scene_args(), env=env)
    out = tmp / "out"
    summaries = []
    for _ in range(2):
        dtpipe("run", str(tmp / "workshop.yaml"), env=env)
        summaries.append(json.loads((out / "summary.json").read_text()))
    dtpipe("eval", "run", str(out), "--truth", str(tmp / "scans" / "truth.json"), env=env)
    return summaries[0], summaries[1], out, json.loads((out / "eval.json").read_text())


def test_example_runs_end_to_end_and_writes_the_twin(runs):
    import trimesh

    first, _, out, _ = runs
    assert first["status"] == "ok"
    assert [s["status"] for s in first["stages"]] == ["run"] * 9
    assert {o["path"] for o in first["outputs"]} == {
        "twin.usdc", "twin.glb", "twin.fbx", "twin.obj", "twin.mtl", "twin_cloud.ply", "twin_poses.json",
        "run.mcap"}  # fmt: skip
    scene = trimesh.load(io.BytesIO((out / "twin.glb").read_bytes()), file_type="glb")
    assert_valid_glb((out / "twin.glb").read_bytes(), "the example's twin.glb")  # Khronos glTF-Validator
    decimated = next(s for s in first["stages"] if s["tag"] == "decimate")["counts"]["triangles"]
    assert sum(len(g.faces) for g in scene.geometry.values()) == decimated > 10_000
    # glTF is Y-up: the floor (world z = 0) is at y = 0 and the room extends upwards in y.
    verts = scene.to_mesh().vertices  # node transforms applied
    assert np.percentile(verts[:, 1], 1) > -0.1 and verts[:, 1].max() > 1.0
    assert (out / "config.resolved.yaml").read_text().startswith("# Resolved by dtpipe")


def test_example_every_file_passes_its_independent_reader(runs):
    """glTF-Validator on the GLB and the record's GLBs, UsdValidation, ufbx and Blender on the FBX,
    meshio on the OBJ: same objects and counts, unit normals, no degenerate faces."""
    _, _, out, _ = runs
    checked = check_twin(out)
    assert {"glb", "usdc", "fbx", "obj"} <= set(checked) and checked["record glb"] >= 20, checked
    seen = assert_clicks_name_each_object((out / "twin.glb").read_bytes())  # three.js, as a web viewer
    assert len(seen["clicks"]) >= 7


@pytest.mark.slow
def test_example_twin_fbx_opens_in_blender(runs):
    _, _, out, _ = runs
    assert check_fbx_in_blender(out) >= 7  # five machines, a floor, walls


def test_example_rerun_runs_nothing_and_keeps_the_outputs(runs):
    first, second, out, _ = runs
    assert [s["status"] for s in second["stages"]] == ["cached"] * 9
    assert [s["key"] for s in second["stages"]] == [s["key"] for s in first["stages"]]
    assert {o["path"]: o["sha256"] for o in second["outputs"] if "sha256" in o} == {
        o["path"]: o["sha256"] for o in first["outputs"] if "sha256" in o
    }


def test_example_record_has_every_stage_on_foxglove_topics(runs):
    from dtpipe.record import read_info

    _, _, out, _ = runs
    info = read_info(out / "run.mcap")
    schemas = {t.topic: t.schema for t in info.topics}
    assert schemas["/dtpipe/register/cloud"] == "foxglove.PointCloud"
    assert schemas["/dtpipe/mesh/mesh"] == "foxglove.SceneUpdate"
    assert schemas["/dtpipe/register/tf"] == "foxglove.FrameTransform"
    assert schemas["/dtpipe/log"] == "foxglove.Log"
    assert all(s.startswith("foxglove.") for s in schemas.values())
    tags = [
        "ingest",
        "register",
        "downsample",
        "denoise",
        "segment",
        "complete",
        "mesh",
        "decimate",
        "export",
    ]
    assert sorted(tag for tag, _ in info.stages) == sorted(tags)
    assert schemas["/dtpipe/segment/boxes"] == "foxglove.SceneUpdate"
    assert all(m["status"] == "cached" for _, m in info.stages)


def test_example_twin_is_within_its_bounds_of_the_truth(runs):
    """Bounds on the example's eval.json, each with the margin it leaves (figures from the run of
    2026-12-15 on a 2-core CPU in the comments):

    - registration 0.2 degrees / 2 cm (the issue's bar; measured 0.013 degrees / 0.8 mm);
    - 90 % of injected outliers removed (measured 96.7 %) and 98 % of surface points kept (99.8 %);
    - every placed object found, each segment at least 85 % one object's (measured 0.93-0.99);
    - mesh accuracy: 95th-percentile distance from each object's mesh to its true mesh under 8 cm
      (measured 0.6-4.9 cm on 2026-12-18, the mirrored cabinet_00 worst; 0.6-4.7 cm without
      completion: predicted points are less exact than scanned ones). Poisson meshing at depth 8
      of a cloud with 2-5 mm range noise rounds edges and fills the narrow gaps between pipes; a
      change that misplaces or bloats a mesh fails (a plane across the pipe rack's pipes put it
      at 51 cm).
    - the objects the self-check completes within 2 cm of their truth on average (cabinet_00:
      1.25 cm), the others missing their occluded sides (truth -> mesh farther than mesh -> truth).
    """
    *_, ev = runs
    reg = ev["registration"]
    assert reg["registered"] == 4
    assert reg["max_rotation_deg"] < 0.2 and reg["max_translation_m"] < 0.02
    den = ev["denoise"]
    assert den["outliers"]["before"] > 500 and den["outliers_removed"] >= 0.9
    assert den["surface_kept"] >= 0.98
    seg = ev["segmentation"]
    assert seg["placed"] == 5 and seg["found"] == 5, seg["objects"]
    assert min(o["purity"] for o in seg["objects"]) >= 0.85
    meshes = ev["meshes"]["objects"]
    assert len(meshes) == 5
    assert ev["meshes"]["max_p95_mesh_to_truth"] < 0.08, meshes
    # occluded sides stay missing where the self-check leaves an object as scanned: completeness is
    # worse than accuracy there; the objects it completes come within 2 cm of their truth on average
    completions = _completions(runs[-2].parent)
    for m in meshes:
        method, added = completions[m["segment"]]
        if method == "none" or added < 0.1:  # as scanned, or nearly: a reflection that lands on the scan
            assert m["mean_truth_to_mesh"] > m["mean_mesh_to_truth"], m
        else:
            assert m["mean_truth_to_mesh"] < 0.02, m
    assert {method for method, _ in completions.values()} - {"none"}


def test_completion_covers_more_hidden_surface_and_never_less(runs, tmp_path):
    """The same run without `complete` (its upstream stages come from the cache), both scored by
    coverage. Measured on 2026-12-18 (2-core CPU): the self-check mirrors cabinet_00 and closes
    its top (its hidden surface within 5 cm 30.7 -> 100 %, seen 92.6 -> 99.7 %) and leaves the
    other four as scanned, table_00 but for its top's underside (hidden 23 -> 75 %), the others
    with the very meshes they have without completion; hidden surface over the objects 31.5 ->
    55.6 %; floor and walls 100 % both ways; the twin's equipment p95 3.2 -> 4.2 cm."""
    import yaml

    *_, out, ev = runs
    root = out.parent
    env = {"DTPIPE_CACHE": str(root / "cache"), "PATH": "/usr/bin:/bin", "HOME": str(root)}
    plain = root / "without-complete.yaml"
    doc = yaml.safe_load((root / "workshop.yaml").read_text())
    doc["output"] = "without-complete"
    doc["stages"] = [s for s in doc["stages"] if s["type"] != "complete"]  # mesh then reads segment
    plain.write_text(yaml.safe_dump(doc, sort_keys=False))
    dtpipe("run", str(plain), env=env)
    dtpipe(
        "eval", "run", str(root / "without-complete"), "--truth", str(root / "scans" / "truth.json"), env=env
    )
    before = json.loads((root / "without-complete" / "eval.json").read_text())["coverage"]
    after = ev["coverage"]
    rows = {r["surface"]: r for r in before["surfaces"]}
    for r in after["surfaces"]:
        if r["kind"] == "object":  # completion never takes away: an abstaining object is unchanged
            assert r["hidden"]["5cm"] >= rows[r["surface"]]["hidden"]["5cm"] - 0.005, r["surface"]
            assert r["seen"]["5cm"] >= rows[r["surface"]]["seen"]["5cm"] - 0.02, r["surface"]
    gain = (
        after["equipment"]["mean_over_objects"]["hidden"]["5cm"]
        - before["equipment"]["mean_over_objects"]["hidden"]["5cm"]
    )
    assert gain > 0.01  # at least one object completed, and it shows
    assert after["structure"]["all"]["all"]["5cm"] >= 0.98  # floor and walls to their full extent
    assert after["accuracy"]["equipment"]["p95_m"] < 0.05  # measured 4.2 cm
    methods = {method for method, _ in _completions(root).values()}
    assert methods <= {"none", "fmpnet", "box", "cylinder", "mirror"} and methods - {"none"}


def _completions(root: Path) -> dict[str, tuple[str, float]]:
    """Each object's segment -> the candidate the complete stage chose for it, and the points
    that candidate added per observed point (what the finishing priors add, a pipe rack's pipes,
    closes a part, not the object)."""
    import sys

    from dtpipe.evaluate import _Run
    from dtpipe.registry import get

    parts = sys.modules[get("complete").run.__module__].FINISH_ALL  # not a mirror's levels: they complete it
    run = _Run(root / "out", root / "cache")
    items = run.load(run.stage("complete")).items
    info = {it.name: it.meta["completion"] for it in items if "completion" in it.meta}
    return {name: (c["method"], (c["added"] - sum(c["finishes"].get(k, 0) for k in parts)) / c["observed"])
            for name, c in info.items()}  # fmt: skip
