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

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """Three stations of a 9 x 6 m workshop with four machines, as PCD files with their poses."""
    from dtpipe.io import RawScan, write_scan
    from dtpipe.synth.scanner import TLS, scan
    from dtpipe.synth.scene import make_workshop, stations_for

    root = tmp_path_factory.mktemp("site")
    (root / "scans").mkdir()
    scene = make_workshop(
        3, n_objects=4, size=(9.0, 6.0), kinds=["cabinet", "machine_tool", "tank", "shelving"]
    )
    poses = stations_for(scene, 3, 3)
    for i, pose in enumerate(poses):
        s = scan(scene, pose, tls=TLS(h_res_deg=0.6, v_res_deg=0.6), seed=i)
        write_scan(root / "scans" / f"st{i}.pcd", RawScan(s.points, s.intensity, None, pose, f"st{i}", None))
    return root, scene, poses


def run_pipeline(name: str, root: Path, out: Path, *extra: str) -> dict:
    """`dtpipe run pipelines/<name>.yaml` on the site's scans; returns its summary.json."""
    env = {**os.environ, "DTPIPE_CACHE": str(root / "cache")}
    args = [
        "run",
        str(REPO / "pipelines" / f"{name}.yaml"),
        "--input",
        "scans/*.pcd",
        "--output",
        str(out),
        *extra,
    ]
    r = subprocess.run(
        [sys.executable, "-m", "dtpipe", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())


def test_workshop_pipeline_segments_meshes_and_exports_valid_usd_and_glb(site):
    import trimesh

    from dtpipe.io.usd import opened, summary, validate
    from dtpipe.record import read_info

    root, scene, _ = site
    out = root / "workshop"
    s = run_pipeline("workshop", root, out)
    assert [x["status"] for x in s["stages"]] == ["run"] * 8
    seg = next(x for x in s["stages"] if x["tag"] == "segment")
    mesh = next(x for x in s["stages"] if x["tag"] == "decimate")
    assert seg["counts"]["items"] == mesh["counts"]["items"] >= len(scene.objects) + 2
    # USD: valid, a component per object under /World/Workshop and per plane under /World/Structure
    with opened((out / "twin.usdc").read_bytes(), "usdc") as stage:
        assert [e for e in validate(stage) if e[0] == "Error"] == []
        info = summary(stage)
    meshes = {p: m for p, m in info["prims"].items() if m["type"] == "Mesh"}
    assert sum(m["faces"] for m in meshes.values()) == mesh["counts"]["triangles"]
    objects = [p for p in meshes if p.startswith("/World/Workshop/")]
    planes = [p for p in meshes if p.startswith("/World/Structure/")]
    assert len(objects) >= len(scene.objects) and len(objects) + len(planes) == seg["counts"]["items"]
    assert all(info["prims"][p.rsplit("/", 1)[0]]["kind"] == "component" for p in objects + planes)
    faces = mesh["counts"]["triangles"]
    glb = trimesh.load(io.BytesIO((out / "twin.glb").read_bytes()), file_type="glb")
    assert sum(len(g.faces) for g in glb.geometry.values()) == faces
    # the record shows the segmented objects as boxes and every cloud on Foxglove schemas
    topics = {t.topic: t.schema for t in read_info(out / "run.mcap").topics}
    assert topics["/dtpipe/segment/boxes"] == "foxglove.SceneUpdate"
    assert all(v.startswith("foxglove.") for v in topics.values())


def test_register_only_pipeline_writes_the_cloud_and_the_station_poses(site):
    root, _, poses = site
    out = root / "registered"
    run_pipeline("register-only", root, out)
    assert (out / "registered_cloud.ply").stat().st_size > 0
    doc = json.loads((out / "registered_poses.json").read_text())
    for i, truth in enumerate(poses):
        got = np.array(doc["scans"][f"st{i}"]["pose"])
        assert np.linalg.norm(got[:3, 3] - truth[:3, 3]) < 0.02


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
    assert sorted(report["poses"]) == ["st0", "st1", "st2"] and report["method"] == "icp"
