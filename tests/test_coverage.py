"""The seen / hidden instrument: which true surface a station sees, and how much of it a twin covers."""

from __future__ import annotations

import numpy as np
import pytest

from dtpipe.coverage import TwinMesh, score
from dtpipe.io.ply import mesh_ply_bytes
from dtpipe.synth.scene import WALL_THICKNESS
from dtpipe.synth.shapes import box
from dtpipe.synth.visibility import seen_from, true_surfaces

TLS = {"v_fov_deg": [-60.0, 80.0], "min_range": 0.6, "max_range": 40.0}
NOISE = {"grazing_dropout_deg": 82.0}


def pose_at(x: float, y: float, z: float) -> list:
    p = np.eye(4)
    p[:3, 3] = (x, y, z)
    return p.tolist()


def write_truth(root, boxes: dict, stations: list, walls: bool = True) -> dict:
    """A 6 x 4 m room (floor, wall at x = +3) holding `boxes` {id: (size, centre)}."""
    (root / "truth").mkdir(parents=True, exist_ok=True)
    t = WALL_THICKNESS
    meshes = {"floor": box((6 + 2 * t, 4 + 2 * t, 0.2), (0, 0, -0.1))}
    if walls:
        meshes["wall_xmax"] = box((t, 4 + 2 * t, 3.0), (3 + t / 2, 0, 1.5))
    objects = []
    for name, (size, centre) in boxes.items():
        v, f = box(size, centre)
        (root / f"truth/{name}.ply").write_bytes(mesh_ply_bytes(v, f))
        objects.append({"id": name, "class": "cabinet", "mesh": f"truth/{name}.ply"})
    structure = []
    for name, (v, f) in meshes.items():
        (root / f"truth/{name}.ply").write_bytes(mesh_ply_bytes(v, f))
        structure.append({"id": name, "class": name.split("_")[0], "mesh": f"truth/{name}.ply"})
    return {"objects": objects, "room": {"bounds": [[-3, -2, 0], [3, 2, 3.0]], "structure": structure},
            "stations": [{"name": f"s{i}", "pose": p} for i, p in enumerate(stations)], "scanner": TLS,
            "noise": NOISE}  # fmt: skip


def faces_of(points: np.ndarray, centre, half) -> dict[str, np.ndarray]:
    """Masks of the samples on each face of an axis-aligned box, 1 cm clear of its edges."""
    rel = (points - centre) / half
    inner = np.abs(points - centre) < half - 0.01
    out = {}
    for name, (a, s) in {"-x": (0, -1), "+x": (0, 1), "-y": (1, -1), "+y": (1, 1), "top": (2, 1)}.items():
        out[name] = np.isclose(rel[:, a], s, atol=1e-4) & np.delete(inner, a, axis=1).all(1)
    return out


def test_a_box_seen_from_one_side_has_its_back_hidden_and_its_low_top_seen(tmp_path):
    truth = write_truth(tmp_path, {"cab": ((0.8, 0.8, 1.0), (0, 0, 0.5))}, [pose_at(-2.0, -1.5, 1.5)])
    surfaces, meshes = true_surfaces(truth, tmp_path)
    cab = next(s for s in surfaces if s.id == "cab")
    assert cab.area == pytest.approx(
        0.8 * 0.8 + 4 * 0.8 * 1.0, rel=0.02
    )  # the base it stands on is no surface
    faces = faces_of(cab.points, np.array([0, 0, 0.5]), np.array([0.4, 0.4, 0.5]))
    assert cab.seen[faces["-x"]].mean() == 1.0 and cab.seen[faces["-y"]].mean() == 1.0  # facing the station
    assert cab.seen[faces["+x"]].mean() == 0.0 and cab.seen[faces["+y"]].mean() == 0.0  # its back
    assert cab.seen[faces["top"]].mean() == 1.0  # below the scanner's height, looked down on
    floor = next(s for s in surfaces if s.id == "floor")
    assert floor.area == pytest.approx(6 * 4 - 0.64, rel=0.02)  # the floor under the box is no surface
    assert len(meshes) == 3


