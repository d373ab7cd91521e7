"""register: given poses, ICP, TLS global registration and kiss-icp, against known answers.

Synthetic scans come from dtpipe.synth (a 10 x 7 m workshop, a virtual TLS at 0.5 degrees); the real
pair is PCL's room_scan1/2 in ../shared/data (skipped when that folder is absent).
"""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest

from dtpipe import progress, registry
from dtpipe.artifacts import Collection, PointCloud
from dtpipe.config import validated
from dtpipe.errors import BadInput, ConfigError
from dtpipe.synth.scanner import TLS, scan
from dtpipe.synth.scene import make_workshop, stations_for
from dtpipe.synth.shapes import pose

LOGGER = "dtpipe.stages"  # register and its algorithms (dtpipe.stages.registration)


def register(scans, **params) -> PointCloud:
    st = registry.get("register")
    return st.run((Collection.of(list(scans), PointCloud),), validated(st.config, params))


def cloud(points, name, pose=None, source="unknown", intensity=None) -> PointCloud:
    """A scan with one scanner at its frame's origin."""
    return PointCloud(
        points=points,
        intensity=intensity,
        sensors=np.eye(4)[None],
        sensor_names=(name,),
        pose=np.eye(4) if pose is None else pose,
        pose_source=source,
        name=name,
    )


