"""`dtpipe synth scene`: scans plus truth on disk, reproducible to the byte, readable by ingest."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dtpipe.cli import app
from dtpipe.synth.dataset import FORMATS, RECORDINGS, SceneSpec, make_scene, read_truth, write_scene
from dtpipe.synth.scanner import MIXED, OUTLIER, STRUCTURE, TLS

COARSE = TLS(h_res_deg=1.0, v_res_deg=1.0, max_range=20.0)
SPEC = SceneSpec(seed=5, stations=2, objects=3, room=(8.0, 6.0), tls=COARSE)
STATION_FORMATS = [f for f in FORMATS if f not in RECORDINGS]  # a file per station; the others: a walk


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("fmt", FORMATS)
def test_same_spec_writes_the_same_bytes_in_every_format(tmp_path, fmt):
    from dataclasses import replace

    from dtpipe.synth.lidar import MobileLidar

    walk = {"scanner": "mobile", "frames": 2, "lidar": MobileLidar(rings=8, h_res_deg=2.0)}
    spec = replace(SPEC, format=fmt, **(walk if fmt in RECORDINGS else {}))
    write_scene(tmp_path / "a", spec)
    write_scene(tmp_path / "b", spec)
    a, b = files(tmp_path / "a"), files(tmp_path / "b")
    first = {"ros2": "walk/metadata.yaml"}.get(fmt, RECORDINGS.get(fmt, f"station_1.{fmt}"))
    assert sorted(a) == sorted(b) and first in a and "truth.json" in a
    assert [k for k in a if a[k] != b[k]] == []
    assert not [k for k in a if ".tmp" in k]


def test_another_seed_makes_another_scene(tmp_path):
    from dataclasses import replace

    write_scene(tmp_path / "a", SPEC)
    write_scene(tmp_path / "b", replace(SPEC, seed=6))
    assert (tmp_path / "a" / "station_1.pcd").read_bytes() != (tmp_path / "b" / "station_1.pcd").read_bytes()


@pytest.mark.parametrize("fmt", STATION_FORMATS)
def test_ingest_reads_what_synth_writes_with_labels_in_file_order(tmp_path, fmt):
    from dataclasses import replace

    from dtpipe.io import read_scans

    truth = write_scene(tmp_path, replace(SPEC, format=fmt))
    for st in truth["stations"]:
        (raw,) = read_scans(tmp_path / st["file"])
        labels = np.load(tmp_path / st["labels"])
        assert len(raw.points) == len(labels) == st["points"]
        pose = np.array(st["pose"])
        if fmt in ("pcd", "e57"):
            np.testing.assert_allclose(raw.pose, pose, atol=1e-9)
        else:
            assert raw.pose is None and not st["pose_in_file"]
        # points of object k lie inside its true bounding box (grown by the noise), in the world frame
        world = raw.points @ pose[:3, :3].T + pose[:3, 3]
        for k, obj in enumerate(truth["objects"]):
            lo, hi = np.array(obj["bounds"])
            mine = world[labels == k]
            assert len(mine) == 0 or (np.all(mine >= lo - 0.03) and np.all(mine <= hi + 0.03))
        assert set(np.unique(labels)) <= {STRUCTURE, OUTLIER, MIXED, *range(len(truth["objects"]))}
        assert abs((labels == OUTLIER).sum() - 0.005 * (labels != OUTLIER).sum()) <= 2
        assert st["counts"]["outliers"] == int((labels == OUTLIER).sum())


def test_a_mobile_scene_writes_deskewed_frames_along_the_walked_path(tmp_path):
    from dataclasses import replace

    from dtpipe.evaluate import distance_to_mesh
    from dtpipe.io import read_scans
    from dtpipe.synth.lidar import MobileLidar
    from dtpipe.synth.scanner import Noise

    spec = replace(
        SPEC, scanner="mobile", frames=4, lidar=MobileLidar(rings=16, h_res_deg=1.0), noise=Noise.ideal()
    )
    truth = write_scene(tmp_path / "a", spec)
    write_scene(tmp_path / "b", spec)
    assert files(tmp_path / "a") == files(tmp_path / "b")
    assert [s["name"] for s in truth["stations"]] == ["frame_0001", "frame_0002", "frame_0003", "frame_0004"]
    sc = truth["scanner"]
    assert sc["type"] == "mobile" and sc["rings"] == 16 and sc["deskewed"] and len(sc["trajectory"]) > 10
    # frames 1/10 s apart at 1.4 m/s: consecutive poses 14 cm apart along the path (chords of its curves)
    poses = np.array([s["pose"] for s in truth["stations"]])
    np.testing.assert_allclose(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1), 0.14, atol=1e-4)
    # motion-compensated: with exact hits, pose @ point lies on the true surfaces
    scene, _ = make_scene(spec)
    meshes = [*scene.objects, *scene.structure]
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    v = np.vstack([m.vertices for m in meshes])
    f = np.vstack([m.faces + o for m, o in zip(meshes, offsets, strict=True)])
    for st in truth["stations"]:
        (raw,) = read_scans(tmp_path / "a" / st["file"])
        world = raw.points @ raw.pose[:3, :3].T + raw.pose[:3, 3]
        assert np.percentile(distance_to_mesh(world, v, f), 99.9) < 1e-4


def test_truth_describes_every_object_and_its_mesh(tmp_path):
    import trimesh

    truth = write_scene(tmp_path, SPEC)
    assert read_truth(tmp_path / "truth.json") == truth
    scene, poses = make_scene(SPEC)
    assert [o["id"] for o in truth["objects"]] == [o.id for o in scene.objects]
    for o, so in zip(truth["objects"], scene.objects, strict=True):
        m = trimesh.load(tmp_path / o["mesh"], force="mesh", process=False)
        np.testing.assert_allclose(m.vertices, so.vertices, atol=1e-5)  # float32 PLY of world coordinates
        np.testing.assert_allclose(o["pose"], so.pose)
        assert o["class"] == so.cls and o["source"] == "procedural"
    np.testing.assert_allclose([s["pose"] for s in truth["stations"]], poses)
    assert {s["id"] for s in truth["room"]["structure"]} >= {"floor"}
    assert truth["noise"]["outlier_fraction"] == 0.005 and truth["scanner"]["h_res_deg"] == 1.0


def test_an_auto_room_grows_to_fit_the_equipment():
    from dataclasses import replace

    scene, _ = make_scene(replace(SPEC, objects=9, room=None))
    (x0, y0, _), (x1, y1, _) = scene.bounds
    assert len(scene.objects) == 9 and (x1 - x0) * (y1 - y0) > 9 * 1.0


def test_cad_meshes_are_placed_with_their_class_and_file(tmp_path, shared_data):
    from dataclasses import replace

    from dtpipe.synth.library import load_meshes

    meshes = tuple(load_meshes(shared_data / "meshes", names=["ariac_conveyor", "gz_cabinet"]))
    truth = write_scene(tmp_path, replace(SPEC, objects=1, room=None, meshes=meshes))
    cad = [o for o in truth["objects"] if o["source"] == "mesh"]
    assert [(o["class"], o["file"]) for o in cad] == [
        ("conveyor", "ariac_conveyor.ply"),
        ("cabinet", "gz_cabinet.ply"),
    ]
    (x0, y0, _), (x1, y1, _) = truth["room"]["bounds"]
    assert max(x1 - x0, y1 - y0) > 9.0  # the 9 m conveyor fits


def test_load_meshes_takes_classes_from_sub_folders_and_rejects_empty_folders(tmp_path):
    from dtpipe.errors import BadInput
    from dtpipe.io.ply import mesh_ply_bytes
    from dtpipe.synth.library import load_meshes
    from dtpipe.synth.shapes import box

    (tmp_path / "pump").mkdir()
    v, f = box((1.0, 2.0, 0.5), (3.0, 3.0, 3.0))
    (tmp_path / "pump" / "p1.ply").write_bytes(mesh_ply_bytes(v, f))
    (m,) = load_meshes(tmp_path)
    assert (m.name, m.part.kind) == ("p1", "pump")
    np.testing.assert_allclose(m.part.vertices.min(0), [-0.5, -1.0, 0.0])
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInput, match="no mesh files"):
        load_meshes(tmp_path / "empty")
    with pytest.raises(BadInput, match="no mesh named"):
        load_meshes(tmp_path, names=["p2"])


def test_cli_writes_a_scene_and_refuses_to_overwrite_it(tmp_path):
    runner = CliRunner()
    args = ["synth", "scene", str(tmp_path / "s"), "--seed", "2", "--stations", "2", "--objects", "2",
            "--room", "8x6", "--resolution", "1.0"]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    truth = json.loads((tmp_path / "s" / "truth.json").read_text())
    assert [s["file"] for s in truth["stations"]] == ["station_1.pcd", "station_2.pcd"]
    assert "station_2" in r.output
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "--force" in again.output
    fewer = [*args, "--stations", "1", "--force"]  # the last --stations wins
    assert runner.invoke(app, fewer).exit_code == 0
    assert sorted(p.name for p in (tmp_path / "s").glob("station_*")) == ["station_1.pcd"]  # no stale scan
    assert not (tmp_path / "s" / "truth" / "station_2.labels.npy").exists()


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [
        ("--room", "8by6", "XxY"),
        ("--room", "8xnan", "XxY"),  # a NaN after a number once passed the check
        ("--room", "infx6", "XxY"),
        ("--room", "8x0", "XxY"),
        ("--format", "obj", "pcd, e57"),
        ("--kinds", "boat", "machine_tool"),
    ],
)
def test_cli_rejects_bad_options_naming_the_option(tmp_path, flag, value, says):
    r = CliRunner().invoke(app, ["synth", "scene", str(tmp_path / "s"), flag, value])
    assert r.exit_code == 2 and flag in r.output and says in r.output
    assert not (tmp_path / "s" / "truth.json").exists()


def test_a_room_too_small_is_a_usage_error(tmp_path):
    r = CliRunner().invoke(app, ["synth", "scene", str(tmp_path / "s"), "--objects", "12", "--room", "3x3"])
    assert r.exit_code == 2 and "could not place" in r.output


def test_cli_writes_object_pairs_listed_in_the_index(tmp_path):
    out = tmp_path / "pairs"
    args = ["synth", "objects", str(out), "--objects", "2", "--views", "2", "--points", "128", "--seed", "3"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    index = json.loads((out / "index.json").read_text())
    assert index["n_points"] == 128 and len(index["pairs"]) == 4
    assert {p["class"] for p in index["pairs"]} == {"machine_tool", "cabinet"}  # kinds in KINDS order
    for p in index["pairs"]:
        assert np.load(out / p["partial"]).shape == np.load(out / p["complete"]).shape == (128, 3)
    assert CliRunner().invoke(app, args).exit_code == 2  # refuses to overwrite without --force