def test_a_tall_box_hides_its_top_and_a_box_behind_it_is_shadowed(tmp_path):
    boxes = {"tall": ((0.8, 0.8, 2.2), (0, 0, 1.1)), "behind": ((0.4, 0.4, 0.5), (1.0, 0, 0.25))}
    truth = write_truth(tmp_path, boxes, [pose_at(-2.0, 0.0, 1.5)])
    surfaces, _ = true_surfaces(truth, tmp_path)
    tall = next(s for s in surfaces if s.id == "tall")
    faces = faces_of(tall.points, np.array([0, 0, 1.1]), np.array([0.4, 0.4, 1.1]))
    assert tall.seen[faces["top"]].mean() == 0.0  # above the scanner
    behind = next(s for s in surfaces if s.id == "behind")
    assert behind.seen.mean() == 0.0  # in the tall box's shadow
    wall = next(s for s in surfaces if s.id == "wall_xmax")
    assert wall.area == pytest.approx(4 * 3.0, rel=0.02)  # only its inner face
    assert 0.3 < wall.seen.mean() < 0.95  # less the tall box's shadow and what lies above 80 degrees


def test_field_of_view_range_and_grazing_cut_what_a_station_sees():
    pts = np.array([[5.0, 0, 1.5], [0.3, 0, 1.5], [50.0, 0, 1.5], [0.01, 0, 4.0], [5.0, 0, -1.0]])
    nrm = np.array([[1.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]])
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()  # nothing to occlude
    seen = seen_from(pts, nrm, np.array([pose_at(0, 0, 1.5)]), TLS, NOISE, rc)
    # in view; nearer than min_range; beyond max_range; straight up (above 80 degrees);
    # 5 m away and 2.5 m down: the floor meets the ray at 63 degrees, returned
    assert seen.tolist() == [True, False, False, False, True]
    grazing = seen_from(np.array([[8.0, 0, 0.0]]), np.array([[0, 0, 1.0]]), np.array([pose_at(0, 0, 1.0)]),
                        TLS, NOISE, rc)  # fmt: skip
    assert not grazing[0]  # 83 degrees of incidence: beyond the cutoff


def test_the_truth_itself_covers_everything_and_half_a_twin_scores_half(tmp_path):
    truth = write_truth(tmp_path, {"cab": ((0.8, 0.8, 1.0), (0, 0, 0.5))}, [pose_at(-2.0, 0.0, 1.5)])
    surfaces, meshes = true_surfaces(truth, tmp_path)
    whole = [TwinMesh("cab", "object", None, *meshes[0]), TwinMesh("floor", "structure", "floor", *meshes[1]),
             TwinMesh("wall", "structure", "wall", *meshes[2])]  # fmt: skip
    s = score(surfaces, whole, meshes)
    assert s["equipment"]["all"]["2cm"] == 1.0 and s["structure"]["all"]["all"]["5cm"] == 1.0
    assert s["accuracy"]["all"]["p95_m"] < 1e-4 and s["f_score"]["equipment"]["2cm"] == 1.0
    # only the box's face towards the station, raised 3 cm: what the scan holds, a little off
    v = np.array([[-0.43, -0.4, 0.05], [-0.43, 0.4, 0.05], [-0.43, 0.4, 1.0], [-0.43, -0.4, 1.0]])
    face = TwinMesh("cab", "object", None, v, np.array([[0, 1, 2], [0, 2, 3]]))
    s = score(surfaces, [face], meshes)
    cab = next(r for r in s["surfaces"] if r["surface"] == "cab")
    assert cab["hidden"]["5cm"] < 0.15  # the back and the far halves of the sides are hidden and uncovered
    assert 0.25 < cab["seen"]["5cm"] < 0.6 and cab["seen"]["2cm"] < cab["seen"]["5cm"]
    acc = s["accuracy"]["equipment"]
    assert acc["within"]["2cm"] == 0.0 and acc["within"]["5cm"] == 1.0
    assert acc["mean_m"] == pytest.approx(0.03, abs=1e-3)
    assert s["f_score"]["equipment"]["2cm"] == 0.0
    assert s["structure"]["all"]["all"]["5cm"] == 0.0  # no floor or wall in the twin
    none = score(surfaces, [], meshes)
    assert none["equipment"]["all"]["5cm"] == 0.0 and none["accuracy"]["all"] == {}