def error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of a (4, 4) estimate."""
    D = np.linalg.inv(truth) @ estimate
    angle = math.degrees(math.acos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return angle, float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


def estimated(merged: PointCloud, name: str) -> np.ndarray:
    return np.array(merged.meta["registration"]["poses"][name])


def relative(merged: PointCloud, a: str, b: str) -> np.ndarray:
    """b's estimated pose in a's frame."""
    return np.linalg.inv(estimated(merged, a)) @ estimated(merged, b)


def perturbation(shift: float, degrees: float) -> np.ndarray:
    T = pose(math.radians(degrees), pitch=math.radians(degrees) / 3)
    T[:3, 3] = shift * np.array([0.6, -0.8, 0.0])
    return T


@pytest.fixture(scope="module")
def workshop():
    """Truth poses (k, 4, 4) and 4 station scans in their own sensor frames, with no pose given."""
    scene = make_workshop(3, n_objects=5, size=(10.0, 7.0))
    truth = stations_for(scene, 4, seed=3)
    tls = TLS(h_res_deg=0.5, v_res_deg=0.5)
    scans = []
    for i, T in enumerate(truth):
        s = scan(scene, T, tls, seed=i)
        scans.append(cloud(s.points, f"station_{i + 1}", intensity=s.intensity))
    return scene, truth, scans


@pytest.fixture(scope="module")
def registered(workshop):
    _, _, scans = workshop
    return register(scans, method="tls")


# ---- tls


def test_tls_recovers_the_real_room_pair_without_a_guess(shared_data, caplog, capsys):
    from dtpipe.io import read_scans

    folder = shared_data / "scans" / "pcl_room_laser_pair"
    scans = [cloud(read_scans(folder / f"room_scan{k}.pcd")[0].points, f"room_scan{k}") for k in (1, 2)]
    with caplog.at_level(logging.INFO, logger=LOGGER):
        merged = register(scans, method="tls")
    T = relative(merged, "room_scan1", "room_scan2")
    yaw = math.degrees(math.atan2(T[1, 0], T[0, 0]))
    assert abs(yaw - 40.8) < 2.0 and abs(np.linalg.norm(T[:3, 3]) - 1.98) < 0.15  # MANIFEST: 40.8 deg, 1.98 m
    (pair,) = merged.meta["registration"]["pairs"]
    assert pair["used"] and pair["fitness"] > 0.6 and pair["rmse"] < 0.1
    assert any(
        r.getMessage().startswith(f"room_scan1 <- room_scan2: fitness {pair['fitness']:.2f}, RMSE ")
        for r in caplog.records
    )
    assert capsys.readouterr() == ("", "")


def test_tls_recovers_synthetic_station_poses_without_any_guess(workshop, registered):
    _, truth, scans = workshop
    assert registered.meta["registration"]["method"] == "tls"
    np.testing.assert_allclose(estimated(registered, "station_1"), np.eye(4), atol=1e-12)  # world: station 1
    for i, s in enumerate(scans[1:], 1):
        angle, shift = error(relative(registered, "station_1", s.name), np.linalg.inv(truth[0]) @ truth[i])
        assert angle < 0.2 and shift < 0.02, f"{s.name}: {angle:.3f} deg, {shift * 1000:.1f} mm"


def _thinned(c: PointCloud, voxel: float) -> PointCloud:
    """The first point per `voxel` cube, as ingest.voxel keeps them: surfaces thinned, strays kept."""
    from dtpipe.stages._grid import voxel_index

    _, cell = voxel_index(c.points.astype(np.float64), voxel)
    return c.select(np.sort(np.unique(cell, return_index=True)[1]))


@pytest.mark.slow
def test_tls_registers_scans_thinned_while_read(workshop):
    """Thinned at 6 cm as ingest.voxel thins, lone strays weigh as much as whole surface patches
    near the scanner; registration builds its grids from returns that have company."""
    _, truth, scans = workshop
    thin = [_thinned(s, 0.06) for s in scans]
    assert sum(map(len, thin)) < 0.6 * sum(map(len, scans))
    merged = register(thin, method="tls")
    for i, s in enumerate(thin[1:], 1):
        angle, shift = error(relative(merged, "station_1", s.name), np.linalg.inv(truth[0]) @ truth[i])
        assert angle < 0.2 and shift < 0.02, f"{s.name}: {angle:.3f} deg, {shift * 1000:.1f} mm"


def test_lone_returns_count_only_where_the_scan_is_dense():
    from dtpipe.stages.registration.scans import company as _held

    rng = np.random.default_rng(0)
    near = np.c_[rng.uniform(0, 4, (80000, 2)), np.full(80000, 1.0)]  # a dense patch 1-5.7 m away
    far = np.c_[rng.uniform(20, 24, (300, 2)), np.full(300, 1.0)]  # a sparse one 20-24 m away
    strays = rng.uniform(0.5, 2.5, (100, 3)) + [0, 0, 1.5]  # lone returns in the near free space
    pts = np.vstack([near, far, strays])
    held = _held(pts, np.zeros(3), 0.05)
    assert held[:80000].mean() > 0.99 and held[80000:80300].all() and held[80300:].mean() < 0.1
    assert _held(far, None, 0.05).all()  # no scanner, mostly lone: every point counts


def test_tls_output_contract(workshop, registered):
    _, _, scans = workshop
    assert len(registered) == sum(len(s) for s in scans)
    assert registered.sensor_names == tuple(s.name for s in scans)
    counts = np.bincount(registered.sensor_index, minlength=len(scans))
    np.testing.assert_array_equal(counts, [len(s) for s in scans])
    np.testing.assert_array_equal(registered.intensity, np.concatenate([s.intensity for s in scans]))
    report = registered.meta["registration"]
    for k, s in enumerate(scans):  # sensors carry each station's estimated pose (the FrameTransforms)
        np.testing.assert_allclose(registered.sensors[k], estimated(registered, s.name))
        first = int(np.flatnonzero(registered.sensor_index == k)[0])
        T = estimated(registered, s.name)
        np.testing.assert_allclose(registered.points[first], s.points[0] @ T[:3, :3].T + T[:3, 3], atol=1e-4)
    assert len(report["pairs"]) == 6 and report["dropped"] == []
    assert all(set(p) >= {"a", "b", "fitness", "rmse", "used"} for p in report["pairs"])
    assert sum(p["used"] for p in report["pairs"]) >= 3  # at least a spanning tree
    assert json.loads(json.dumps(registered.meta)) == registered.meta


@pytest.mark.slow
def test_tls_is_deterministic(workshop, registered):
    _, _, scans = workshop
    again = register(scans, method="tls")
    np.testing.assert_array_equal(again.points, registered.points)
    np.testing.assert_array_equal(again.sensors, registered.sensors)
    assert again.meta == registered.meta


@pytest.mark.slow
def test_a_scan_that_overlaps_nothing_fails_naming_it_or_is_dropped(workshop, caplog):
    _, _, scans = workshop
    rng = np.random.default_rng(0)
    blob = cloud(rng.normal(size=(3000, 3)) * 0.5 + [60.0, 40.0, 0.0], "blob")
    with pytest.raises(
        BadInput, match=r"^blob: cannot be registered: fitness 0\.\d\d against every other scan"
    ):
        register([scans[0], blob, scans[3]], method="tls")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        merged = register([scans[0], blob, scans[3]], method="tls", on_failure="drop")
    assert merged.meta["registration"]["dropped"] == ["blob"]
    assert len(merged) == len(scans[0]) + len(scans[3]) and merged.sensor_names == ("station_1", "station_4")
    assert any(r.levelname == "WARNING" and r.getMessage().startswith("blob dropped") for r in caplog.records)


# ---- given poses: none, icp


def test_none_uses_file_poses_and_the_pipeline_poses_override_them():
    T = pose(math.radians(90), t=(10.0, 0.0, 0.0))
    a = cloud([[1.0, 0, 0]], "a")
    b = cloud([[1.0, 0, 0]], "b", pose=T, source="file")
    c = cloud([[1.0, 0, 0]], "c", pose=T, source="file")
    merged = register(
        [a, b, c], method="none", poses={"b": [0, 5.0, 0, 180.0], "c": np.eye(4).ravel().tolist()}
    )
    np.testing.assert_allclose(merged.points, [[1, 0, 0], [-1, 5, 0], [1, 0, 0]], atol=1e-6)
    auto = register([b, c], refine=False)  # every pose known and no refinement: auto uses them as they are
    assert auto.meta["registration"]["method"] == "none"
    np.testing.assert_allclose(auto.points, [[10, 1, 0], [10, 1, 0]], atol=1e-6)
    np.testing.assert_allclose(auto.sensors[1], T)


def test_icp_refines_perturbed_poses_to_a_centimetre(workshop):
    _, truth, scans = workshop
    truth_2 = np.linalg.inv(truth[0]) @ truth[1]
    guess = truth_2 @ perturbation(0.10, 3.0)
    assert error(guess, truth_2)[0] > 3.0
    a = scans[0].replace(pose_source="file")
    b = scans[1].replace(pose=guess, pose_source="file")
    notes: list[tuple[float, str]] = []
    with progress.reporting(lambda f, note: notes.append((f, note))):
        merged = register([a, b])  # auto: every pose is known, so refine them by ICP
    assert merged.meta["registration"]["method"] == "icp"
    angle, shift = error(estimated(merged, b.name), truth_2)
    assert angle < 0.1 and shift < 0.01, f"{angle:.3f} deg, {shift * 1000:.1f} mm"
    assert notes and notes[-1][0] == 1.0


def test_icp_places_a_scan_that_overlaps_a_later_one_more_than_those_before_it():
    """An 18 m hall walked in three stations: a (x 0-10 m) and b (x 8-18 m) share 2 m, a fifth
    of b, below min_fitness; c (x 4-14 m) overlaps both. Given in the order a, b, c, b waits
    until c is placed, then goes onto both."""
    rng = np.random.default_rng(4)
    g = np.stack(np.meshgrid(np.arange(0, 18, 0.05), np.arange(0, 3, 0.05)), -1).reshape(-1, 2)
    hall = [np.c_[g[:, 0], g[:, 1] + 0.5, np.zeros(len(g))]]  # floor
    hall += [np.c_[g[:, 0], np.full(len(g), y), g[:, 1]] for y in (0.5, 3.5)]  # walls
    for x0 in np.arange(0.5, 17.0, 1.5):  # machines along the hall
        size = rng.uniform(0.3, 0.9, 3)
        box = rng.uniform(0, 1, (800, 3)) * size
        box[np.arange(800), rng.integers(0, 3, 800)] = 0.0  # on its faces
        hall.append(box + [x0, rng.uniform(0.8, 2.5), 0.0])
    world = np.concatenate(hall)
    crops = {"a": (0, 10), "b": (8, 18), "c": (4, 14)}
    truth_b = pose(math.radians(0.5), t=(0.03, -0.02, 0.0))  # b's file pose is 3 cm off
    scans = []
    for name, (lo, hi) in crops.items():
        pts = world[(world[:, 0] >= lo) & (world[:, 0] <= hi)]
        T = truth_b if name == "b" else np.eye(4)
        scans.append(cloud(pts, name, pose=T, source="file"))
    merged = register(scans, method="icp", refine=False)
    assert sorted(merged.meta["registration"]["poses"]) == ["a", "b", "c"]
    angle, shift = error(estimated(merged, "b"), np.eye(4))
    assert angle < 0.1 and shift < 0.01, f"{angle:.3f} deg, {shift * 1000:.1f} mm"


def test_icp_fails_on_a_scan_it_cannot_align_and_on_degenerate_geometry(workshop):
    _, _, scans = workshop
    far = scans[1].replace(pose=pose(t=(80.0, 0.0, 0.0)), pose_source="file")
    with pytest.raises(
        BadInput, match=r"^station_2: cannot be registered: fitness 0\.00 against the scans before it"
    ):
        register([scans[0], far], method="icp")
    g = np.stack(np.meshgrid(np.arange(0, 10, 0.05), np.arange(0, 10, 0.05)), -1).reshape(-1, 2)
    floor = np.c_[g, np.zeros(len(g))]
    with pytest.raises(BadInput, match=r"^b: cannot be registered: ICP .* diverged: degenerate geometry"):
        register([cloud(floor, "a"), cloud(floor + [0.02, 0.03, 0.01], "b")], method="icp")


# ---- kiss-icp


def test_kiss_icp_tracks_a_short_sequence(workshop):
    """Ten frames 0.25 m and 2 degrees apart. Measured: at most 0.45 degrees and 1 cm from the truth
    (kiss-icp's point-to-point steps drift about 0.05 degrees a frame here); the bound is twice that."""
    scene, _, _ = workshop
    path = [pose(math.radians(10 + 2 * k), t=(-1.5 + 0.25 * k, -2.8 + 0.03 * k, 1.5)) for k in range(10)]
    tls = TLS(h_res_deg=0.5, v_res_deg=0.5, max_range=30.0)
    frames = [cloud(scan(scene, T, tls, seed=k).points, f"frame_{k:02d}") for k, T in enumerate(path)]
    merged = register(frames, sequence_above=9, kiss_voxel_size=0.1, kiss_max_range=30.0)  # auto: a sequence
    report = merged.meta["registration"]
    assert report["method"] == "kiss-icp" and len(report["pairs"]) == 9
    assert all(p["used"] and p["fitness"] > 0.8 for p in report["pairs"])
    for k, f in enumerate(frames[1:], 1):
        angle, shift = error(relative(merged, "frame_00", f.name), np.linalg.inv(path[0]) @ path[k])
        assert angle < 1.0 and shift < 0.05, f"{f.name}: {angle:.3f} deg, {shift * 1000:.1f} mm"


@pytest.mark.slow
def test_kiss_icp_with_its_default_voxel_tracks_mobile_lidar_frames_indoors(workshop):
    """Forty deskewed frames of the 32-beam mobile LiDAR walked through the workshop, registered
    with kiss-icp's defaults. The map voxel comes from the frames' ranges (1 % of the 95th
    percentile); kiss-icp's own max_range / 100 (1 m) loses the track entirely (errors of 150
    degrees). Measured: 1.1 degrees and 7 cm at worst over the 5.6 m walked, growing with the
    distance: kiss-icp's point-to-point steps drift on these sparse planes. The bounds guard the
    track, with a margin over that drift."""
    from dtpipe.synth.lidar import deskew, sweep, walk_path

    scene, _, _ = workshop
    path = walk_path(scene, 0)
    frames = [deskew(f, path) for f in sweep(scene, path, seed=0, frames=40)]
    clouds = [cloud(f.points, f"frame_{k:02d}") for k, f in enumerate(frames)]
    merged = register(clouds)  # auto: more than 10 unposed scans are a sequence
    assert merged.meta["registration"]["method"] == "kiss-icp"
    for k, f in enumerate(frames[1:], 1):
        angle, shift = error(
            relative(merged, "frame_00", f"frame_{k:02d}"), np.linalg.inv(frames[0].pose) @ f.pose
        )
        assert angle < 2.0 and shift < 0.12, f"frame {k}: {angle:.3f} deg, {shift * 1000:.1f} mm"


# ---- config and bad input


def test_auto_takes_a_recordings_frames_however_few_for_a_sequence():
    from dtpipe.stages.register import Config, _resolve

    frames = [cloud(np.zeros((10, 3)), f"walk_{k:06d}").replace(meta={"time": 0.1 * k}) for k in range(3)]
    stations = [cloud(np.zeros((10, 3)), f"station_{k}") for k in range(3)]
    assert _resolve(Config(), frames) == "kiss-icp" and _resolve(Config(), stations) == "tls"
    assert _resolve(Config(), frames[:1]) == "tls"  # one frame is no sequence
    assert _resolve(Config(sequence_above=2), stations) == "kiss-icp"


def test_pipeline_poses_are_checked_in_the_config():
    config = registry.get("register").config
    with pytest.raises(ConfigError, match=r"poses\.station_2.*expected 16 numbers .* or 4 .*got 3"):
        validated(config, {"poses": {"station_2": [1, 2, 3]}})
    with pytest.raises(ConfigError, match=r"poses\.s.*rigid transform"):
        validated(config, {"poses": {"s": [2.0] * 16}})
    with pytest.raises(ConfigError, match="did you mean 'kiss-icp'"):
        validated(config, {"method": "kiss"})
    with pytest.raises(BadInput, match=r"^register\.poses: no scan named 'statoin_2'"):
        register([cloud([[0.0, 0, 0]], "station_2")], method="none", poses={"statoin_2": [0, 0, 0, 0]})


def test_bad_input_is_named():
    with pytest.raises(BadInput, match="no scans to register"):
        registry.get("register").run((Collection.of([], PointCloud),), registry.get("register").config())
    few = cloud(np.zeros((20, 3)), "few")
    with pytest.raises(BadInput, match=r"^few: 20 points, too few to register \(expected >= 100\)"):
        register([cloud(np.ones((500, 3)), "many"), few], method="tls")
