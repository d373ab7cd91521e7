"""run.mcap: reads back with the mcap reader, Foxglove schemas on every topic, cached stages recorded too."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import TOY_CHAIN
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from dtpipe import config, engine
from dtpipe.cache import Cache
from dtpipe.io import quaternion_from_pose
from dtpipe.record import read_info


def decoded(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(ch.topic, sch.name, msg) for sch, ch, _, msg in reader.iter_decoded_messages()]


def metadata(path):
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


@pytest.fixture
def recorded(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN.replace("ratio: 0.5", "ratio: 0.5\n  warn: true"))
    result = engine.run(config.load(p), Cache())
    return p, result, p.parent / "out" / "run.mcap"


def test_record_reads_back_and_every_topic_is_foxglove(recorded):
    _, result, path = recorded
    msgs = decoded(path)
    topics = {t for t, _, _ in msgs}
    assert {"/dtpipe/toy_merge/cloud", "/dtpipe/toy_shift/cloud", "/dtpipe/log"} <= topics
    assert {"/dtpipe/toy_source/scans_a.txt/cloud", "/dtpipe/toy_source/scans_b.txt/cloud"} <= topics
    assert all(schema.startswith("foxglove.") for _, schema, _ in msgs)
    info = read_info(path)
    assert all(t.schema.startswith("foxglove.") for t in info.topics)
    cloud = next(m for t, _, m in msgs if t == "/dtpipe/toy_merge/cloud")
    assert cloud.point_stride == 12 and [f.name for f in cloud.fields] == ["x", "y", "z"]
    pts = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 3)
    assert len(pts) == 180
    np.testing.assert_array_equal(pts[:3], [[0, 0, 0], [1, 2, 3], [2, 4, 6]])


def test_record_metadata_has_config_versions_and_keys(recorded):
    _, result, path = recorded
    meta = metadata(path)
    run_meta = meta["dtpipe"]
    assert run_meta["pipeline"] == "toy" and run_meta["run_id"] == result.summary["run_id"]
    assert "toy_sample" in run_meta["config"] and "open3d" in run_meta["versions"]
    for s in result.summary["stages"]:
        assert meta[f"stage/{s['tag']}"]["key"] == s["key"]
        assert meta[f"stage/{s['tag']}"]["status"] == "run"


def test_stage_warnings_reach_the_log_topic_and_the_summary(recorded):
    _, result, path = recorded
    logs = [m for t, _, m in decoded(path) if t == "/dtpipe/log"]
    assert any(
        m.message == "sample was asked to warn" and m.name == "toy_sample" and m.level == 3 for m in logs
    )
    assert result.summary["stages"][3]["warnings"] == ["sample was asked to warn"]


def test_cached_stages_are_recorded_too_marked_cached(recorded):
    p, first, path = recorded
    again = engine.run(config.load(p), Cache())
    assert again.ran == []
    meta = metadata(path)
    assert all(meta[f"stage/{t}"]["status"] == "cached" for t in again.cached)
    topics = {t for t, _, _ in decoded(path)}
    assert "/dtpipe/toy_shift/cloud" in topics


def test_large_clouds_are_recorded_downsampled_and_say_so(toy_pipeline):
    p = toy_pipeline(TOY_CHAIN, extra="record:\n  max_points: 50\n")
    engine.run(config.load(p), Cache())
    path = p.parent / "out" / "run.mcap"
    msgs = decoded(path)
    merged = next(m for t, _, m in msgs if t == "/dtpipe/toy_merge/cloud")
    assert len(merged.data) // merged.point_stride == 50
    sources = [m for t, _, m in msgs if t.startswith("/dtpipe/toy_source/")]
    assert sum(len(m.data) // m.point_stride for m in sources) <= 50
    meta = metadata(path)["stage/toy_merge"]
    assert (meta["downsampled"], meta["recorded_points"], meta["total_points"]) == ("true", "50", "180")
    assert any(
        "recorded downsampled, 50 of 180 points" in m.message for t, _, m in msgs if t == "/dtpipe/log"
    )


def test_inspect_prints_topics_counts_schemas_and_timings(recorded):
    _, _, path = recorded
    r = subprocess.run(
        [sys.executable, "-m", "dtpipe", "inspect", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"},
    )
    assert r.returncode == 0, r.stderr
    assert (
        "/dtpipe/toy_merge/cloud" in r.stdout
        and "foxglove.PointCloud" in r.stdout
        and "foxglove.Log" in r.stdout
    )
    assert "toy_sample" in r.stdout and "run" in r.stdout


def test_inspect_of_a_missing_or_broken_file_exits_2(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    for path in (bad, tmp_path / "missing.mcap"):
        r = subprocess.run(
            [sys.executable, "-m", "dtpipe", "inspect", str(path)], capture_output=True, text=True, timeout=60
        )
        assert r.returncode == 2 and str(path) in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "angles", [(0, 0, 0), (0.3, -1.2, 2.9), (np.pi, 0, 0), (0, np.pi, 0), (0, 0, np.pi), (1.0, 2.0, -0.5)]
)
def test_pose_quaternions_in_the_record_match_the_rotation(angles):
    ax, ay, az = angles
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    R = (
        np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    )
    T = np.eye(4)
    T[:3, :3] = R
    (w, x, y, z), _ = quaternion_from_pose(T)
    # Reference: rotation matrix of the quaternion, written out.
    back = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(back, R, atol=1e-12)
