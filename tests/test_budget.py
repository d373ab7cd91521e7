"""The memory budget: `memory:` / `--memory`, stages refused before they start from their estimate,
and denoise in tiles (exactly the untiled result) when the budget cannot hold the whole cloud."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dtpipe import config, registry
from dtpipe.artifacts import PointCloud
from dtpipe.config import validated
from dtpipe.errors import ConfigError
from dtpipe.stage import budget, budgeted


def dtpipe(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, cwd=cwd,
                          env={**os.environ, "COLUMNS": "200"}, timeout=300)  # fmt: skip


def lying_ply(path: Path, claimed: int) -> None:
    """A PLY whose header says `claimed` points and which holds ten."""
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {claimed}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_bytes(head.encode() + np.zeros((10, 3), "<f4").tobytes())


def test_the_budget_is_read_from_the_pipeline_and_the_command_line(tmp_path):
    (tmp_path / "a.ply").write_bytes(b"")
    pipe = tmp_path / "p.yaml"
    pipe.write_text("name: p\ninputs: [a.ply]\nmemory: 8G\nstages:\n  - type: ingest\n")
    assert config.load(pipe).memory == 8 << 30
    assert config.load(pipe, memory="1.5G").memory == int(1.5 * (1 << 30))
    assert config.load(pipe, overrides=["memory=512M"]).memory == 512 << 20
    pipe.write_text("name: p\ninputs: [a.ply]\nmemory: lots\nstages:\n  - type: ingest\n")
    with pytest.raises(
        ConfigError, match=r"p\.yaml:3: memory: memory 'lots': write a budget like 8G or 512M"
    ):
        config.load(pipe)
    with pytest.raises(ConfigError, match=r"--memory: memory '3': write a budget like 8G"):
        config.load(pipe, memory="3")
    assert budget() is None
    with budgeted(123):
        assert budget() == 123


def test_ingest_that_would_exceed_the_budget_stops_before_reading_and_says_what_to_set(tmp_path):
    lying_ply(tmp_path / "big.ply", 400_000_000)
    pipe = tmp_path / "p.yaml"
    pipe.write_text(
        "name: p\ninputs: [big.ply]\noutput: out\nstages:\n  - type: ingest\n  - type: register\n"
    )
    r = dtpipe("run", str(pipe), "--memory", "4G", "--no-report", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    line = " ".join(r.stderr.split())
    assert (
        "stage 'ingest' (ingest) failed on the pipeline inputs: ingest would need about 21.0 GiB for 400,000,000 points in 1 file(s) (expected at most"
        in line
    )
    assert "the memory budget 4.0 GiB less the" in line
    assert "set ingest.voxel (e.g. 0.01) or ingest.max_points to thin each scan while it is read" in line
    assert "--memory 4G" in line  # the resume command keeps the budget
    # with a voxel the estimate is one chunk: ingest starts, and the file's lie is found by reading it
    r = dtpipe("run", str(pipe), "--memory", "4G", "--no-report", "--set", "ingest.voxel=0.01", cwd=tmp_path)
    assert r.returncode == 2 and "would need" not in r.stderr and "big.ply" in r.stderr
    # no budget: no estimate
    r = dtpipe("run", str(pipe), "--no-report", cwd=tmp_path)
    assert r.returncode == 2 and "would need" not in r.stderr


def room(n: int = 400_000, seed: int = 0) -> PointCloud:
    """Returns of a scanner in a 12 x 8 x 4 m room, with 1 % outliers in mid-air."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    half = np.array([6.0, 4.0, 2.0])
    t = np.min(np.abs(half / np.where(np.abs(d) < 1e-9, 1e-9, d)), axis=1)
    pts = d * t[:, None] + rng.normal(scale=0.003, size=(n, 3))
    out = rng.random(n) < 0.01
    pts[out] = rng.uniform(-half, half, size=(out.sum(), 3))
    sensor = np.eye(4)
    return PointCloud(points=pts.astype(np.float32), sensors=sensor[None], sensor_names=("s",),
                      sensor_index=np.zeros(n, np.uint16))  # fmt: skip


PARAMS = {"radius": 0.05, "radius_per_m": 0.015, "grazing_reach": 3, "min_neighbors": 6}


@pytest.mark.parametrize("params", [PARAMS, {"radius": 0.1, "min_neighbors": 4}], ids=["by-range", "fixed"])
@pytest.mark.slow
def test_denoise_in_tiles_keeps_exactly_what_the_whole_cloud_does(params):
    stage = registry.get("denoise")
    cloud = room()
    whole = stage.run((cloud,), validated(stage.config, params))
    assert 0.95 * len(cloud) < len(whole) < 0.995 * len(cloud)  # the outliers go, the walls stay
    for tile in (5.0, 2.0):
        tiled = stage.run((cloud,), validated(stage.config, {**params, "tile": tile}))
        np.testing.assert_array_equal(tiled.points, whole.points)


@pytest.mark.slow
def test_denoise_tiles_itself_when_the_budget_cannot_hold_the_whole_cloud(caplog):
    stage = registry.get("denoise")
    cloud = room()
    c = validated(stage.config, PARAMS)
    need, what, _ = stage.memory((cloud,), c)
    assert what == "400,000 points" and need < len(cloud) * 190  # its fullest tile's, not the whole
    whole = stage.run((cloud,), c)
    with caplog.at_level(logging.INFO, logger="dtpipe.stages.denoise"), budgeted(len(cloud) * 100):
        tiled = stage.run((cloud,), c)
    assert any("tiles of" in r.getMessage() for r in caplog.records)
    np.testing.assert_array_equal(tiled.points, whole.points)
    with pytest.raises(ConfigError, match="tile applies to method: radius only"):
        validated(stage.config, {"method": "statistical", "tile": 4.0})
