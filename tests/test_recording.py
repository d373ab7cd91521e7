"""Mobile LiDAR recordings: ROS 2 MCAP, ROS 2 bag folders (sqlite3, mcap storage) and ROS 1 bags
written from the virtual mobile LiDAR, read back frame by frame (whole and streamed), topics chosen
or refused with a list, foxglove.PointCloud, PointCloud2 layouts (padding, byte order, float64,
colour), damaged recordings, and the same walk registered by kiss-icp from every container."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dtpipe.errors import BadInput
from dtpipe.io import RawScan, read_scans, stream_scans
from dtpipe.io.recording import _message, _pointcloud2, _typestore, topics, write_recording

CONTAINERS = ["walk.mcap", "walk.bag", "walk"]  # ROS 2 MCAP, ROS 1 bag, ROS 2 bag folder (sqlite3)


def frames(n: int = 5, points: int = 3000, colors: bool = True, seed: int = 0) -> list[RawScan]:
    rng = np.random.default_rng(seed)
    return [
        RawScan(
            points=rng.normal(scale=8.0, size=(points + k, 3)).astype(np.float32).astype(np.float64),
            intensity=rng.random(points + k).astype(np.float32),
            colors=rng.integers(0, 256, (points + k, 3)).astype(np.uint8) if colors else None,
            pose=None,
            name=f"f{k}",
            grid=None,
            time=1.7e9 + 0.1 * k,
        )  # fmt: skip
        for k in range(n)
    ]


def two_topic_bag(path: Path, a: list[RawScan], b: list[RawScan]) -> None:
    """A ROS 2 bag folder with two PointCloud2 topics, written by rosbags directly."""
    from rosbags.rosbag2 import Writer

    store = _typestore(False)
    kind = "sensor_msgs/msg/PointCloud2"
    with Writer(path, version=9) as writer:
        for topic, scans in (("/front/points", a), ("/rear/points", b)):
            c = writer.add_connection(topic, kind, typestore=store)
            for k, s in enumerate(scans):
                ns, msg = _message(store, s, k, "lidar", ros1=False)
                writer.write(c, ns, store.serialize_cdr(msg, kind))


@pytest.mark.parametrize("name", CONTAINERS)
def test_every_container_gives_back_the_frames_in_order_with_times(tmp_path, name):
    written = frames()
    path = tmp_path / name
    assert write_recording(path, written, topic="/ouster/points") == 5
    assert topics(path) == {"/ouster/points": ("sensor_msgs/msg/PointCloud2", 5)}
    scans = read_scans(path)
    stem = name.split(".")[0]
    assert [s.name for s in scans] == [f"{stem}_{k:06d}" for k in range(1, 6)]
    for got, want in zip(scans, written, strict=True):
        np.testing.assert_array_equal(got.points, want.points)  # float32 in the message, exactly
        np.testing.assert_array_equal(got.intensity, want.intensity)
        np.testing.assert_array_equal(got.colors, want.colors)
        assert got.time == pytest.approx(want.time, abs=1e-6) and got.pose is None
    # streamed: each frame in chunks of at most 1000 points, the same points
    streamed = [list(f) for f in stream_scans(path, chunk=1000)]
    assert [len(f) for f in streamed] == [3, 4, 4, 4, 4]  # 3000 points, then 3001-3004
    for chunks, whole in zip(streamed, scans, strict=True):
        assert max(len(c.points) for c in chunks) <= 1000
        np.testing.assert_array_equal(np.concatenate([c.points for c in chunks]), whole.points)
        assert {c.name for c in chunks} == {whole.name} and {c.time for c in chunks} == {whole.time}


def test_a_ros2_bag_with_mcap_storage_reads_as_a_folder_and_as_its_mcap_file(tmp_path):
    written = frames(3, colors=False)
    write_recording(tmp_path / "walk", written, storage="mcap")
    (inner,) = sorted((tmp_path / "walk").glob("*.mcap"))
    for path in (tmp_path / "walk", inner):  # the folder through rosbags, the file through mcap-ros2-support
        scans = read_scans(path)
        assert len(scans) == 3 and scans[0].colors is None
        for got, want in zip(scans, written, strict=True):
            np.testing.assert_array_equal(got.points, want.points)


def test_two_point_cloud_topics_need_a_topic_and_the_error_lists_them(tmp_path):
    a, b = frames(2, seed=1), frames(3, seed=2)
    two_topic_bag(tmp_path / "bag", a, b)
    with pytest.raises(BadInput, match=r"2 point-cloud topics: /front/points \(sensor_msgs/msg/PointCloud2, "
                       r"2 messages\), /rear/points \(.*3 messages\).*set ingest.topic"):  # fmt: skip
        read_scans(tmp_path / "bag")
    rear = read_scans(tmp_path / "bag", topic="/rear/points")
    assert len(rear) == 3 and np.array_equal(rear[2].points, b[2].points)
    with pytest.raises(BadInput, match=r"no topic '/lidar'.*expected a point-cloud topic: /front/points"):
        read_scans(tmp_path / "bag", topic="/lidar")


def test_pointcloud2_layouts_padding_big_endian_float64_and_rgb_fields():
    """A PointCloud2 of 2 rows x 3 points: float64 x y z big-endian, a uint16 intensity, packed rgb
    in a float32 field, 4 pad bytes per point and 5 per row."""
    store = _typestore(False)
    t = store.types
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(6, 3)) * 1e3 + 5e5  # survey coordinates: float64 keeps them
    inten = np.arange(6, dtype=np.uint16) * 1000
    rgb = rng.integers(0, 256, (6, 3)).astype(np.uint32)
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "rgb"], "formats": [">f8", ">f8", ">f8", ">u2", ">u4"],
                   "offsets": [0, 8, 16, 24, 28], "itemsize": 36})  # fmt: skip
    rec = np.zeros(6, dt)
    rec["x"], rec["y"], rec["z"], rec["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], inten
    rec["rgb"] = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    rows = rec.view(np.uint8).reshape(2, 3 * 36)
    data = np.concatenate([rows, np.full((2, 5), 0xEE, np.uint8)], axis=1).reshape(-1)
    F = t["sensor_msgs/msg/PointField"]
    fields = [F(name="x", offset=0, datatype=8, count=1), F(name="y", offset=8, datatype=8, count=1),
              F(name="z", offset=16, datatype=8, count=1), F(name="intensity", offset=24, datatype=4, count=1),
              F(name="rgb", offset=28, datatype=7, count=1)]  # fmt: skip
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="x")
    msg = t["sensor_msgs/msg/PointCloud2"](header=header, height=2, width=3, fields=fields, is_bigendian=True,
                                          point_step=36, row_step=3 * 36 + 5, data=data, is_dense=True)  # fmt: skip
    scan = _pointcloud2(msg, "frame", "test")
    np.testing.assert_array_equal(scan.points, xyz)
    np.testing.assert_array_equal(scan.intensity, inten.astype(np.float32))
    np.testing.assert_array_equal(scan.colors, rgb.astype(np.uint8))
    unpadded = _pointcloud2(replace(msg, data=data[:-5]), "frame", "test")  # no padding after the last row
    np.testing.assert_array_equal(unpadded.points, xyz)
    with pytest.raises(
        BadInput, match=r"test: 220 bytes of data, 2 rows of 113 need 221; the message is truncated"
    ):
        _pointcloud2(replace(msg, data=data[:-6]), "frame", "test")
    no_z = replace(msg, fields=fields[:2])
    with pytest.raises(BadInput, match=r"no x, y, z fields \(it has x, y\)"):
        _pointcloud2(no_z, "frame", "test")
    outside = replace(msg, fields=[*fields[:4], F(name="rgb", offset=34, datatype=7, count=1)])
    with pytest.raises(BadInput, match=r"field 'rgb' at offset 34 does not fit a point of 36 bytes"):
        _pointcloud2(outside, "frame", "test")


def test_foxglove_point_clouds_in_an_mcap_read_with_their_pose(tmp_path):
    from mcap_protobuf.writer import Writer

    from dtpipe.artifacts import PointCloud
    from dtpipe.io import pose_from_quaternion
    from dtpipe.record import cloud_message

    pose = pose_from_quaternion([0.9, 0.0, 0.0, 0.3], [1.0, 2.0, 0.5])
    rng = np.random.default_rng(0)
    clouds = [PointCloud(points=rng.normal(size=(500, 3)).astype(np.float32), pose=pose,
                         colors=rng.integers(0, 256, (500, 3)).astype(np.uint8)) for _ in range(3)]  # fmt: skip
    with open(tmp_path / "fox.mcap", "wb") as f:
        writer = Writer(f)
        for k, c in enumerate(clouds):
            msg, _ = cloud_message(c, None)
            msg.timestamp.seconds, msg.timestamp.nanos = 100 + k, 5
            writer.write_message("/cloud", msg, log_time=k, publish_time=k)
        writer.finish()
    scans = read_scans(tmp_path / "fox.mcap")
    assert len(scans) == 3 and [s.time for s in scans] == pytest.approx(
        [100.000000005, 101.000000005, 102.000000005]
    )
    for s, c in zip(scans, clouds, strict=True):
        np.testing.assert_array_equal(s.points, c.points.astype(np.float64))
        np.testing.assert_array_equal(s.colors, c.colors)
        np.testing.assert_allclose(s.pose, pose, atol=1e-12)


def test_damaged_recordings_fail_naming_the_file(tmp_path):
    write_recording(tmp_path / "walk.mcap", frames(3))
    write_recording(tmp_path / "walk.bag", frames(3))
    write_recording(tmp_path / "walk", frames(3))
    cases = {}
    for name in ("walk.mcap", "walk.bag"):
        data = (tmp_path / name).read_bytes()
        for cut in (len(data) // 2, 40):
            (tmp_path / f"cut{cut}-{name}").write_bytes(data[:cut])
            cases[f"cut{cut}-{name}"] = "not a readable recording"
        (tmp_path / f"junk-{name}").write_bytes(b"\x89junk" * 100)
        cases[f"junk-{name}"] = "not a readable recording"
    (tmp_path / "gone").mkdir()
    (tmp_path / "gone" / "metadata.yaml").write_text((tmp_path / "walk" / "metadata.yaml").read_text())
    cases["gone"] = "not a readable recording"
    (tmp_path / "fifo").mkdir()
    (tmp_path / "fifo" / "metadata.yaml").write_text((tmp_path / "walk" / "metadata.yaml").read_text())
    os.mkfifo(tmp_path / "fifo" / "walk.db3")  # would block a reader for ever
    cases["fifo"] = "'walk.db3' in the bag is not a regular file"
    for name, message in cases.items():
        path = tmp_path / name
        with pytest.raises(BadInput, match=rf"^{path}: .*{message}"):
            read_scans(path)
        with pytest.raises(BadInput, match=rf"^{path}: .*{message}"):
            for frame in stream_scans(path):
                list(frame)


def test_synth_writes_a_walk_as_a_recording_only_for_the_mobile_scanner(tmp_path):
    from dtpipe.synth.dataset import SceneSpec, write_scene
    from dtpipe.synth.lidar import MobileLidar
    from dtpipe.synth.scanner import Noise

    with pytest.raises(ValueError, match="'mcap' is a LiDAR recording: it needs scanner 'mobile'"):
        SceneSpec(format="mcap")
    spec = SceneSpec(objects=2, scanner="mobile", frames=3, format="bag", noise=Noise.ideal(),
                     lidar=MobileLidar(rings=8, h_res_deg=2.0))  # fmt: skip
    truth = write_scene(tmp_path, spec)
    assert [s["name"] for s in truth["stations"]] == ["walk_000001", "walk_000002", "walk_000003"]
    assert {s["file"] for s in truth["stations"]} == {"walk.bag"}
    scans = read_scans(tmp_path / "walk.bag")
    assert [s.time for s in scans] == pytest.approx([0.0, 0.1, 0.2])
    for s, st in zip(scans, truth["stations"], strict=True):
        assert len(s.points) == st["points"] == len(np.load(tmp_path / st["labels"]))
    write_scene(tmp_path, replace(spec, format="ros2"))  # the walk.bag of before goes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["truth", "truth.json", "walk"]


def dtpipe(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, cwd=cwd,
                          env={**os.environ, "COLUMNS": "200"}, timeout=600)  # fmt: skip


@pytest.mark.slow
def test_run_refuses_an_ambiguous_recording_and_a_topic_without_one(tmp_path):
    two_topic_bag(tmp_path / "bag", frames(2, seed=1), frames(2, seed=2))
    pipe = tmp_path / "p.yaml"
    pipe.write_text("name: p\ninputs: [bag]\noutput: out\nstages:\n  - type: ingest\n")
    r = dtpipe("run", str(pipe), "--no-report", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "2 point-cloud topics: /front/points" in r.stderr and "/rear/points" in r.stderr
    assert "ingest.topic" in r.stderr
    r = dtpipe("run", str(pipe), "--no-report", "--set", "ingest.topic=/rear/points", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["stages"][0]["counts"] == {"items": 2, "points": 2 * 3000 + 1}
    r = dtpipe("run", str(pipe), "--no-report", "--set", "ingest.topic=/rear/points", cwd=tmp_path)
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["stages"][0]["status"] == "cached"
    write_recording(tmp_path / "bag", frames(2))  # one topic now: the same run needs no topic
    assert dtpipe("run", str(pipe), "--no-report", cwd=tmp_path).returncode == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())  # the bag's new files: run again
    assert summary["stages"][0]["status"] == "run" and summary["inputs"][0]["name"] == "bag"
    (tmp_path / "a.ply").write_bytes(b"")
    pipe.write_text("name: p\ninputs: [a.ply]\noutput: out\nstages:\n  - type: ingest\n    topic: /x\n")
    r = dtpipe("run", str(pipe), "--no-report", cwd=tmp_path)
    assert r.returncode == 2 and "ingest.topic: set to '/x', but no input is a recording" in r.stderr


@pytest.mark.slow
def test_the_same_walk_in_every_container_registers_to_the_same_trajectory(tmp_path):
    """A 24-frame walk (2.4 s, 3.4 m) of the virtual mobile LiDAR written as a ROS 2 MCAP, a ROS 2
    bag folder and a ROS 1 bag, each run through ingest and kiss-icp registration: the three
    trajectories agree within 1 cm (they are the same points), and each tracks the truth as well as
    kiss-icp tracks these frames."""
    poses = {}
    for fmt in ("mcap", "ros2", "bag"):
        scene = tmp_path / fmt
        r = dtpipe("synth", "scene", str(scene), "--scanner", "mobile", "--frames", "24", "--format", fmt,
                   "--seed", "2", "--objects", "4", cwd=tmp_path)  # fmt: skip
        assert r.returncode == 0, r.stderr
        (name,) = [p.name for p in scene.iterdir() if p.name.startswith("walk")]
        pipe = tmp_path / f"{fmt}.yaml"
        pipe.write_text(f"name: walk\ninputs: [{fmt}/{name}]\noutput: out-{fmt}\nstages:\n  - type: ingest\n"
                        "  - type: register\n    method: kiss-icp\n  - type: export\n    name: registered\n")  # fmt: skip
        r = dtpipe("run", str(pipe), "--no-report", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        r = dtpipe("eval", "run", f"out-{fmt}", "--truth", f"{fmt}/truth.json", "--json", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        rows = json.loads(r.stdout)["registration"]["stations"]
        assert len(rows) == 24 and all(r["registered"] for r in rows), fmt
        # kiss-icp's own drift (measured 1.6 degrees, 13 cm at worst, most of it over the first 3 frames)
        assert max(r["translation_m"] for r in rows) < 0.2 and max(r["rotation_deg"] for r in rows) < 2.5
        scans = json.loads((tmp_path / f"out-{fmt}" / "registered_poses.json").read_text())["scans"]
        poses[fmt] = {n: np.array(s["pose"]) for n, s in scans.items()}
    assert list(poses["mcap"]) == [f"walk_{k:06d}" for k in range(1, 25)]
    for fmt in ("ros2", "bag"):
        assert list(poses[fmt]) == list(poses["mcap"])
        for n, T in poses["mcap"].items():
            assert np.linalg.norm(poses[fmt][n][:3, 3] - T[:3, 3]) < 0.01, (fmt, n)
