"""Per-stage contract: smoke, bad input, output shapes and counts, and a known answer."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from dtpipe import meshes, registry
from dtpipe.artifacts import Collection, Files, Mesh, PointCloud
from dtpipe.config import validated
from dtpipe.errors import BadInput, ConfigError


def stage(name):
    return registry.get(name)


def call(stage_type, /, *inputs, **params):
    """Run a stage as the engine does: optional inputs left out are None."""
    st = stage(stage_type)
    padded = tuple(inputs) + (None,) * (len(st.takes) - len(inputs))
    return st.run(padded, validated(st.config, params))


def sphere_cloud(n=20000, r=1.0, seed=0, noise=0.0) -> PointCloud:
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pts = v * (r + noise * rng.standard_normal((n, 1)))
    return PointCloud(
        points=pts, intensity=rng.random(n), sensors=np.eye(4)[None], sensor_names=("s",), name="ball"
    )


@pytest.mark.parametrize("name", registry.BUILTIN)
def test_every_builtin_follows_the_contract(name):
    st = stage(name)
    assert st.version >= 1 and st.doc and st.takes
    for p in st.parameters():
        assert p.doc, f"{name}.{p.name} has no description"
    st.config()  # every default validates


def test_downsample_random_ratio_target_and_seed():
    c = sphere_cloud()
    half = call("downsample", c, ratio=0.5, seed=3)
    assert len(half) == 10000 and half.intensity is not None and len(half.intensity) == 10000
    again = call("downsample", c, ratio=0.5, seed=3)
    np.testing.assert_array_equal(half.points, again.points)
    assert not np.array_equal(half.points, call("downsample", c, ratio=0.5, seed=4).points)
    assert len(call("downsample", c, target=1234)) == 1234
    assert len(call("downsample", c, target=10**7)) == len(c)
    # every kept point is an input point
    assert set(map(tuple, half.points[:50])) <= set(map(tuple, c.points))


def test_downsample_voxel_keeps_one_real_point_per_voxel():
    grid = (
        np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(10), indexing="ij"), -1).reshape(-1, 3)
        * 0.1
    )
    pts = np.concatenate([grid + 0.03, grid + 0.06])  # two points in each 0.1 m voxel
    out = call("downsample", PointCloud(points=pts), method="voxel", voxel_size=0.1)
    assert len(out) == 1000
    np.testing.assert_allclose(np.sort(out.points, axis=0), np.sort((grid + 0.03).astype(np.float32), axis=0))


def test_downsample_sparse_voxel_thins_dense_surface_and_keeps_every_sparse_return():
    """A dense 1 m patch (10,000 points) and 60 returns 10 cm apart beside it (a far or grazing
    surface): uniform sampling at half loses about half of the sparse returns, `sparse_voxel`
    keeps all of them, with the same count, the same seed the same points."""
    rng = np.random.default_rng(0)
    dense = np.c_[rng.random((10000, 2)), np.zeros(10000)]
    sparse = np.c_[np.arange(60) % 10 * 0.1 + 2.0, np.arange(60) // 10 * 0.1, np.zeros(60)]
    cloud = PointCloud(points=np.concatenate([dense, sparse]))
    uniform = call("downsample", cloud, ratio=0.5)
    kept = call("downsample", cloud, ratio=0.5, sparse_voxel=0.05)
    assert len(kept) == len(uniform) == 5030
    assert (uniform.points[:, 0] >= 2.0).sum() < 45 and (kept.points[:, 0] >= 2.0).sum() == 60
    np.testing.assert_array_equal(kept.points, call("downsample", cloud, ratio=0.5, sparse_voxel=0.05).points)
    assert len(call("downsample", cloud, target=40, sparse_voxel=0.05)) == 40  # fewer than the cubes


def two_scanners_and_a_wall(ghosts: np.ndarray) -> PointCloud:
    """A 4 x 2 m wall at y = 3 seen by scanners at x = -1 and x = +1 (each its own returns, 2 cm
    apart), and `ghosts` (k, 3) returned by the first."""
    x, z = np.meshgrid(np.arange(-2, 2, 0.02), np.arange(0, 2, 0.02), indexing="ij")
    wall = np.c_[x.ravel(), np.full(x.size, 3.0), z.ravel()]
    sensors = np.stack([np.eye(4), np.eye(4)])
    sensors[0, :3, 3], sensors[1, :3, 3] = (-1.0, 0.0, 1.0), (1.0, 0.0, 1.0)
    index = np.r_[np.zeros(len(wall)), np.ones(len(wall)), np.zeros(len(ghosts))].astype(np.uint16)
    pts = np.concatenate([wall, wall, ghosts])  # each scanner returns all of the wall
    return PointCloud(points=pts, sensors=sensors, sensor_names=("a", "b"), sensor_index=index)


def test_denoise_see_through_drops_what_another_scanner_saw_through_and_keeps_the_surface(caplog):
    """A tight cluster of 30 ghosts 1 m in front of the wall has neighbours enough for the radius
    count, but the second scanner saw the wall behind it: it goes, and no wall point does."""
    rng = np.random.default_rng(1)
    ghosts = np.array([0.5, 2.0, 1.0]) + rng.normal(0, 0.01, (30, 3))
    cloud = two_scanners_and_a_wall(ghosts)
    plain = call("denoise", cloud, radius=0.05, min_neighbors=3)
    assert (plain.points[:, 1] < 2.5).sum() == 30
    out = call("denoise", cloud, radius=0.05, min_neighbors=3, see_through=0.05)
    assert (out.points[:, 1] < 2.5).sum() == 0 and len(out) == len(cloud) - 30
    # behind the wall no scanner saw: a cluster there stays
    hidden = call("denoise", two_scanners_and_a_wall(ghosts + [0, 2.0, 0]), radius=0.05, min_neighbors=3,
                  see_through=0.05)  # fmt: skip
    assert (hidden.points[:, 1] > 3.5).sum() == 30
    index = np.zeros(len(cloud), np.uint16)
    one = cloud.replace(sensors=cloud.sensors[:1], sensor_names=("a",), sensor_index=index)
    with caplog.at_level(logging.WARNING, logger="dtpipe.stages.denoise"):
        assert len(call("denoise", one, radius=0.05, min_neighbors=3, see_through=0.05)) == len(plain)
    assert any("see_through needs" in r.getMessage() for r in caplog.records)


def test_downsample_rejects_bad_params():
    with pytest.raises(ConfigError, match="'ratio' must be <= 1"):
        validated(stage("downsample").config, {"ratio": 1.5})


def test_denoise_radius_removes_isolated_points_and_keeps_the_surface():
    c = sphere_cloud(noise=0.002)
    rng = np.random.default_rng(1)
    outliers = rng.uniform(-3, 3, (200, 3))
    outliers = outliers[np.linalg.norm(outliers, axis=1) > 1.5]
    noisy = PointCloud(points=np.concatenate([c.points, outliers]))
    out = call("denoise", noisy, radius=0.05, min_neighbors=3)
    r = np.linalg.norm(out.points, axis=1)
    assert (r > 1.2).sum() <= 2
    assert len(out) > 0.99 * len(c)


def test_denoise_statistical_removes_far_points():
    c = sphere_cloud(noise=0.002)
    noisy = PointCloud(points=np.concatenate([c.points, [[5.0, 5.0, 5.0], [-4.0, 2.0, 0.0]]]))
    out = call("denoise", noisy, method="statistical", neighbors=20, std_ratio=2.0)
    assert np.linalg.norm(out.points, axis=1).max() < 1.1


def test_denoise_warns_when_removing_most_and_fails_when_removing_all(caplog):
    c = sphere_cloud(n=2000)
    with caplog.at_level(logging.WARNING, logger="dtpipe.stages.denoise"):
        call("denoise", c, radius=0.05, min_neighbors=6)
    assert any("removed" in r.getMessage() and "too strict" in r.getMessage() for r in caplog.records)
    with pytest.raises(BadInput, match="would remove all 2,000 points"):
        call("denoise", c, radius=0.001, min_neighbors=50)
    with pytest.raises(BadInput, match="no points"):
        call("denoise", PointCloud(points=np.zeros((0, 3))))


def test_register_none_merges_scans_into_the_world_frame():
    a = PointCloud(
        points=[[1, 0, 0], [0, 1, 0]],
        intensity=[0.1, 0.2],
        sensors=np.eye(4)[None],
        sensor_names=("a",),
        name="a",
    )
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [10, 0, 0]
    b = PointCloud(
        points=[[1, 0, 0]], intensity=[0.3], sensors=np.eye(4)[None], sensor_names=("b",), pose=T, name="b"
    )
    out = call("register", Collection.of([a, b], PointCloud), method="none")
    np.testing.assert_allclose(out.points, [[1, 0, 0], [0, 1, 0], [10, 1, 0]], atol=1e-6)
    np.testing.assert_array_equal(out.sensor_index, [0, 0, 1])
    np.testing.assert_allclose(out.sensors[1][:3, 3], [10, 0, 0])
    assert out.sensor_names == ("a", "b") and out.intensity is not None


def test_mesh_of_a_sphere_is_close_to_the_sphere():
    c = sphere_cloud(n=30000, noise=0.001)
    m = call("mesh", c, depth=7, normal_radius=0.1)
    assert isinstance(m, Mesh) and len(m.faces) > 2000
    r = np.linalg.norm(m.vertices, axis=1)
    assert abs(np.median(r) - 1.0) < 0.01 and np.percentile(np.abs(r - 1), 95) < 0.03
    # normals face the scanner at the centre: inwards
    assert np.mean(np.einsum("ij,ij->i", m.vertex_normals, -m.vertices)) > 0.9


def test_mesh_trims_surface_far_from_the_data():
    c = sphere_cloud(n=30000)
    half = c.select(c.points[:, 2] > 0)  # an open hemisphere: Poisson would close it
    m = call("mesh", half, depth=7, normal_radius=0.1)
    assert m.vertices[:, 2].min() > -0.15


def test_mesh_ball_pivots_a_part_thinner_than_the_poisson_cells():
    """A 0.6 m cube with a fin 2 mm thick on top, both its sides sampled: at depth 6 (1.5 cm
    cells) their normals cancel and Poisson leaves the fin out; `gap_fill` meshes it."""
    from dtpipe.synth.visibility import distance, raycaster

    rng = np.random.default_rng(0)

    def face(n, corner, u, v, normal):
        a, b = rng.random((2, n))
        return np.asarray(corner) + a[:, None] * u + b[:, None] * v, np.broadcast_to(normal, (n, 3))

    x, y, z = np.eye(3) * 0.6
    cube = [face(3600, [0, 0, 0], x, z, [0, -1, 0]), face(3600, y, x, z, [0, 1, 0]),
            face(3600, [0, 0, 0], y, z, [-1, 0, 0]), face(3600, x, y, z, [1, 0, 0]), face(3600, z, x, y, [0, 0, 1])]  # fmt: skip
    fin = [face(1200, [0.1, 0.299, 0.6], x * 2 / 3, z / 2, [0, -1, 0]),
           face(1200, [0.1, 0.301, 0.6], x * 2 / 3, z / 2, [0, 1, 0])]  # fmt: skip
    cloud = PointCloud(points=np.concatenate([p for p, _ in cube + fin]),
                       normals=np.concatenate([n for _, n in cube + fin]).astype(np.float32))  # fmt: skip

    def near(m, parts):
        return (
            distance(np.concatenate([p for p, _ in parts]), raycaster([(m.vertices, m.faces)])) < 0.01
        ).mean()

    plain, filled = call("mesh", cloud, depth=6, gap_fill=None), call("mesh", cloud, depth=6)
    assert near(plain, fin) < 0.2 and near(plain, cube) > 0.99
    assert (
        near(filled, fin) > 0.95 and near(filled, cube) > 0.99
    )  # but its root, within 1.5 cells of the cube


def test_mesh_max_depth_raises_the_depth_of_a_long_cloud_until_its_cells_span_two_spacings(caplog):
    """A 4 m rail of 10 cm square section, 16,000 returns at random (4.7 mm apart at the median):
    at depth 6 its Poisson cells are 6.9 cm wide and round the section off; `max_depth` raises
    the depth to 9 (8.6 mm cells, within 2 spacings; depth 8's are 1.7 cm) and the mesh follows
    the rail. A 0.5 m cube as densely returned stays at 6 (8.6 mm cells)."""
    import trimesh

    from dtpipe.synth.visibility import distance, raycaster

    rail = trimesh.creation.box((4.0, 0.1, 0.1))
    pts, tri = trimesh.sample.sample_surface(rail, 16000, seed=0)[:2]
    cloud = PointCloud(points=pts, normals=rail.face_normals[tri].astype(np.float32), name="rail")
    truth = raycaster([(np.asarray(rail.vertices), np.asarray(rail.faces))])

    def off(m):  # the mesh's 95th-percentile distance from the rail, m
        return float(np.quantile(distance(trimesh.Trimesh(m.vertices, m.faces).sample(20000, seed=1), truth), 0.95))

    with caplog.at_level(logging.INFO, logger="dtpipe.stages.mesh"):
        coarse, raised = call("mesh", cloud, depth=6, gap_fill=None), call("mesh", cloud, depth=6, max_depth=9, gap_fill=None)
    assert "Poisson depth 6 " in caplog.messages[0] and "Poisson depth 9 " in caplog.messages[1]
    assert off(coarse) > 0.01 and off(raised) < 0.5 * off(coarse)
    cube = trimesh.creation.box((0.5, 0.5, 0.5))
    pts, tri = trimesh.sample.sample_surface(cube, 15000, seed=0)[:2]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="dtpipe.stages.mesh"):
        call("mesh", PointCloud(points=pts, normals=cube.face_normals[tri].astype(np.float32), name="cube"),
             depth=6, max_depth=9, gap_fill=None)  # fmt: skip
    assert "Poisson depth 6 " in caplog.messages[0]


def test_mesh_hulls_a_cloud_of_fewer_than_min_points_and_rejects_three():
    import trimesh

    m = call("mesh", sphere_cloud(n=50))  # a far object's handful of returns: its convex hull, closed
    t = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert t.is_watertight and t.volume > 0 and 40 <= len(m.vertices) <= 50
    assert np.abs(np.linalg.norm(m.vertices, axis=1) - 1.0).max() < 1e-4  # its vertices are the points
    flat = sphere_cloud(n=60)
    flat = flat.replace(points=flat.points * np.float32([1, 1, 0]))  # a disc: hulled as a 1 cm slab
    m = call("mesh", flat)
    slab = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert slab.is_watertight and slab.volume > 0 and np.ptp(slab.vertices[:, 2]) == pytest.approx(0.01, abs=1e-4)
    with pytest.raises(BadInput, match=r"3 points, too few to mesh \(expected >= 4\)"):
        call("mesh", sphere_cloud(n=3))


def test_decimate_reaches_the_target_and_stays_on_the_surface():
    m = call("mesh", sphere_cloud(n=30000), depth=7)
    d = call("decimate", m, target_reduction=0.9)
    assert abs(len(d.faces) - 0.1 * len(m.faces)) < 0.02 * len(m.faces)
    assert np.percentile(np.abs(np.linalg.norm(d.vertices, axis=1) - 1), 95) < 0.03
    t = call("decimate", m, target_triangles=500, preserve_border=False)
    assert 450 <= len(t.faces) <= 550 and t.vertex_normals.shape == t.vertices.shape
    for out in (m, d, t):  # what validators and renderers need: no slivers or twins, unit normals
        assert meshes.problems(out.vertices, out.faces, out.vertex_normals) == []


def test_decimate_preserve_border_keeps_an_open_outline():
    x, y = np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41))
    v = np.stack([x.ravel(), y.ravel(), 0.05 * np.sin(6 * x.ravel())], 1)
    i = np.arange(41 * 41).reshape(41, 41)
    f = np.concatenate(
        [
            np.stack([i[:-1, :-1], i[1:, :-1], i[:-1, 1:]], -1).reshape(-1, 3),
            np.stack([i[1:, :-1], i[1:, 1:], i[:-1, 1:]], -1).reshape(-1, 3),
        ]
    )
    sheet = Mesh(vertices=v, faces=f)
    kept = call("decimate", sheet, target_reduction=0.8, preserve_border=True)
    loose = call("decimate", sheet, target_reduction=0.8, preserve_border=False)
    on_border = lambda m: int(((m.vertices[:, 0] < 1e-6) | (m.vertices[:, 0] > 1 - 1e-6)).sum())  # noqa: E731
    assert on_border(kept) >= on_border(loose) and on_border(kept) >= 80


def test_export_writes_glb_obj_ply_with_the_origin_restored():
    import trimesh

    m = call("mesh", sphere_cloud(n=20000), depth=6)
    m = m.replace(origin=np.array([500000.0, 5700000.0, 100.0]), name="ball")
    cloud = sphere_cloud(n=100).replace(origin=m.origin)
    files = call("export", Collection.of([m], Mesh), cloud, formats=["glb", "obj", "ply"], name="site")
    assert isinstance(files, Files)
    names = ["site.glb", "site.mtl", "site.obj", "site.ply", "site_cloud.ply", "site_poses.json"]
    assert sorted(files.files) == names
    import io

    scene = trimesh.load(io.BytesIO(files.files["site.glb"]), file_type="glb")
    assert list(scene.geometry) == ["ball"] and len(scene.geometry["ball"].faces) == len(m.faces)
    obj = files.files["site.obj"].decode().splitlines()
    first_v = next(line for line in obj if line.startswith("v "))
    assert float(first_v.split()[1]) > 499990
    # says its units and up axis, names its object and material, and carries unit normals
    assert "units metres, Z up" in obj[0] and "mtllib site.mtl" in obj
    assert "o ball" in obj and "usemtl ball" in obj
    vn = np.array([[float(x) for x in line.split()[1:]] for line in obj if line.startswith("vn ")])
    assert len(vn) == len(m.vertices)
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1.0, atol=1e-5)
    assert next(line for line in obj if line.startswith("f ")).count("//") == 3
    assert "newmtl ball\nKd " in files.files["site.mtl"].decode()
    loaded = trimesh.load(io.BytesIO(files.files["site.obj"]), file_type="obj", process=False)
    assert len(loaded.faces) == len(m.faces)


def scan_files(tmp_path, scans, units="m", suffix=".ply"):
    from dtpipe.artifacts import ScanFile, ScanFiles
    from dtpipe.io import write_scan

    files = []
    for i, s in enumerate(scans):
        path = tmp_path / f"{s.name}{suffix}"
        write_scan(path, s)
        files.append(ScanFile(path.name, path, f"{i}", path.stat().st_size))
    return ScanFiles(files=tuple(files), units=units)


def raw(points, name="s", pose=None, intensity=None):
    from dtpipe.io import RawScan

    pts = np.asarray(points, np.float64)
    return RawScan(pts, intensity, None, pose, name, None)


def test_ingest_converts_units_and_drops_nonfinite_points(tmp_path, caplog):
    pts = np.array([[1000.0, 0, 0], [np.nan, 1, 1], [0, 2000, 0], [np.inf, 0, 0]])
    with caplog.at_level(logging.INFO, logger="dtpipe.stages.ingest"):
        out = call("ingest", scan_files(tmp_path, [raw(pts)], units="mm", suffix=".xyz"))
    (cloud,) = out
    np.testing.assert_allclose(cloud.points, [[1, 0, 0], [0, 2, 0]])
    assert any("2 NaN/Inf dropped" in r.getMessage() for r in caplog.records)
    assert cloud.sensors.shape == (1, 4, 4) and cloud.sensor_names == ("s",)


def test_ingest_recentres_georeferenced_scans_on_one_origin_and_export_restores_it(tmp_path):
    rng = np.random.default_rng(0)
    base = np.array([500123.25, 5700456.5, 210.0])
    a = raw(base + rng.uniform(0, 5, (500, 3)), "a")
    b = raw(base + rng.uniform(0, 5, (500, 3)), "b")
    scans = call("ingest", scan_files(tmp_path, [a, b]))
    assert all(np.array_equal(c.origin, scans.items[0].origin) for c in scans)
    assert np.abs(scans.items[0].points).max() < 100  # local, float32-safe
    merged = call("register", scans, method="none")
    np.testing.assert_allclose(merged.world_points()[:500] + merged.origin, a.points, atol=1e-3)
    mesh = Mesh(vertices=merged.points[:3], faces=[[0, 1, 2]], origin=merged.origin, name="tri")
    obj = call("export", Collection.of([mesh], Mesh), formats=["obj"]).files["twin.obj"].decode()
    first = [float(x) for x in next(ln for ln in obj.splitlines() if ln.startswith("v ")).split()[1:]]
    np.testing.assert_allclose(first, a.points[0], atol=1e-3)


def test_ingest_uses_the_pose_the_file_records(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [2.0, 0, 0]
    scans = call("ingest", scan_files(tmp_path, [raw([[1.0, 0, 0]], pose=pose)], suffix=".pcd"))
    (c,) = scans
    np.testing.assert_allclose(c.world_points(), [[3.0, 0, 0]])
    np.testing.assert_allclose((c.pose @ c.sensors[0])[:3, 3], [2, 0, 0])


def _first_per_voxel(points: np.ndarray, size: float) -> np.ndarray:
    """Reference: indices of the first point of each voxel, in order (the whole cloud at once)."""
    _, first = np.unique(np.floor(points / size).astype(np.int64), axis=0, return_index=True)
    return np.sort(first)


@pytest.mark.parametrize("chunk", [10**9, 1000, 333])  # one chunk, and voxels split across chunks
def test_ingest_voxel_keeps_the_first_point_of_each_voxel_however_the_file_is_chunked(
    tmp_path, monkeypatch, chunk
):
    import dtpipe.io

    rng = np.random.default_rng(3)
    pts = np.round(rng.uniform(0, 2, (6000, 3)), 3)
    pts[::97] = np.nan  # dropped first, then thinned
    monkeypatch.setattr(dtpipe.io.stream_scans, "__defaults__", (chunk, None))  # what ingest reads with
    files = scan_files(tmp_path, [raw(pts, intensity=np.arange(6000, dtype=np.float32))])
    (cloud,) = call("ingest", files, voxel=0.25, drop_strays=False)
    finite = pts[np.isfinite(pts).all(axis=1)]
    want = _first_per_voxel(finite, 0.25)
    np.testing.assert_allclose(cloud.points, finite[want], atol=1e-6)
    np.testing.assert_array_equal(cloud.intensity, np.arange(6000)[np.isfinite(pts).all(axis=1)][want])
    assert len(cloud) == len(want) < 600  # 8 ** 3 = 512 voxels


def _grid(x: float, half: float, step: float) -> np.ndarray:
    """Points on the plane at `x`, a square of side 2 * half, `step` apart: (n, 3)."""
    t = np.arange(-half, half + step / 2, step)
    y, z = np.meshgrid(t, t, indexing="ij")
    return np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()])


@pytest.mark.parametrize("chunk", [10**9, 1000, 333])  # a voxel's returns split across chunks
def test_ingest_voxel_drops_lone_returns_where_the_rays_are_dense_and_keeps_sparse_far_surfaces(
    tmp_path, monkeypatch, chunk
):
    import dtpipe.io

    monkeypatch.setattr(dtpipe.io.stream_scans, "__defaults__", (chunk, None))
    near = _grid(2.01, 0.4975, 0.005)  # 200 x 200 returns, 100 in each 5 cm voxel, 2.0-2.3 m away
    # rays 2.5 mm apart at 2 m: tested out to 10 m (half a voxel apart), and for company of several to 2.5 m
    strays = _grid(2.51, 0.4, 0.2) + 0.025  # 25, one to a voxel, 20 cm apart, 2.5-2.7 m out
    # a pole (or a surface met at a grazing angle) 2.8 m out: one return a voxel, each beside the next
    pole = np.column_stack([np.full(17, 2.81), np.full(17, 0.31), np.arange(17) * 0.06 - 0.49])
    far = _grid(12.01, 3.0, 0.1)  # 61 x 61, 10 cm apart: every 5 cm voxel holds one return
    # a fog of strays close to the scanner, in pairs of lone returns side by side, 1.3 m out
    fog = np.array([[1.225, y, 0.325] for y in np.arange(-0.375, 0.4, 0.25)])
    fog = np.concatenate([fog, fog + [0, 0.05, 0]])
    pts = np.concatenate([near[:20000], strays, far, fog, pole, near[20000:]])
    files = scan_files(tmp_path, [raw(pts)])
    (cloud,) = call("ingest", files, voxel=0.05)
    want = np.concatenate([near[_first_per_voxel(near, 0.05)], far, pole])
    assert len(cloud) == 400 + len(far) + 17 == len(want)
    np.testing.assert_allclose(np.sort(cloud.points, axis=0), np.sort(want, axis=0), atol=1e-6)
    (every,) = call("ingest", files, voxel=0.05, drop_strays=False)
    assert len(every) == len(cloud) + 25 + len(fog)
    # the far wall is beyond the range where rays 2.5 mm apart at 2 m are half a voxel apart (10 m):
    # shuffled, the same returns measure a coarser step, and fewer strays go
    (tmp_path / "shuffled").mkdir()
    shuffled_files = scan_files(tmp_path / "shuffled", [raw(pts[np.random.default_rng(0).permutation(len(pts))])])
    (shuffled,) = call("ingest", shuffled_files, voxel=0.05)
    assert len(cloud) <= len(shuffled) <= len(every)
    # a merged cloud with no scanner: no rays to judge by, every point counts
    (merged,) = call("ingest", files, voxel=0.05, sensor_at_origin=False)
    assert len(merged) == len(every)


def test_ingest_voxel_auto_thins_big_files_and_reads_small_ones_whole(tmp_path, monkeypatch):
    import sys

    from dtpipe.registry import get

    ingest = sys.modules[get("ingest").run.__module__]  # the module the registry runs
    monkeypatch.setattr(ingest, "AUTO_ABOVE", 3000)  # 2 million points, scaled down
    pts = np.round(np.random.default_rng(3).uniform(0, 0.2, (6000, 3)), 4)  # 1000 voxels of 2 cm
    big, small = raw(pts, name="big"), raw(pts[:2000], name="small")
    files = scan_files(tmp_path, [big, small])
    a, b = call("ingest", files, voxel="auto", drop_strays=False)
    assert len(a) == len(_first_per_voxel(pts, ingest.AUTO_VOXEL)) < 1100  # thinned at 2 cm
    assert len(b) == 2000  # every point
    cfg = get("ingest").config
    estimate, what, _ = ingest.memory((files,), cfg(voxel="auto"))
    assert estimate < ingest.memory((files,), cfg())[0] and "8,000 points in 2 file(s)" == what
    with pytest.raises(ValueError):
        cfg(voxel="often")


def test_ingest_measures_a_scans_angular_step_from_its_ray_order():
    from stages.ingest import _angular_step

    az, el = np.meshgrid(np.radians(np.arange(0, 360, 0.5)), np.radians(np.arange(-60, 60, 0.5)), indexing="ij")
    az, el = az.ravel(), el.ravel()  # azimuth-major: a column of elevations after another
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    pts = d * np.random.default_rng(0).uniform(2, 10, (len(d), 1))  # ranges have no say
    step = _angular_step(pts)
    assert step == pytest.approx(np.radians(0.5), rel=0.01)
    assert _angular_step(pts[np.random.default_rng(1).permutation(len(pts))]) > 10 * step
    assert _angular_step(np.ones((5, 3))) is None


def test_ingest_max_points_draws_evenly_and_reproducibly_across_chunks(tmp_path, monkeypatch):
    import dtpipe.io

    monkeypatch.setattr(dtpipe.io.stream_scans, "__defaults__", (700, None))
    pts = np.column_stack([np.arange(20000) / 20000, np.zeros(20000), np.zeros(20000)])
    files = scan_files(tmp_path, [raw(pts)])
    a, b = call("ingest", files, max_points=2000), call("ingest", files, max_points=2000)
    (ca,), (cb,) = a, b
    assert len(ca) == 2000 and np.array_equal(ca.points, cb.points)  # same seed, same draw
    x = ca.points[:, 0]
    assert np.all(np.diff(x) > 0)  # scan order kept, no point twice
    assert np.histogram(x, bins=10, range=(0, 1))[0].min() > 150  # even: about 200 per tenth
    (cc,) = call("ingest", files, max_points=2000, seed=1)
    assert not np.array_equal(ca.points, cc.points)
    (few,) = call("ingest", files, max_points=50000)
    assert len(few) == 20000  # a cap above the scan's size keeps it whole


def test_ingest_voxel_then_max_points_and_survey_coordinates_stay_exact(tmp_path):
    base = np.array([500123.25, 5700456.5, 210.0])
    rng = np.random.default_rng(1)
    pts = base + np.round(rng.uniform(0, 4, (5000, 3)), 4)
    (cloud,) = call("ingest", scan_files(tmp_path, [raw(pts)], suffix=".ply"), voxel=0.5, max_points=100)
    world = cloud.points.astype(np.float64) + cloud.origin
    assert len(cloud) == 100
    kept = pts[_first_per_voxel(pts, 0.5)]
    d = np.abs(world[:, None, :] - kept[None, :, :]).max(axis=2).min(axis=1)
    assert d.max() < 1e-3  # each a kept voxel's own point (float32 after the origin is taken off)


def test_ingest_voxel_too_small_for_the_scan_says_so(tmp_path):
    pts = np.array([[0.0, 0, 0], [3000.0, 0, 0]])
    with pytest.raises(BadInput, match="raise ingest.voxel"):
        call("ingest", scan_files(tmp_path, [raw(pts)]), voxel=0.001)


def test_ingest_rejects_an_unreadable_file(tmp_path):
    from dtpipe.artifacts import ScanFile, ScanFiles

    bad = tmp_path / "broken.pcd"
    bad.write_bytes(b"VERSION .7\nFIELDS x y z\nDATA foo\n")
    with pytest.raises(BadInput, match="broken.pcd"):
        call("ingest", ScanFiles(files=(ScanFile("broken.pcd", bad, "0", 10),)))
