"""Contract tests for dtpipe.synth: shapes, workshops, stations and the virtual TLS."""

from __future__ import annotations

import time

import numpy as np
import pytest
from synth_helpers import box_object, footprint_boundary, scene_of, to_world

from dtpipe.synth.scanner import MIXED, OUTLIER, STRUCTURE, TLS, Noise, scan
from dtpipe.synth.scene import make_workshop, stations_for
from dtpipe.synth.shapes import KINDS, Part, box

COARSE = TLS(h_res_deg=0.5, v_res_deg=0.5)


# --- helpers ----------------------------------------------------------------------------------


def is_closed(faces: np.ndarray) -> bool:
    """Every directed edge appears once and its reverse once: closed and consistently oriented."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    fwd = set(map(tuple, e.tolist()))
    return len(fwd) == len(e) and all((b, a) in fwd for a, b in fwd)


def volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def station(x=0.0, y=0.0, z=0.0, yaw=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = x, y, z
    return T


FLOOR = box_object("floor", (80, 80, 0.2), (0, 0, -0.1), 0.35)


# --- shapes -----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_shape_is_closed_plausible_and_on_the_floor(kind):
    for seed in range(6):
        p = KINDS[kind](np.random.default_rng(seed))
        assert isinstance(p, Part) and p.kind == kind
        assert p.vertices.dtype == np.float64 and p.vertices.shape[1] == 3
        assert p.faces.dtype == np.int32 and p.faces.shape[1] == 3 and p.faces.max() < len(p.vertices)
        assert is_closed(p.faces), f"{kind} seed {seed}: open or inconsistently oriented mesh"
        assert volume(p.vertices, p.faces) > 0, f"{kind} seed {seed}: faces point inwards"
        lo, hi = p.vertices.min(0), p.vertices.max(0)
        assert lo[2] == pytest.approx(0, abs=1e-12)
        np.testing.assert_allclose((lo + hi)[:2], 0, atol=1e-9)
        ext = hi - lo
        assert 0.5 <= ext.max() <= 3.5 and ext.min() >= 0.2, f"{kind} seed {seed}: extents {ext}"


def test_shapes_are_deterministic_in_the_rng():
    for make in KINDS.values():
        a, b = make(np.random.default_rng(7)), make(np.random.default_rng(7))
        c = make(np.random.default_rng(8))
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
        assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


# --- workshop ---------------------------------------------------------------------------------


def test_workshop_is_deterministic_in_seed():
    a, b, c = make_workshop(3), make_workshop(3), make_workshop(4)
    assert [o.id for o in a.objects] == [o.id for o in b.objects]
    for oa, ob in zip(a.objects + a.structure, b.objects + b.structure, strict=True):
        assert np.array_equal(oa.vertices, ob.vertices) and np.array_equal(oa.pose, ob.pose)
    assert not all(
        oa.vertices.shape == oc.vertices.shape and np.array_equal(oa.vertices, oc.vertices)
        for oa, oc in zip(a.objects, c.objects, strict=False)
    )


@pytest.mark.parametrize("seed", range(5))
def test_workshop_objects_do_not_overlap_and_lie_inside_the_walls(seed):
    margin = 0.6
    sc = make_workshop(seed, n_objects=6, margin=margin)
    assert len(sc.objects) == 6 and len({o.id for o in sc.objects}) == 6
    assert sc.structure[0].cls == "floor" and 2 <= sum(o.cls == "wall" for o in sc.structure) <= 4
    (x0, y0, _), (x1, y1, _) = sc.bounds
    for o in sc.objects:
        assert o.vertices.dtype == np.float64 and o.faces.dtype == np.int32 and o.pose.shape == (4, 4)
        v = o.vertices
        assert v[:, 0].min() >= x0 and v[:, 0].max() <= x1 and v[:, 1].min() >= y0 and v[:, 1].max() <= y1
        assert v[:, 2].min() == pytest.approx(0, abs=1e-9)
        # pose maps the object's own frame onto its world vertices: yaw about Z only
        assert np.allclose(o.pose[2, :3], [0, 0, 1]) and np.allclose(o.pose[:3, 2], [0, 0, 1])
    rims = [footprint_boundary(o) for o in sc.objects]
    for i in range(len(rims)):
        for j in range(i + 1, len(rims)):
            d = np.linalg.norm(rims[i][:, None] - rims[j][None], axis=-1).min()
            assert d >= margin - 0.03, (
                f"seed {seed}: {sc.objects[i].id} and {sc.objects[j].id} {d:.2f} m apart"
            )


def test_workshop_kinds_cycle_and_meshes_are_placed():
    cad = Part("press", *box((1.0, 0.8, 1.5), (10.0, -3.0, 4.0)))  # off-centre, off the floor
    sc = make_workshop(0, n_objects=3, kinds=["tank", "robot"], meshes=[cad])
    assert [o.cls for o in sc.objects] == ["tank", "robot", "tank", "press"]
    press = sc.objects[-1]
    assert press.id == "press_00" and press.vertices[:, 2].min() == pytest.approx(0)
    ext = np.ptp(press.vertices @ press.pose[:3, :3], axis=0)
    np.testing.assert_allclose(ext, [1.0, 0.8, 1.5], atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_near_wall_objects_stand_square_to_a_wall_within_the_gap(seed):
    sc = make_workshop(seed, n_objects=5, kinds=["cabinet", "machine_tool", "tank"], near_wall=2)
    (x0, y0, _), (x1, y1, _) = sc.bounds
    walls = {o.id for o in sc.structure if o.cls == "wall"}
    gaps = {"wall_xmin": lambda v: v[:, 0].min() - x0, "wall_xmax": lambda v: x1 - v[:, 0].max(),
            "wall_ymin": lambda v: v[:, 1].min() - y0, "wall_ymax": lambda v: y1 - v[:, 1].max()}  # fmt: skip
    near = [o for o in sc.objects if min(gaps[w](o.vertices) for w in walls) <= 0.7 + 1e-6]
    assert len(near) >= 2
    for o in near:
        assert (
            min(gaps[w](o.vertices) for w in walls) >= 0.3 - 0.05
        )  # 3 degrees of yaw move a corner a little


def test_workshop_says_what_did_not_fit():
    with pytest.raises(ValueError, match="could not place object .* bigger size, fewer objects"):
        make_workshop(0, n_objects=30, size=(5.0, 4.0))
    with pytest.raises(ValueError, match="unknown kinds"):
        make_workshop(0, kinds=["forklift"])


def test_stations_are_in_free_space_at_tripod_height():
    sc = make_workshop(1, n_objects=6)
    st = stations_for(sc, 5, seed=0)
    assert st.shape == (5, 4, 4) and st.dtype == np.float64
    assert np.array_equal(st, stations_for(sc, 5, seed=0))
    for T in st:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert 1.35 <= T[2, 3] <= 1.65
        assert np.all(T[:2, 3] > sc.bounds[0, :2]) and np.all(T[:2, 3] < sc.bounds[1, :2])
        for o in sc.objects:
            assert np.linalg.norm(footprint_boundary(o) - T[:2, 3], axis=1).min() > 0.8


def test_stations_together_see_every_side_of_the_equipment():
    sc = make_workshop(2, n_objects=5, kinds=["machine_tool", "cabinet", "tank", "table", "shelving"])
    scans = [scan(sc, T, COARSE, Noise.ideal(), seed=i) for i, T in enumerate(stations_for(sc, 4, seed=2))]
    for k, o in enumerate(sc.objects):
        pts = np.vstack([to_world(s)[s.object_index == k] for s in scans])
        local = (pts - o.pose[:3, 3]) @ o.pose[:3, :3]
        own = (o.vertices - o.pose[:3, 3]) @ o.pose[:3, :3]
        lo, hi = own.min(0), own.max(0)
        for axis in (0, 1):
            for bound in (lo[axis], hi[axis]):
                n = int((np.abs(local[:, axis] - bound) < 0.05).sum())
                assert n >= 5, f"{o.id}: side {axis}={bound:.2f} seen by {n} points"


# --- scanner ----------------------------------------------------------------------------------


def test_scan_is_deterministic_in_seed():
    sc = make_workshop(5)
    T = stations_for(sc, 1, seed=5)[0]
    a, b, c = scan(sc, T, COARSE, seed=1), scan(sc, T, COARSE, seed=1), scan(sc, T, COARSE, seed=2)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.intensity, b.intensity)
    assert np.array_equal(a.object_index, b.object_index)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


def test_scan_recovers_a_box_face_distance_within_3_sigma():
    # box front face at world x = 6; scanner at (1, 0.3, 0.2) yawed 0.1 rad: face 5 m ahead
    sc = scene_of([box_object("box", (1.0, 3.0, 3.0), (6.5, 0.3, 0.2))])
    noise = Noise(outlier_fraction=0.0)
    s = scan(sc, station(1.0, 0.3, 0.2, yaw=0.1), noise=noise, seed=3)
    face = to_world(s)[s.object_index == 0]
    assert len(face) > 1000
    r = np.linalg.norm(s.points[s.object_index == 0], axis=1)
    sigma = noise.range_sigma + noise.range_sigma_per_m * r
    err = face[:, 0] - 6.0
    assert np.mean(np.abs(err) <= 3 * sigma) > 0.99
    assert abs(err.mean()) < 3 * sigma.mean() / np.sqrt(len(err))  # unbiased
    assert np.std(err) == pytest.approx(np.mean(sigma), rel=0.15)


def test_point_density_falls_with_range():
    s = scan(scene_of(structure=[FLOOR]), station(z=1.5), COARSE, Noise.ideal())
    rho = np.linalg.norm(s.points[:, :2], axis=1)
    near = ((rho > 1.5) & (rho < 2.0)).sum() / (np.pi * (2.0**2 - 1.5**2))
    far = ((rho > 4.5) & (rho < 5.0)).sum() / (np.pi * (5.0**2 - 4.5**2))
    assert near > 5 * far > 0  # about h/r^3: (r 2.3 -> 4.9 m) is ~9x at constant angular step


def test_an_object_behind_another_is_shadowed():
    back = box_object("back", (1.0, 2.0, 2.0), (8.5, 0, 0))
    front = box_object("front", (0.5, 1.0, 1.0), (4.25, 0, 0))
    alone = scan(scene_of([back]), station(), COARSE, Noise.ideal())
    both = scan(scene_of([back, front]), station(), COARSE, Noise.ideal())
    n_alone, n_both = (alone.object_index == 0).sum(), (both.object_index == 0).sum()
    assert n_alone > 200 and n_both < 0.7 * n_alone and (both.object_index == 1).sum() > 0


def test_outlier_fraction_roughly_matches():
    sc = make_workshop(6)
    T = stations_for(sc, 1, seed=6)[0]
    tls = COARSE
    s = scan(sc, T, tls, Noise(outlier_fraction=0.02), seed=0)
    n_out = (s.object_index == OUTLIER).sum()
    assert n_out / (len(s.points) - n_out) == pytest.approx(0.02, rel=0.05)
    r = np.linalg.norm(s.points[s.object_index == OUTLIER], axis=1)
    assert r.min() >= tls.min_range and r.max() <= tls.max_range


def test_grazing_dropout_drops_points_at_high_incidence():
    def incidence(s):  # floor normal is +z, sensor axes are world axes here
        return np.degrees(np.arccos(np.abs(s.points[:, 2]) / np.linalg.norm(s.points, axis=1)))

    sc, T = scene_of(structure=[FLOOR]), station(z=1.5)
    ideal = incidence(scan(sc, T, COARSE, Noise.ideal()))
    drop = incidence(scan(sc, T, COARSE, Noise(0, 0, 82.0, 70.0, 0.0, 0.0)))
    assert (ideal > 82).sum() > 1000 and drop.max() <= 82.0
    band = lambda a: ((a > 70) & (a < 82)).sum()  # noqa: E731
    assert 0.2 * band(ideal) < band(drop) < 0.8 * band(ideal)
    assert (drop < 69.9).sum() == (ideal < 69.9).sum()


def test_mixed_pixels_appear_at_silhouettes_only():
    wall, front = (
        box_object("wall", (0.2, 20, 10), (8.1, 0, 0)),
        box_object("front", (0.5, 1, 1), (4.25, 0, 0)),
    )
    noise = Noise(0, 0, 90.0, 90.0, mixed_pixel_fraction=1.0, outlier_fraction=0.0)
    plain = scan(scene_of([wall]), station(), COARSE, noise)
    assert (plain.object_index == MIXED).sum() == 0  # a flat wall has no depth discontinuity
    s = scan(scene_of([wall, front]), station(), COARSE, noise)
    mixed = s.points[s.object_index == MIXED]
    assert len(mixed) > 20
    assert np.all((mixed[:, 0] >= 4.0 - 1e-6) & (mixed[:, 0] <= 8.0 + 1e-6))  # between the two surfaces
    slope = np.abs(mixed[:, 1:]).max(1) / mixed[:, 0]  # the front face's outline is at slope 0.5 / 4
    assert np.all(np.abs(slope - 0.125) < 0.02)


def test_scan_speed_and_outputs_are_finite(request, capsys):
    """One default-resolution station in a 12 x 8 m workshop with 5 objects; reports rays/s."""
    sc = make_workshop(0)
    T = stations_for(sc, 1, seed=0)[0]
    scan(scene_of([FLOOR]), T, COARSE)  # warm up open3d
    t0 = time.perf_counter()
    s = scan(sc, T, seed=0)
    dt = time.perf_counter() - t0
    n = len(s.points)
    assert s.rays == 1440 * 561 and s.points.dtype == np.float64 and s.points.shape == (n, 3)
    assert s.intensity.dtype == np.float32 and s.intensity.shape == (n,) and s.object_index.dtype == np.int32
    assert np.all(np.isfinite(s.points)) and np.all(np.isfinite(s.intensity))
    assert s.intensity.min() >= 0 and s.intensity.max() <= 1
    assert set(np.unique(s.object_index)) <= {MIXED, OUTLIER, STRUCTURE, *range(len(sc.objects))}
    assert np.all(np.linalg.norm(s.points[s.object_index >= STRUCTURE], axis=1) >= TLS().min_range - 0.05)
    rate = s.rays / dt
    request.node.user_properties.append(("rays_per_second", rate))
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        with capsys.disabled():
            reporter.write_line(
                f"\n[synth] {s.rays} rays in {dt:.2f} s = {rate / 1e6:.2f} M rays/s, {n} points"
            )
    assert rate > 2e5
    assert scan(sc, T, noise=Noise(intensity=False)).intensity is None
