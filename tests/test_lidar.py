"""Contract tests for dtpipe.synth.lidar: the moving spinning LiDAR, its trajectory and walking path."""

from __future__ import annotations

import time

import numpy as np
import pytest
from synth_helpers import box_object, footprint_boundary, scene_of, to_world

from dtpipe.synth.lidar import MobileLidar, Trajectory, deskew, sweep, walk_path
from dtpipe.synth.scanner import MIXED, OUTLIER, STRUCTURE, TLS, Noise, scan
from dtpipe.synth.scene import Scene, SceneObject, make_workshop

COARSE = MobileLidar(rings=16, v_fov_deg=(-15.0, 15.0), h_res_deg=1.0)  # 16 x 360 rays a frame


# --- helpers ----------------------------------------------------------------------------------


def room(half=6.0) -> tuple[SceneObject, ...]:
    """Floor and four walls around [-half, half]^2, 7 m high: every ray of a +-22.5 degree fov hits."""
    t, h = 0.2, 14.0
    return (
        box_object("floor", (2 * half + 1, 2 * half + 1, t), (0, 0, -t / 2)),
        box_object("wall_xmin", (t, 2 * half + 1, h), (-half - t / 2, 0, 0)),
        box_object("wall_xmax", (t, 2 * half + 1, h), (half + t / 2, 0, 0)),
        box_object("wall_ymin", (2 * half + 1, t, h), (0, -half - t / 2, 0)),
        box_object("wall_ymax", (2 * half + 1, t, h), (0, half + t / 2, 0)),
    )


def yaw_of(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


STRAIGHT = Trajectory(np.array([[-2.0, 0.0, 1.0], [1.0, 0.0, 1.0]]), speed=1.5)  # 3 m in 2 s


# --- trajectory and frames ----------------------------------------------------------------------


def test_sweep_is_deterministic_in_seed():
    sc = scene_of([box_object("crate", (1, 1, 1), (3, 1, 0.5))], room())
    a, b = sweep(sc, STRAIGHT, COARSE, seed=1, frames=3), sweep(sc, STRAIGHT, COARSE, seed=1, frames=3)
    for fa, fb in zip(a, b, strict=True):
        for name in ("points", "intensity", "object_index", "time", "pose"):
            assert np.array_equal(getattr(fa, name), getattr(fb, name)), name
    c = sweep(sc, STRAIGHT, COARSE, seed=2, frames=3)
    assert all(fa.points.shape != fc.points.shape or not np.array_equal(fa.points, fc.points)
               for fa, fc in zip(a, c, strict=True))  # fmt: skip
    # frames draw their own seeds: frame k does not depend on how many frames were asked for
    assert np.array_equal(sweep(sc, STRAIGHT, COARSE, seed=1, frames=2)[1].points, a[1].points)
    assert not np.array_equal(a[0].points[:100], a[1].points[:100])


@pytest.mark.parametrize("hz", [10.0, 20.0])
def test_frame_count_and_poses_follow_the_trajectory(hz):
    lidar = MobileLidar(rings=4, v_fov_deg=(-10.0, 10.0), h_res_deg=2.0, rotation_hz=hz)
    sc = scene_of(structure=room())
    frames = sweep(sc, STRAIGHT, lidar, Noise.ideal())
    assert STRAIGHT.duration == pytest.approx(2.0)
    assert len(frames) == round(2.0 * hz)
    for k, f in enumerate(frames):
        t0 = k / hz
        np.testing.assert_allclose(f.pose, STRAIGHT.pose(t0), atol=1e-12)
        np.testing.assert_allclose(f.pose[:3, 3], [-2.0 + 1.5 * t0, 0.0, 1.0], atol=1e-12)
        assert yaw_of(f.pose) == pytest.approx(0.0, abs=1e-12)
        assert f.rays == 4 * 180 and len(f.time) == len(f.points)
        assert f.time.min() >= t0 - 1e-12 and f.time.max() < (k + 1) / hz


def test_trajectory_pose_interpolates_and_turns_with_the_path():
    tr = Trajectory([[0, 0, 1.0], [2, 0, 1.0], [2, 0, 1.0], [2, 3, 2.0]], speed=2.0)
    assert tr.length == pytest.approx(2 + np.sqrt(10))
    P = tr.poses([0.0, 0.5, 1.0 + 0.25 * np.sqrt(10) / 2, 99.0, -1.0])
    np.testing.assert_allclose(P[:, :3, 3], [[0, 0, 1], [1, 0, 1], [2, 0.75, 1.25], [2, 3, 2], [0, 0, 1]])
    np.testing.assert_allclose([yaw_of(T) for T in P], [0, 0, np.pi / 2, np.pi / 2, 0], atol=1e-12)
    for T in P:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[:3, 2], [0, 0, 1])
    assert tr.waypoints.flags.writeable is False
    standing = Trajectory([[1.0, 2.0, 3.0]])
    assert standing.duration == 0 and np.allclose(standing.pose(5.0)[:3, 3], [1, 2, 3])


