"""The shipped pipelines, end to end on a small generated workshop (the way a user runs them)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from validators import (
    assert_clicks_name_each_object,
    assert_valid_glb,
    check_fbx_in_blender,
    check_twin,
    gltf_json,
    record_glbs,
)

REPO = Path(__file__).resolve().parents[1]


def dtpipe(root: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "DTPIPE_CACHE": str(root / "cache")}
    r = subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, env=env,
                       cwd=root, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """Three E57 stations (with their poses) of a 9 x 6 m workshop with four machines, made by
    `dtpipe synth scene`; returns (folder, truth.json content, station poses (3, 4, 4))."""
    root = tmp_path_factory.mktemp("site")
    dtpipe(root, "synth", "scene", "scans", "--seed", "3", "--stations", "3", "--objects", "4", "--kinds",
           "cabinet,machine_tool,tank,shelving", "--room", "9x6", "--resolution", "0.3", "--format", "e57")  # fmt: skip
    truth = json.loads((root / "scans" / "truth.json").read_text())
    return root, truth, np.array([s["pose"] for s in truth["stations"]])


def run_pipeline(name: str, root: Path, out: Path, *extra: str) -> dict:
    """`dtpipe run pipelines/<name>.yaml` on the site's scans; returns its summary.json."""
    dtpipe(root, "run", str(REPO / "pipelines" / f"{name}.yaml"), "--input", "scans/*.e57", "--output", str(out),
           *extra)  # fmt: skip
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_workshop_pipeline_segments_meshes_and_exports_valid_usd_and_glb(site):
    import trimesh

    from dtpipe.io.usd import opened, summary, validate
    from dtpipe.record import read_info

    root, truth, _ = site
    out = root / "workshop"
    s = run_pipeline("workshop", root, out, "--set", "export.formats=[usdc,usda,glb,fbx,obj,ply]")
    assert [x["status"] for x in s["stages"]] == ["run"] * 9
    seg = next(x for x in s["stages"] if x["tag"] == "segment")
    done = next(x for x in s["stages"] if x["tag"] == "complete")
    mesh = next(x for x in s["stages"] if x["tag"] == "decimate")
    assert (
        done["counts"]["items"] == seg["counts"]["items"]
        and done["counts"]["points"] > seg["counts"]["points"]
    )
    assert seg["counts"]["items"] == mesh["counts"]["items"] >= len(truth["objects"]) + 2
    # USD: valid, a component per object under /World/Workshop and per plane under /World/Structure
    with opened((out / "twin.usdc").read_bytes(), "usdc") as stage:
        assert [e for e in validate(stage) if e[0] == "Error"] == []
        info = summary(stage)
    meshes = {p: m for p, m in info["prims"].items() if m["type"] == "Mesh"}
    assert sum(m["faces"] for m in meshes.values()) == mesh["counts"]["triangles"]
    objects = [p for p in meshes if p.startswith("/World/Workshop/")]
    planes = [p for p in meshes if p.startswith("/World/Structure/")]
    assert len(objects) >= len(truth["objects"]) and len(objects) + len(planes) == seg["counts"]["items"]
    assert all(info["prims"][p.rsplit("/", 1)[0]]["kind"] == "component" for p in objects + planes)
    faces = mesh["counts"]["triangles"]
    glb = trimesh.load(io.BytesIO((out / "twin.glb").read_bytes()), file_type="glb")
    assert sum(len(g.faces) for g in glb.geometry.values()) == faces
    # the Khronos glTF-Validator: 0 errors, 0 warnings on the twin and on every GLB in the record
    assert_valid_glb((out / "twin.glb").read_bytes(), "twin.glb")
    embedded = record_glbs(out / "run.mcap")
    assert len(embedded) >= 2 * seg["counts"]["items"]  # mesh's and decimate's models
    for what, data in embedded:
        assert_valid_glb(data, what)
    # each object its node, named, with its material and what it is in the node's extras
    doc = gltf_json((out / "twin.glb").read_bytes())
    names = [n["name"] for n in doc["nodes"]]
    assert len(names) == seg["counts"]["items"] and len(set(names)) == len(names)
    assert {n["extras"]["kind"] for n in doc["nodes"]} == {"object", "structure"}
    colours = {tuple(doc["materials"][p["material"]]["pbrMetallicRoughness"]["baseColorFactor"])
               for m in doc["meshes"] for p in m["primitives"]}  # fmt: skip
    assert len(colours) >= len(truth["objects"]) + 1  # a hue per object, one per structure role
    # every file by its own independent reader: the same objects, unit normals, no degenerate faces
    checked = check_twin(out)
    assert checked["ply"] == seg["counts"]["items"] and {"usdc", "usda", "fbx", "obj"} <= set(checked)
    # the record shows the segmented objects as boxes and every cloud on Foxglove schemas
    topics = {t.topic: t.schema for t in read_info(out / "run.mcap").topics}
    assert topics["/dtpipe/segment/boxes"] == "foxglove.SceneUpdate"
    assert all(v.startswith("foxglove.") for v in topics.values())


