"""Partial scans of real runs (`dtpipe objects`): collected from a run's segment stage, in the model's
frame, and used for self-supervised fine-tuning only."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from dtpipe.artifacts import PointCloud
from dtpipe.cli import app
from dtpipe.completion.data import PairSet, write_partials
from dtpipe.errors import BadInput


def box(name: str, n: int, size=(2.0, 1.0, 0.5), turn_deg: float = 0.0, at=(5.0, 3.0, 0.0)) -> PointCloud:
    """`n` points on the faces of a box turned about Z, given as points in its own frame and a pose."""
    rng = np.random.default_rng(n)
    p = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis]) * 0.5
    p = p * size
    a = math.radians(turn_deg)
    pose = np.eye(4)
    pose[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    pose[:3, 3] = at
    return PointCloud(points=p.astype(np.float32), pose=pose, name=name, meta={"kind": "object"})


def test_partials_are_written_in_the_models_frame_and_small_objects_left_out(tmp_path):
    runs = [("hall_a", [box("object_00", 3000, turn_deg=30), box("object_01", 50)]),
            ("hall_b", [box("object_00", 1000, size=(1.0, 1.0, 2.0))])]  # fmt: skip
    doc = write_partials(tmp_path / "p", runs, n_points=512, min_points=200)
    assert [p["object"] for p in doc["pairs"]] == ["hall_a/object_00", "hall_b/object_00"]
    assert doc["skipped"] == [{"object": "hall_a/object_01", "points": 50}]
    x = np.load(tmp_path / "p" / doc["pairs"][0]["partial"])
    assert x.shape == (512, 3) and x.dtype == np.float32
    np.testing.assert_allclose(x.mean(0), 0, atol=1e-5)  # centred on its mean
    np.testing.assert_allclose(np.ptp(x, 0), [2.0, 1.0, 0.5], atol=0.03)  # the 30 degree turn undone

    pairs = PairSet.load(tmp_path / "p")
    assert pairs.complete is None and pairs.partial.shape == (2, 512, 3)
    rest, held = pairs.split({"hall_b/object_00"})
    assert len(rest) == len(held) == 1 and held.complete is None


@pytest.mark.slow
def test_a_partial_only_folder_trains_self_supervised_but_not_supervised_and_is_not_scored(
    tmp_path, monkeypatch
):
    from test_completion_train import LOSS, TINY

    from dtpipe.completion.evaluate import score
    from dtpipe.completion.model import PRESETS
    from dtpipe.completion.train import TrainConfig, train

    monkeypatch.setitem(PRESETS, "tiny", TINY)
    runs = [("site", [box(f"object_{i:02d}", 800 + i, turn_deg=10 * i) for i in range(4)])]
    write_partials(tmp_path / "p", runs, n_points=256)
    pairs = PairSet.load(tmp_path / "p")
    cfg = TrainConfig(preset="tiny", steps=2, batch=4, log_every=1, checkpoint_every=2, loss=LOSS)
    desc = train(pairs, tmp_path / "m", cfg)
    assert desc["steps"] == 2 and math.isfinite(desc["final_loss"]["total"])
    with pytest.raises(BadInput, match="supervised training needs complete shapes; train self-supervised"):
        train(
            pairs, tmp_path / "m2", TrainConfig(preset="tiny", steps=1, batch=4, mode="supervised", loss=LOSS)
        )
    with pytest.raises(BadInput, match="partial scans only: nothing to score against"):
        score(None, pairs)


def test_a_folder_mixing_pairs_and_partials_is_refused(tmp_path):
    write_partials(tmp_path, [("s", [box("o", 500)])], n_points=64)
    doc = json.loads((tmp_path / "index.json").read_text())
    np.save(tmp_path / "c.npy", np.zeros((64, 3), np.float32))
    doc["pairs"].append({**doc["pairs"][0], "object": "s/o2", "complete": "c.npy"})
    (tmp_path / "index.json").write_text(json.dumps(doc))
    with pytest.raises(BadInput, match="some pairs name a complete shape and some do not"):
        PairSet.load(tmp_path)


SEGMENT = """name: seg
inputs: [site/*.pcd]
stages:
  - type: ingest
  - type: register
    method: none
  - type: segment
"""


@pytest.fixture(scope="module")
def segmented_run(tmp_path_factory):
    """A run of ingest -> register (file poses) -> segment over a synthetic scene, in its own cache."""
    from dtpipe import config, engine
    from dtpipe.cache import Cache

    root = tmp_path_factory.mktemp("run")
    subprocess.run([sys.executable, "-m", "dtpipe", "synth", "scene", str(root / "site"), "--seed", "3", "--stations",
                    "3", "--objects", "4", "--resolution", "0.6"], check=True, capture_output=True)  # fmt: skip
    (root / "seg.yaml").write_text(SEGMENT)
    pipe = config.load(root / "seg.yaml", output=root / "out")
    engine.run(pipe, Cache(root / "cache"))
    return root


@pytest.mark.slow
def test_dtpipe_objects_collects_a_runs_segmented_objects(segmented_run, tmp_path):
    runner = CliRunner()
    r = runner.invoke(
        app, ["objects", str(segmented_run / "out"), "--out", str(tmp_path / "p"), "--points", "256"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "p" / "index.json").read_text())
    truth = json.loads((segmented_run / "site" / "truth.json").read_text())
    assert len(doc["pairs"]) + len(doc["skipped"]) >= len(truth["objects"]) >= 4
    assert all(p["object"].startswith("out/object_") and p["points"] >= 200 for p in doc["pairs"])
    assert PairSet.load(tmp_path / "p").partial.shape == (len(doc["pairs"]), 256, 3)
    again = runner.invoke(app, ["objects", str(segmented_run / "out"), "--out", str(tmp_path / "p")])
    assert again.exit_code == 2 and "pass --force" in again.output
    # a batch's output: its folders that succeeded
    shutil.copytree(segmented_run / "out", tmp_path / "batch" / "site_x")
    shutil.copytree(segmented_run / "out", tmp_path / "batch" / "site_y")
    (tmp_path / "batch" / "batch.json").write_text(json.dumps({"folders": [
        {"name": "site_x", "status": "ok"}, {"name": "site_y", "status": "failed"}]}))  # fmt: skip
    r = runner.invoke(
        app, ["objects", str(tmp_path / "batch"), "--out", str(tmp_path / "b"), "--points", "64"]
    )
    assert r.exit_code == 0, r.output
    objects = [p["object"] for p in json.loads((tmp_path / "b" / "index.json").read_text())["pairs"]]
    assert objects and all(o.startswith("site_x/") for o in objects)
    bad = runner.invoke(app, ["objects", str(segmented_run / "site"), "--out", str(tmp_path / "q")])
    said = " ".join(bad.output.replace("│", " ").split())
    assert (
        bad.exit_code == 2 and "the OUTPUT folder of a run (summary.json) or of a batch (batch.json)" in said
    )


@pytest.mark.slow
def test_objects_of_a_failed_run_or_a_run_without_segment_are_refused(segmented_run, tmp_path):
    from dtpipe.completion.data import objects_of_run

    summary = json.loads((segmented_run / "out" / "summary.json").read_text())
    (tmp_path / "failed").mkdir()
    (tmp_path / "failed" / "summary.json").write_text(
        json.dumps({**summary, "status": "failed", "error": "boom"})
    )
    with pytest.raises(BadInput, match="the run failed: boom"):
        objects_of_run(tmp_path / "failed")
    (tmp_path / "noseg").mkdir()
    stages = [s for s in summary["stages"] if s["type"] != "segment"]
    (tmp_path / "noseg" / "summary.json").write_text(json.dumps({**summary, "stages": stages}))
    with pytest.raises(BadInput, match="the run has no segment stage"):
        objects_of_run(tmp_path / "noseg")
    with pytest.raises(BadInput, match="no longer in the cache"):
        objects_of_run(segmented_run / "out", tmp_path / "empty-cache")
