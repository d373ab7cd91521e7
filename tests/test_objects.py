"""Contract tests for dtpipe.synth.objects: partial/complete pairs for completion training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dtpipe.synth.objects import complete_cloud, make_pairs, object_pairs, write_index
from dtpipe.synth.scanner import Noise
from dtpipe.synth.shapes import KINDS, Part, box, concat

N = 256
BOX_SIZE, BOX_CENTRE = np.array([1.0, 0.8, 1.2]), np.array([0.0, 0.0, 0.6])


# --- helpers ----------------------------------------------------------------------------------


def box_part() -> Part:
    return Part("box", *box(BOX_SIZE, BOX_CENTRE))


def box_in_box() -> Part:
    """The box with a smaller closed box hidden inside it, as CAD exports keep interior parts."""
    return Part("box", *concat([box(BOX_SIZE, BOX_CENTRE), box((0.4, 0.4, 0.4), BOX_CENTRE)]))


def box_faces(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For points near the box surface: axis (n,) and sign (n,) of the nearest face, distance (n,)."""
    q = (p - BOX_CENTRE) / (BOX_SIZE / 2)
    axis = np.abs(q).argmax(1)
    rows = np.arange(len(p))
    sign = np.sign(q[rows, axis])
    dist = np.abs(np.abs(p - BOX_CENTRE)[rows, axis] - BOX_SIZE[axis] / 2)
    return axis, sign, dist


def mesh_distance(part: Part, p: np.ndarray) -> np.ndarray:
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(part.vertices.astype(np.float32)), o3d.core.Tensor(part.faces.astype(np.uint32))
    )
    return rc.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()


def procedural(kinds=("cabinet", "tank"), seed=0) -> list[tuple[str, Part]]:
    rng = np.random.default_rng(seed)
    return [(f"{k}_{i}", KINDS[k](rng)) for i, k in enumerate(kinds)]


def files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*.npy"))}


# --- layout, shapes, index --------------------------------------------------------------------


def test_pairs_write_float32_clouds_and_an_index_that_points_at_them(tmp_path):
    calls = []
    entries = make_pairs(
        tmp_path, procedural(), views=2, seed=3, n_points=N, progress=lambda d, t: calls.append((d, t))
    )
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert [(e["object"], e["view"]) for e in entries] == [
        ("cabinet_0", 0),
        ("cabinet_0", 1),
        ("tank_1", 0),
        ("tank_1", 1),
    ]
    assert (
        entries[0]["partial"] == "cabinet_0/view_00.npy"
        and entries[0]["complete"] == "cabinet_0/complete.npy"
    )
    assert {e["class"] for e in entries} == {"cabinet", "tank"}
    for e in entries:
        assert set(e) == {"partial", "complete", "class", "object", "view", "sensor", "visible_points"}
        assert len(e["sensor"]) == 3 and e["visible_points"] >= 64
    index = write_index(tmp_path, entries, {"seed": 3, "n_points": N})
    doc = json.loads(index.read_text())
    assert (doc["format"], doc["seed"], doc["n_points"]) == (1, 3, N)
    assert not list(tmp_path.glob(".index.*")) and not list(tmp_path.rglob("*.tmp"))  # temp files renamed
    for e in doc["pairs"]:
        for key in ("partial", "complete"):
            assert "\\" not in e[key]
            a = np.load(tmp_path / e[key])
            assert a.shape == (N, 3) and a.dtype == np.float32 and np.all(np.isfinite(a))
    with pytest.raises(ValueError, match="n_points"):
        write_index(tmp_path, entries, {"seed": 3})


def test_same_seed_gives_the_same_bytes_and_another_seed_does_not(tmp_path):
    src = procedural(("robot",))
    make_pairs(tmp_path / "a", src, views=2, seed=11, n_points=N)
    make_pairs(tmp_path / "b", src, views=2, seed=11, n_points=N)
    make_pairs(tmp_path / "c", src, views=2, seed=12, n_points=N)
    a, b, c = files(tmp_path / "a"), files(tmp_path / "b"), files(tmp_path / "c")
    assert len(a) == 3 and a == b
    assert set(a) == set(c) and all(a[k] != c[k] for k in a)