@pytest.mark.slow
def test_workshop_pipeline_on_a_generated_scene_is_within_its_bounds_of_the_truth(site):
    """The regression suite of pipelines/workshop.yaml: `dtpipe eval run` on its twin of the site.

    Bounds: registration 0.2 degrees and 2 cm; 90 % of injected outliers removed and 93 % of the
    machines' points kept; every placed machine found; each machine's mesh within 8 cm of the true
    mesh at the 95th percentile (the example's bound, justified in tests/test_example.py). Measured
    on 2026-12-15: 0.004 degrees, 0.2 mm, 98.3 %, 95.3 %, 4 of 4, 0.4-0.8 cm (as without
    `complete`, which adds little here: the mean distance from the true surface to the meshes
    falls from 17.9 to 17.3 cm).

    The site is scanned at 0.3 degrees: this pipeline's denoise (6 neighbours within 5 cm, after
    keeping half the points) is set for TLS densities; at 0.6 degrees it keeps only half of the
    machines' points and loses one machine, which is what `dtpipe eval run` is for.
    """
    root, truth, _ = site
    out = root / "workshop"
    if not (out / "summary.json").exists():  # when this test runs alone
        run_pipeline("workshop", root, out)
    dtpipe(root, "eval", "run", str(out), "--truth", "scans/truth.json")
    ev = json.loads((out / "eval.json").read_text())
    assert ev["registration"]["max_rotation_deg"] < 0.2 and ev["registration"]["max_translation_m"] < 0.02
    assert ev["denoise"]["outliers_removed"] >= 0.9 and ev["denoise"]["equipment_kept"] >= 0.93
    assert ev["segmentation"]["found"] == ev["segmentation"]["placed"] == 4, ev["segmentation"]
    assert ev["meshes"]["max_p95_mesh_to_truth"] < 0.08, ev["meshes"]


def test_register_only_pipeline_writes_the_cloud_and_the_station_poses(site):
    root, _, poses = site
    out = root / "registered"
    run_pipeline("register-only", root, out)
    assert (out / "registered_cloud.ply").stat().st_size > 0
    doc = json.loads((out / "registered_poses.json").read_text())
    for i, truth in enumerate(poses):
        got = np.array(doc["scans"][f"station_{i + 1}"]["pose"])
        assert np.linalg.norm(got[:3, 3] - truth[:3, 3]) < 0.02


@pytest.mark.slow
def test_scan_to_mesh_pipeline_makes_one_scene_mesh(site):
    root, _, _ = site
    out = root / "scene"
    s = run_pipeline("scan-to-mesh", root, out, "--set", "mesh.depth=8")
    assert next(x for x in s["stages"] if x["tag"] == "decimate")["counts"]["triangles"] > 5000
    assert {"twin.glb", "twin.obj", "twin.ply", "twin_cloud.ply"} <= {o["path"] for o in s["outputs"]}


