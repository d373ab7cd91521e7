"""The shipped example, end to end on CPU: the run a new user makes first."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "workshop.yaml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The example run twice from the command line on an empty cache: (first summary, second summary, output)."""
    tmp = tmp_path_factory.mktemp("example")
    env = {"DTPIPE_CACHE": str(tmp / "cache"), "PATH": "/usr/bin:/bin", "HOME": str(tmp)}
    out = tmp / "out"
    summaries = []
    for _ in range(2):
        r = subprocess.run(
            [sys.executable, "-m", "dtpipe", "run", str(EXAMPLE), "--output", str(out)],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
        )
        assert r.returncode == 0, r.stderr
        summaries.append(json.loads((out / "summary.json").read_text()))
    return summaries[0], summaries[1], out


def test_example_runs_end_to_end_and_writes_the_twin(runs):
    import trimesh

    first, _, out = runs
    assert first["status"] == "ok"
    assert [s["status"] for s in first["stages"]] == ["run"] * 8
    assert {o["path"] for o in first["outputs"]} == {
        "twin.usdc", "twin.glb", "twin.obj", "twin_cloud.ply", "twin_poses.json", "run.mcap"
    }  # fmt: skip
    scene = trimesh.load(io.BytesIO((out / "twin.glb").read_bytes()), file_type="glb")
    decimated = next(s for s in first["stages"] if s["tag"] == "decimate")["counts"]["triangles"]
    assert sum(len(g.faces) for g in scene.geometry.values()) == decimated > 10_000
    # glTF is Y-up: the floor (world z = 0) is at y = 0 and the room extends upwards in y.
    verts = scene.to_mesh().vertices  # node transforms applied
    assert np.percentile(verts[:, 1], 1) > -0.1 and verts[:, 1].max() > 1.0
    assert (out / "config.resolved.yaml").read_text().startswith("# Resolved by dtpipe")


def test_example_rerun_runs_nothing_and_keeps_the_outputs(runs):
    first, second, out = runs
    assert [s["status"] for s in second["stages"]] == ["cached"] * 8
    assert [s["key"] for s in second["stages"]] == [s["key"] for s in first["stages"]]
    assert {o["path"]: o["sha256"] for o in second["outputs"] if "sha256" in o} == {
        o["path"]: o["sha256"] for o in first["outputs"] if "sha256" in o
    }


def test_example_record_has_every_stage_on_foxglove_topics(runs):
    from dtpipe.record import read_info

    _, _, out = runs
    info = read_info(out / "run.mcap")
    schemas = {t.topic: t.schema for t in info.topics}
    assert schemas["/dtpipe/register/cloud"] == "foxglove.PointCloud"
    assert schemas["/dtpipe/mesh/mesh"] == "foxglove.SceneUpdate"
    assert schemas["/dtpipe/register/tf"] == "foxglove.FrameTransform"
    assert schemas["/dtpipe/log"] == "foxglove.Log"
    assert all(s.startswith("foxglove.") for s in schemas.values())
    tags = ["ingest", "register", "downsample", "denoise", "segment", "mesh", "decimate", "export"]
    assert sorted(tag for tag, _ in info.stages) == sorted(tags)
    assert schemas["/dtpipe/segment/boxes"] == "foxglove.SceneUpdate"
    assert all(m["status"] == "cached" for _, m in info.stages)


def test_committed_example_scans_are_what_the_generator_makes():
    from dtpipe.io import read_scans
    from dtpipe.synth.example import scans

    made = scans()
    committed = sorted((REPO / "examples" / "scans").glob("station_*.pcd"))
    assert [p.stem for p in committed] == [s.name for s in made]
    for path, s in zip(committed, made, strict=True):
        (c,) = read_scans(path)
        np.testing.assert_allclose(c.pose, s.pose, atol=1e-9)
        assert abs(len(c.points) - len(s.points)) <= 0.01 * len(s.points), (
            "regenerate: python -m dtpipe.synth.example examples/scans"
        )
        np.testing.assert_allclose(
            np.sort(c.points, axis=0)[[0, -1]], np.sort(s.points, axis=0)[[0, -1]], atol=0.01
        )