def test_an_object_alone_gives_the_files_it_gets_in_the_full_run(tmp_path):
    src = procedural(("table", "robot"))
    full = make_pairs(tmp_path / "full", src, views=2, seed=4, n_points=N, neighbours=1)
    alone = object_pairs(tmp_path / "alone", 1, *src[1], views=2, seed=4, n_points=N, neighbours=1)
    assert alone == full[2:]
    assert files(tmp_path / "alone") == {
        k: v for k, v in files(tmp_path / "full").items() if k.startswith("robot_1/")
    }


# --- geometry -------------------------------------------------------------------------------------


def test_ideal_partial_lies_on_the_faces_that_face_the_sensor(tmp_path):
    entries = make_pairs(tmp_path, [("box", box_part())], views=4, seed=0, n_points=N, neighbours=0,
                         noise=Noise.ideal())  # fmt: skip
    for e in entries:
        p, s = np.load(tmp_path / e["partial"]).astype(np.float64), np.array(e["sensor"])
        axis, sign, dist = box_faces(p)
        assert dist.max() < 1e-4  # exact hits, float32 storage
        normal = np.zeros_like(p)
        normal[np.arange(len(p)), axis] = sign
        assert np.all(np.einsum("ij,ij->i", normal, s - p) > 0)  # no point on a face turned away
        lo, hi = BOX_CENTRE - BOX_SIZE / 2, BOX_CENTRE + BOX_SIZE / 2
        assert (
            not np.all((s > lo) & (s < hi))
            and 1.5 - 1e-3 <= np.linalg.norm(np.maximum(np.maximum(lo - s, s - hi), 0)[:2]) <= 5 + 1e-3
        )
        assert 0.5 <= s[2] <= 2.0


def test_noisy_partial_stays_within_the_range_noise_of_the_surface(tmp_path):
    noise = Noise()
    entries = make_pairs(
        tmp_path, [("box", box_part())], views=3, seed=1, n_points=N, neighbours=1, noise=noise
    )
    for e in entries:
        p, s = np.load(tmp_path / e["partial"]).astype(np.float64), np.array(e["sensor"])
        _, _, dist = box_faces(p)
        sigma = noise.range_sigma + noise.range_sigma_per_m * np.linalg.norm(p - s, axis=1)
        assert np.all(dist < 5 * sigma)  # mixed pixels and outliers carry other labels and are dropped
        assert np.mean(dist > 3 * sigma) < 0.02
        assert 0.3 < np.std(dist / sigma) < 1.0  # half-normal of a perpendicular component: noise is there


def test_complete_covers_every_outer_face_and_no_hidden_interior_face(tmp_path):
    (e,) = make_pairs(tmp_path, [("bib", box_in_box())], views=1, seed=0, n_points=2048, neighbours=0)
    for key in ("complete", "partial"):
        p = np.load(tmp_path / e[key]).astype(np.float64)
        q = np.abs(p - BOX_CENTRE) / (BOX_SIZE / 2)
        assert np.all(q.max(1) > 0.98)  # nothing near the inner box (q <= 0.5 / 0.4 there)
    c = np.load(tmp_path / e["complete"]).astype(np.float64)
    axis, sign, dist = box_faces(c)
    assert dist.max() < 1e-5
    faces = {(a, s): np.mean((axis == a) & (sign == s)) for a in range(3) for s in (-1, 1)}
    areas = {0: BOX_SIZE[1] * BOX_SIZE[2], 1: BOX_SIZE[0] * BOX_SIZE[2], 2: BOX_SIZE[0] * BOX_SIZE[1]}
    outer = 2 * areas[0] + 2 * areas[1] + areas[2]  # four sides and the top; the base stands on the floor
    for (a, s), frac in faces.items():
        expected = 0.0 if (a, s) == (2, -1) else areas[a] / outer
        assert abs(frac - expected) < 0.04, ((a, s), frac, expected)