def test_the_record_holds_registrations_report(site):
    from mcap.reader import make_reader

    root, _, _ = site
    out = root / "registered"
    if not (out / "run.mcap").exists():  # when this test runs alone
        run_pipeline("register-only", root, out)
    with open(out / "run.mcap", "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    report = json.loads(meta["stage/register"]["meta"])["registration"]
    assert sorted(report["poses"]) == ["station_1", "station_2", "station_3"] and report["method"] == "icp"


@pytest.mark.slow
def test_workshop_pipeline_on_cad_equipment_from_six_unposed_stations(tmp_path, shared_data):
    """The slow regression: five CAD meshes of shared/data (robots, conveyors, a cabinet, chosen by
    the seed) and two procedural machines, six LAS stations without poses, so registration must
    find every station from the points alone. Same bounds as the default suite's. Measured on
    2026-12-13: 0.006 degrees and 0.5 mm, 99.1 % of outliers removed, 7 of 7 found, p95 0.2-2.4 cm;
    about 60 s on 2 cores."""
    dtpipe(tmp_path, "synth", "scene", "scans", "--seed", "11", "--stations", "6", "--objects", "2", "--meshes",
           str(shared_data / "meshes"), "--pick", "5", "--resolution", "0.3", "--format", "las")  # fmt: skip
    truth = json.loads((tmp_path / "scans" / "truth.json").read_text())
    assert sum(o["source"] == "mesh" for o in truth["objects"]) == 5
    dtpipe(
        tmp_path,
        "run",
        str(REPO / "pipelines" / "workshop.yaml"),
        "--input",
        "scans/*.las",
        "--output",
        "out",
    )
    dtpipe(tmp_path, "eval", "run", "out", "--truth", "scans/truth.json")
    ev = json.loads((tmp_path / "out" / "eval.json").read_text())
    reg = ev["registration"]
    assert reg["registered"] == 6 and reg["max_rotation_deg"] < 0.2 and reg["max_translation_m"] < 0.02
    assert ev["denoise"]["outliers_removed"] >= 0.9 and ev["denoise"]["equipment_kept"] >= 0.93
    assert ev["segmentation"]["found"] == ev["segmentation"]["placed"] == 7, ev["segmentation"]
    assert ev["meshes"]["max_p95_mesh_to_truth"] < 0.08, ev["meshes"]
    assert {"glb", "usdc"} <= set(check_twin(tmp_path / "out"))


def _cad_meshes(folder: Path) -> None:
    """Three equipment models as a CAD export would give them (STL, OBJ, PLY; one mesh of several
    parts each, in millimetre-free metres), classes from the file names."""
    import trimesh
    from trimesh.creation import box, cylinder

    def at(m, x, y, z):
        m.apply_translation((x, y, z))
        return m

    folder.mkdir()
    pump = trimesh.util.concatenate([at(box((0.9, 0.5, 0.2)), 0, 0, 0.1),
                                     at(cylinder(0.2, 0.6, sections=32), 0, 0, 0.5),
                                     at(cylinder(0.08, 0.5, sections=16), 0.45, 0, 0.5)])  # fmt: skip
    cabinet = trimesh.util.concatenate(
        [at(box((1.2, 0.6, 1.9)), 0, 0, 0.95), at(box((0.4, 0.05, 0.3)), 0.2, 0.32, 1.4)]
    )
    press = trimesh.util.concatenate([at(box((1.0, 1.0, 0.4)), 0, 0, 0.2), at(box((0.3, 0.3, 1.2)), -0.3, 0, 1.0),
                                      at(box((0.8, 0.5, 0.3)), 0.05, 0, 1.45)])  # fmt: skip
    pump.export(folder / "pump.stl")
    cabinet.export(folder / "cabinet.obj")
    press.export(folder / "press.ply")


@pytest.mark.slow
def test_workshop_of_cad_models_writes_every_format_every_reader_accepts(tmp_path):
    """`dtpipe synth scene --meshes` with CAD-like models (made here, so it runs everywhere) and two
    procedural machines, through the workshop pipeline to every format, scan colours on: each file
    passes its independent reader (glTF-Validator, UsdValidation, ufbx, Blender, meshio, plyfile)."""
    _cad_meshes(tmp_path / "cad")
    dtpipe(tmp_path, "synth", "scene", "scans", "--seed", "5", "--stations", "3", "--objects", "2", "--meshes",
           str(tmp_path / "cad"), "--pick", "3", "--room", "9x7", "--resolution", "0.3", "--format", "e57")  # fmt: skip
    truth = json.loads((tmp_path / "scans" / "truth.json").read_text())
    assert sum(o["source"] == "mesh" for o in truth["objects"]) == 3
    dtpipe(tmp_path, "run", str(REPO / "pipelines" / "workshop.yaml"), "--input", "scans/*.e57", "--output", "out",
           "--set", "export.formats=[usdc,usda,usdz,glb,fbx,obj,ply]", "--set", "export.colors=scan")  # fmt: skip
    out = tmp_path / "out"
    checked = check_twin(out)
    assert {"glb", "usdc", "usda", "usdz", "fbx", "obj", "ply"} <= set(checked), checked
    doc = gltf_json((out / "twin.glb").read_bytes())
    assert all("COLOR_0" in m["primitives"][0]["attributes"] for m in doc["meshes"])  # E57 intensity, as grey
    assert check_fbx_in_blender(out) == len(doc["meshes"])
    assert len(assert_clicks_name_each_object((out / "twin.glb").read_bytes())["clicks"]) == len(
        doc["meshes"]
    )