def test_rings_and_elevations_match_the_sensor():
    sc = scene_of(structure=room())
    for lidar in (COARSE, MobileLidar(h_res_deg=1.0)):
        f = sweep(sc, STRAIGHT, lidar, Noise.ideal(), frames=1)[0]
        assert len(f.points) == f.rays == lidar.rings * lidar.cols  # a closed room: every ray hits
        el = np.degrees(np.arctan2(f.points[:, 2], np.linalg.norm(f.points[:, :2], axis=1)))
        lo, hi = lidar.v_fov_deg
        assert el.min() >= lo - 1e-4 and el.max() <= hi + 1e-4
        rings = np.unique(np.round(el, 3))
        assert len(rings) == lidar.rings
        np.testing.assert_allclose(rings, np.linspace(lo, hi, lidar.rings), atol=1e-3)
        az = np.degrees(np.arctan2(f.points[:, 1], f.points[:, 0])) % 360
        assert len(np.unique(np.round(az, 2) % 360)) == lidar.cols


# --- the noise model on a standing sensor -------------------------------------------------------


def standing_tls(lidar: MobileLidar) -> TLS:
    lo, hi = lidar.v_fov_deg
    return TLS(h_res_deg=360 / lidar.cols, v_res_deg=(hi - lo) / (lidar.rings - 1), v_fov_deg=(lo, hi),
               min_range=lidar.min_range, max_range=lidar.max_range)  # fmt: skip


def test_a_standing_frame_is_what_the_tls_grid_sees():
    # box face at world x = 6; sensor at (1, 0.3, 0.2) yawed 0.1 rad: face 5 m ahead
    sc = scene_of([box_object("box", (1.0, 3.0, 3.0), (6.5, 0.3, 0.2))], [room(10)[0]])
    T = np.array([[np.cos(0.1), -np.sin(0.1), 0, 1.0], [np.sin(0.1), np.cos(0.1), 0, 0.3], [0, 0, 1, 0.2],
                  [0, 0, 0, 1]])  # fmt: skip
    tr = Trajectory([T[:3, 3], T[:3, 3] + [np.cos(0.1), np.sin(0.1), 0]], speed=0.0)
    frames = sweep(sc, tr, COARSE, Noise.ideal(), frames=2)
    ref = scan(sc, T, standing_tls(COARSE), Noise.ideal())
    for f in frames:
        np.testing.assert_allclose(f.pose, T, atol=1e-12)
        assert np.array_equal(f.object_index, ref.object_index)
        np.testing.assert_allclose(f.points, ref.points, atol=1e-5)
        face = to_world(f)[f.object_index == 0]
        assert len(face) > 100 and np.abs(face[:, 0] - 6.0).max() < 1e-4


def test_mixed_pixels_wrap_around_azimuth_zero():
    # a tall plate whose right edge sits between column 359 (-1 degree) and column 0 (0 degrees)
    wall = box_object("wall", (0.2, 20, 20), (8.1, 0, 0))
    plate = box_object("plate", (0.2, 1.02, 20), (4.1, 0.49, 0))
    noise = Noise(0, 0, 90.0, 90.0, mixed_pixel_fraction=1.0, outlier_fraction=0.0)
    sc, tr = scene_of([wall, plate]), Trajectory([[0.0, 0.0, 0.0]])
    f = sweep(sc, tr, COARSE, noise, frames=1)[0]
    ref = scan(sc, np.eye(4), standing_tls(COARSE), noise)
    assert np.array_equal(f.object_index, ref.object_index)
    plain = f.object_index != MIXED
    np.testing.assert_allclose(f.points[plain], ref.points[plain], atol=1e-5)
    mixed = f.points[f.object_index == MIXED]
    az = np.degrees(np.arctan2(mixed[:, 1], mixed[:, 0]))
    seam = np.abs(az + 0.5) < 0.6  # columns 359 and 0
    assert seam.sum() >= 2 * COARSE.rings - 2  # both sides of the seam, on (nearly) every ring
    assert np.all((mixed[:, 0] >= 4.0 - 1e-6) & (mixed[:, 0] <= 8.0 + 1e-6))