def test_complete_cloud_is_uniform_random_not_a_grid():
    c1 = complete_cloud(box_part(), 512, np.random.default_rng(0))
    c2 = complete_cloud(box_part(), 512, np.random.default_rng(0))
    c3 = complete_cloud(box_part(), 512, np.random.default_rng(1))
    assert c1.shape == (512, 3) and c1.dtype == np.float32
    assert np.array_equal(c1, c2) and not np.array_equal(c1, c3)
    assert len(np.unique(c1, axis=0)) == 512


def test_neighbours_only_take_points_away(tmp_path):
    part = [("tank", KINDS["tank"](np.random.default_rng(5)))]
    alone = make_pairs(
        tmp_path / "alone", part, views=8, seed=2, n_points=N, neighbours=0, noise=Noise.ideal()
    )
    crowd = make_pairs(
        tmp_path / "crowd", part, views=8, seed=2, n_points=N, neighbours=3, noise=Noise.ideal()
    )
    same = [(a, c) for a, c in zip(alone, crowd, strict=True) if a["sensor"] == c["sensor"]]
    assert len(same) >= 4  # the station is drawn independently of the neighbours unless it was blocked
    assert all(c["visible_points"] <= a["visible_points"] for a, c in same)
    assert any(c["visible_points"] < 0.9 * a["visible_points"] for a, c in same)  # someone stood in between


def test_few_points_retry_then_fail_naming_the_object(tmp_path):
    with pytest.raises(ValueError, match="'tank_0', view 0: no station of 2"):
        make_pairs(
            tmp_path, procedural(("tank",)), views=1, seed=0, n_points=N, min_visible=10**7, attempts=2
        )


def test_bad_sources_are_refused(tmp_path):
    src = procedural(("tank",))
    with pytest.raises(ValueError, match="unique"):
        make_pairs(tmp_path, src + src, views=1, seed=0, n_points=N)
    with pytest.raises(ValueError, match="folder names"):
        make_pairs(tmp_path, [("../up", src[0][1])], views=1, seed=0, n_points=N)
    below = Part("box", box_part().vertices - [0, 0, 0.5], box_part().faces)
    with pytest.raises(ValueError, match="below the floor"):
        make_pairs(tmp_path, [("low", below)], views=1, seed=0, n_points=N)


# --- real CAD ---------------------------------------------------------------------------------------


def test_cad_mesh_pairs_lie_on_its_outer_surface(tmp_path, shared_data):
    meshes = shared_data / "meshes"
    if not (meshes / "gz_cabinet.ply").is_file():
        pytest.skip(f"no gz_cabinet.ply in {meshes}")
    import open3d as o3d

    from dtpipe.synth.library import load_meshes

    (mesh,) = load_meshes(meshes, ["gz_cabinet"])
    entries = make_pairs(tmp_path, [(mesh.name, mesh.part)], views=2, seed=0, n_points=N)
    assert {e["class"] for e in entries} == {"cabinet"}
    c = np.load(tmp_path / entries[0]["complete"])
    assert mesh_distance(mesh.part, c).max() < 1e-5
    for e in entries:
        p = np.load(tmp_path / e["partial"])
        assert np.quantile(mesh_distance(mesh.part, p), 0.99) < 0.02
    # oracle for "outer": casting from a far viewpoint towards each complete point first hits that point
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(mesh.part.vertices.astype(np.float32)),
                     o3d.core.Tensor(mesh.part.faces.astype(np.uint32)))  # fmt: skip
    u = np.random.default_rng(0).normal(size=(2000, 3))
    eyes = (u / np.linalg.norm(u, axis=1, keepdims=True)) * 3 + [0, 0, 0.5]
    eyes = eyes[eyes[:, 2] >= 0][:400]  # random viewpoints at or above the floor, not the ones used
    d = c[:, None] - eyes[None]  # (n, 400, 3)
    rays = np.concatenate([np.broadcast_to(eyes, d.shape), d], -1).reshape(-1, 6).astype(np.float32)
    t = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(len(c), len(eyes))
    assert np.mean((t > 0.999).any(1)) > 0.99  # each point is the first hit from some viewpoint