def test_frame_outputs_and_noise_codes():
    sc = make_workshop(7)
    tr = walk_path(sc, seed=7)
    lidar = MobileLidar(h_res_deg=0.7)
    f = sweep(sc, tr, lidar, Noise(outlier_fraction=0.02), seed=3, frames=12)[-1]
    n = len(f.points)
    assert f.rays == 32 * 514 and f.points.dtype == np.float64 and f.points.shape == (n, 3)
    assert f.intensity.dtype == np.float32 and f.object_index.dtype == np.int32 and f.time.dtype == np.float64
    assert np.all(np.isfinite(f.points)) and 0 <= f.intensity.min() and f.intensity.max() <= 1
    assert 1.1 <= f.time.min() and f.time.max() < 1.2
    codes = set(np.unique(f.object_index))
    assert codes <= {MIXED, OUTLIER, STRUCTURE, *range(len(sc.objects))} and {MIXED, OUTLIER} <= codes
    assert len(codes & set(range(len(sc.objects)))) >= 2
    n_out = (f.object_index == OUTLIER).sum()
    assert n_out / (n - n_out) == pytest.approx(0.02, rel=0.05)
    r = np.linalg.norm(f.points, axis=1)
    assert r[f.object_index != OUTLIER].min() >= lidar.min_range - 0.05
    assert sweep(sc, tr, lidar, Noise(intensity=False), frames=1)[0].intensity is None


# --- motion distortion --------------------------------------------------------------------------


@pytest.mark.parametrize("k", [0, 2])
def test_raw_frames_are_motion_distorted_and_deskew_fixes_them(k):
    speed, hz = 10.0, 10.0
    sc = scene_of([box_object("wall", (0.2, 40, 20), (12.1, 0, 0))])  # wall face at x = 12
    tr = Trajectory([[0.0, 0.0, 1.0], [50.0, 0.0, 1.0]], speed=speed)
    lidar = MobileLidar(rings=8, v_fov_deg=(-10.0, 10.0), h_res_deg=1.0, rotation_hz=hz)
    f = sweep(sc, tr, lidar, Noise.ideal(), frames=k + 1)[k]
    t0 = k / hz
    np.testing.assert_allclose(f.pose[:3, 3], [speed * t0, 0, 1], atol=1e-12)
    wall = f.object_index == 0
    raw = to_world(f)[wall]
    lag = f.time[wall] - t0
    # without per-column correction the wall moves towards the sensor by how far it travelled since t0
    np.testing.assert_allclose(12.0 - raw[:, 0], speed * lag, atol=1e-4)
    last = lag == lag.max()
    assert lag.max() == pytest.approx((lidar.cols - 1) / (lidar.cols * hz))
    assert last.sum() == lidar.rings
    assert 12.0 - raw[last, 0] == pytest.approx(np.full(lidar.rings, speed / hz), rel=0.01)
    first = lag == 0
    assert first.sum() == lidar.rings and np.abs(raw[first, 0] - 12.0).max() < 1e-4
    # per-point poses put it back
    fixed = deskew(f, tr)
    assert np.array_equal(fixed.pose, f.pose) and np.array_equal(fixed.time, f.time)
    assert np.abs(to_world(fixed)[wall, 0] - 12.0).max() < 1e-4
    P = tr.poses(f.time[wall])
    world = np.einsum("nab,nb->na", P[:, :3, :3], f.points[wall]) + P[:, :3, 3]
    assert np.abs(world[:, 0] - 12.0).max() < 1e-4


def test_turning_distorts_by_the_yaw_swept_and_deskew_fixes_it():
    # a tight 90 degree corner taken fast: the heading changes by 0.8 rad within the frame
    arc = np.linspace(0, np.pi / 2, 60)
    tr = Trajectory(np.column_stack([np.sin(arc), 1 - np.cos(arc), np.ones_like(arc)]), speed=8.0)
    sc = scene_of(structure=room())
    lidar = MobileLidar(rings=8, v_fov_deg=(-10.0, 10.0), h_res_deg=1.0)
    f = sweep(sc, tr, lidar, Noise.ideal(), frames=1)[0]
    end = tr.pose(f.time.max())
    assert abs(yaw_of(end) - yaw_of(f.pose)) > 0.5  # it turned by over 0.5 rad during the frame
    structure = f.object_index == STRUCTURE

    def off_the_room(p):  # neither on a wall's inner face (|x| or |y| = 6) nor on the floor (z = 0)
        return (np.min(np.abs(np.abs(p[:, :2]) - 6.0), axis=1) > 1e-3) & (np.abs(p[:, 2]) > 1e-3)

    assert not off_the_room(to_world(deskew(f, tr))[structure]).any()
    assert off_the_room(to_world(f)[structure]).mean() > 0.3


# --- walking path -------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_walk_path_keeps_clearance_and_stays_inside_the_room(seed):
    sc = make_workshop(seed, n_objects=5)
    tr = walk_path(sc, seed, height=1.8, clearance=0.8, wall_clearance=0.5)
    w = tr.waypoints
    assert np.array_equal(w[0], w[-1]) and np.all(w[:, 2] == 1.8) and tr.speed == pytest.approx(1.4)
    steps = np.linalg.norm(np.diff(w[:, :2], axis=0), axis=1)
    assert steps.max() <= 0.05 + 1e-9 and tr.length > 8.0
    # the whole polyline, densified, inside the room and clear of every footprint
    u = np.linspace(0, 1, 5, endpoint=False)
    dense = (w[:-1, None, :2] + u[None, :, None] * np.diff(w[:, :2], axis=0)[:, None]).reshape(-1, 2)
    assert np.all(dense > sc.bounds[0, :2] + 0.5 - 1e-9) and np.all(dense < sc.bounds[1, :2] - 0.5 + 1e-9)
    for o in sc.objects:
        d = np.linalg.norm(dense[:, None] - footprint_boundary(o)[None], axis=-1).min()
        assert d > 0.8, f"seed {seed}: path {d:.2f} m from {o.id}"
    assert np.array_equal(walk_path(sc, seed).waypoints, w)
    assert not np.array_equal(walk_path(sc, seed + 1).waypoints, w)


def test_sweeping_a_walk_path_gives_duration_times_rotation_frames():
    sc = make_workshop(3, n_objects=3)
    tr = walk_path(sc, 0, speed=4.0)
    lidar = MobileLidar(rings=4, v_fov_deg=(-5.0, 5.0), h_res_deg=4.0, rotation_hz=5.0)
    frames = sweep(sc, tr, lidar, Noise.ideal())
    assert len(frames) == int(np.floor(tr.duration * 5.0)) > 10
    for k in (0, len(frames) // 2, len(frames) - 1):
        assert np.allclose(frames[k].pose, tr.pose(k / 5.0))
        assert np.linalg.norm(tr.waypoints[:, :2] - frames[k].pose[:2, 3], axis=1).min() < 0.05


def test_walk_path_says_what_did_not_fit():
    crowded = Scene(
        (box_object("press", (10.0, 6.0, 2.0), (0, 0, 1.0)),),
        (),
        np.array([[-6.0, -4.0, 0.0], [6.0, 4.0, 4.0]]),
    )
    with pytest.raises(
        ValueError, match=r"no loop keeping 0.8 m from the 1 object footprints .* smaller clearance"
    ):
        walk_path(crowded, 0)
    tiny = Scene((), (), np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 3.0]]))
    with pytest.raises(ValueError, match="wall_clearance"):
        walk_path(tiny, 0)
    with pytest.raises(ValueError, match="clearance must be"):
        walk_path(crowded, 0, clearance=-1.0)


# --- configuration errors -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"rings": 0}, "rings"),
        ({"rings": 2.5}, "rings"),
        ({"v_fov_deg": (10.0, -10.0)}, "v_fov_deg"),
        ({"v_fov_deg": (-95.0, 10.0)}, "v_fov_deg"),
        ({"h_res_deg": 0.0}, "h_res_deg"),
        ({"rotation_hz": 0.0}, "rotation_hz"),
        ({"rotation_hz": float("nan")}, "rotation_hz"),
        ({"min_range": 5.0, "max_range": 1.0}, "min_range"),
    ],
)
def test_bad_lidar_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field) as e:
        MobileLidar(**kwargs)
    assert "got" in str(e.value)


def test_bad_trajectory_and_sweep_arguments_say_what_was_expected():
    with pytest.raises(ValueError, match=r"waypoints must be a finite \(k, 3\).*got shape \(3, 2\)"):
        Trajectory(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="speed must be .* got -1"):
        Trajectory(np.zeros((2, 3)), speed=-1.0)
    sc = scene_of(structure=room())
    with pytest.raises(ValueError, match="pass frames"):
        sweep(sc, Trajectory(np.zeros((2, 3)), speed=0.0), COARSE)
    with pytest.raises(ValueError, match="frames must be"):
        sweep(sc, STRAIGHT, COARSE, frames=-1)
    with pytest.raises(ValueError, match="nothing to scan"):
        sweep(scene_of(), STRAIGHT, COARSE, frames=1)
    with pytest.raises(ValueError, match="frame.time"):
        deskew(scan(sc, np.eye(4), TLS(h_res_deg=4, v_res_deg=4)), STRAIGHT)
    assert sweep(sc, STRAIGHT, COARSE, frames=0) == []


def test_sweep_speed(request, capsys):
    """20 default frames along a walk through a 5-object workshop; reports rays/s (no assert on it)."""
    sc = make_workshop(7)
    tr = walk_path(sc, 0)
    sweep(sc, tr, frames=1)  # warm up open3d
    t0 = time.perf_counter()
    frames = sweep(sc, tr, frames=20)
    dt = time.perf_counter() - t0
    rays = sum(f.rays for f in frames)
    assert rays == 20 * 32 * 1029
    rate = rays / dt
    request.node.user_properties.append(("rays_per_second", rate))
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        with capsys.disabled():
            reporter.write_line(f"\n[lidar] {rays} rays in {dt:.2f} s = {rate / 1e6:.2f} M rays/s")
