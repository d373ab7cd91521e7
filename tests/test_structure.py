"""Floors and walls to their full extent: blind spots and shadows filled, doors seen through kept,
junctions met; and a denoise radius that grows with range, so far surfaces survive cleaning."""

from __future__ import annotations

import numpy as np
import pytest

from dtpipe import registry
from dtpipe.artifacts import PointCloud
from dtpipe.config import validated
from dtpipe.stages import _planes

FLOOR = np.array([0.0, 0, 1, 0])  # z = 0, normal up into the room
WALL = np.array([-1.0, 0, 0, 3.0])  # x = 3, normal towards -x: the room is at x < 3


def floor_points(rng, holes=()) -> np.ndarray:
    """A 6 x 4 m floor (x -3..3, y -2..2) sampled every 2 cm, less `holes` [(centre, radius)]."""
    xy = rng.uniform([-3, -2], [3, 2], size=(60_000, 2))
    for c, r in holes:
        xy = xy[np.linalg.norm(xy - c, axis=1) > r]
    return np.c_[xy, rng.normal(0, 0.002, len(xy))]


def run(stage_type, cloud, **params):
    st = registry.get(stage_type)
    return st.run((cloud,), validated(st.config, params))


def test_a_floor_fills_its_blind_spots_and_stops_at_the_wall():
    rng = np.random.default_rng(0)
    # a blind disc under a tripod, and a shadow against the wall; the floor is seen only to x = 2.8
    pts = floor_points(rng, holes=[((-1.0, 0.0), 0.8), ((3.0, 1.0), 0.9)])
    pts = pts[pts[:, 0] < 2.8]
    wall = np.c_[np.full(3000, 3.0), rng.uniform([-2, 0], [2, 3], size=(3000, 2))]
    alone = _planes.extent(pts, FLOOR, [WALL], np.zeros((0, 3)), np.zeros((0, 3)), 0.05)
    assert alone["filled_m2"] < 5.85 * 4  # nothing says the floor goes on to x = 3 ...
    ext = _planes.extent(pts, FLOOR, [WALL], np.zeros((0, 3)), np.zeros((0, 3)), 0.05, touching=wall)
    assert ext["openings"] == 0
    assert ext["observed_m2"] < 24 - 2.0 - 1.0
    v, f = _planes.plane_mesh(ext)
    assert np.abs(v[:, 2]).max() < 1e-2  # flat, on the fitted plane
    assert v[:, 0].max() == pytest.approx(3.0, abs=1e-6)  # ... but the wall's foot: it reaches it, not beyond
    tri = v[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum() / 2
    assert area == pytest.approx(6 * 4 - 0.05 * 4, rel=0.03)  # to x = 3 and the observed edges elsewhere
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (normals[:, 2] > 0).all()  # facing up, into the room
    # both holes are covered: sample them
    from dtpipe.evaluate import distance_to_mesh

    probe = np.array([[-1.0, 0.0, 0.0], [-1.5, 0.3, 0], [2.9, 1.0, 0.0], [2.5, 0.6, 0]])
    assert distance_to_mesh(probe, v, f).max() < 1e-3


def test_a_door_the_scanners_saw_through_stays_open():
    rng = np.random.default_rng(1)
    # a wall x = 3, y -2..2, z 0..3, with a 1 x 2 m door at y 0..1 from the floor up
    yz = rng.uniform([-2, 0], [2, 3], size=(40_000, 2))
    door = (yz[:, 0] > 0) & (yz[:, 0] < 1) & (yz[:, 1] < 2)
    wall = np.c_[np.full((~door).sum(), 3.0), yz[~door]]
    # and a tripod's shadow in it, 1 x 1 m, that no ray passed
    shadow = (wall[:, 1] > -1.8) & (wall[:, 1] < -0.8) & (wall[:, 2] > 0.5) & (wall[:, 2] < 1.5)
    wall = wall[~shadow]
    station = np.array([0.0, 0.0, 1.5])
    outside = np.c_[rng.uniform(5, 8, 300), rng.uniform(0.4, 1.6, 300), rng.uniform(0, 0.5, 300)]
    rays = outside - station  # returns from beyond the door
    cross = station + rays * ((3 - station[0]) / rays[:, 0])[:, None]
    beyond = outside[(cross[:, 1] > 0.05) & (cross[:, 1] < 0.95) & (cross[:, 2] < 1.95)]
    ext = _planes.extent(wall, WALL, [FLOOR], beyond, np.broadcast_to(station, beyond.shape), 0.05)
    assert ext["openings"] == 1
    v, f = _planes.plane_mesh(ext)
    from dtpipe.evaluate import distance_to_mesh

    assert distance_to_mesh(np.array([[3.0, -1.3, 1.0]]), v, f)[0] < 1e-3  # the shadow is wall
    assert distance_to_mesh(np.array([[3.0, 0.5, 1.0]]), v, f)[0] > 0.3  # the door is not
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-6)  # down to the floor


def test_segment_gives_structure_an_extent_that_mesh_builds_flat():
    rng = np.random.default_rng(2)
    floor = floor_points(rng, holes=[((0.0, 0.0), 0.8)])
    box = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], size=(8000, 3))
    box[:, 0] = np.where(rng.random(8000) < 0.5, -0.5, 0.5) + 1.5  # two faces of a machine at x 1..2
    cloud = PointCloud(points=np.concatenate([floor, box]), sensors=np.eye(4)[None], sensor_names=("s",))
    seg = run("segment", cloud, min_plane_points=500)
    floor_item = next(c for c in seg.items if c.name == "floor")
    assert floor_item.meta["extent"]["filled_m2"] > floor_item.meta["extent"]["observed_m2"] + 1.5
    mesh = run("mesh", floor_item)
    assert "runs" not in mesh.meta["extent"] and mesh.meta["extent"]["filled_m2"] > 22
    assert np.ptp(mesh.vertices[:, 2]) < 0.01
    poisson = run("mesh", floor_item, flat_structure=False, depth=6)
    assert np.ptp(poisson.vertices[:, 2]) > np.ptp(mesh.vertices[:, 2])  # Poisson is not flat
    plain = next(
        c
        for c in run("segment", cloud, min_plane_points=500, fill_structure=False).items
        if c.name == "floor"
    )
    assert "extent" not in plain.meta


def test_denoise_radius_grows_with_range_so_far_sparse_surfaces_stay():
    rng = np.random.default_rng(3)
    near = np.c_[rng.uniform(1.0, 2.0, 4000), rng.uniform(-0.5, 0.5, 4000), np.zeros(4000)]  # 2.5 cm apart
    far = np.c_[rng.uniform(15.0, 16.0, 400), rng.uniform(-0.5, 0.5, 400), np.zeros(400)]  # 5 cm apart
    stray = np.array([[8.0, 3.0, 2.0], [15.5, 0.0, 1.5]])  # in mid-air
    pts = np.concatenate([near, far, stray])
    cloud = PointCloud(points=pts, sensors=np.eye(4)[None], sensor_names=("s",))
    fixed = run("denoise", cloud, radius=0.05, min_neighbors=4)
    assert len(fixed) < 4000 + 300  # a third of the far surface goes with a fixed radius (264 of 400 stay)
    ranged = run("denoise", cloud, radius=0.05, min_neighbors=4, radius_per_m=0.01)
    kept = ranged.points
    assert (kept[:, 0] > 14).sum() > 390 and (kept[:, 0] < 3).sum() > 3990
    assert not np.any(np.all(np.isclose(kept[:, None], stray[None].astype(np.float32)), axis=-1))
    # a scanner position per point is what the radius grows from: without one, a warning and the fixed radius
    several = cloud.replace(sensors=np.stack([np.eye(4)] * 2), sensor_names=("s", "t"))
    assert several.point_sensors() is None and cloud.point_sensors().tolist() == [0] * len(cloud)
    assert len(run("denoise", several, radius=0.05, min_neighbors=4, radius_per_m=0.01)) == len(fixed)


def test_denoise_refuses_a_range_radius_for_the_statistical_filter():
    from dtpipe.errors import ConfigError

    for name, value in (("radius_per_m", 0.01), ("grazing_reach", 3)):
        with pytest.raises(ConfigError, match=f"{name} applies to method: radius only"):
            validated(registry.get("denoise").config, {"method": "statistical", name: value})


def test_denoise_keeps_a_surface_met_at_a_grazing_angle_and_drops_what_lies_off_it():
    """A floor seen from a scanner 1.5 m up, 6-10 m away (about 80 degrees of incidence): rings of
    returns 4 cm apart across the ray and 20-30 cm apart along it, half of them kept (a random
    downsample). The ranged radius finds too few neighbours on it; `grazing_reach` keeps it and
    still drops points a few centimetres off it and points in mid-air."""
    rng = np.random.default_rng(4)
    step = np.radians(0.3)
    el, az = np.meshgrid(np.arange(np.radians(-14), np.radians(-8.5), step), np.arange(-0.3, 0.3, step))
    el, az = el.ravel(), az.ravel()
    r = 1.5 / np.sin(-el)
    floor = np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), rng.normal(0, 0.002, len(r))]
    floor = floor[rng.random(len(floor)) < 0.5]
    off = floor[rng.choice(len(floor), 10, replace=False)] + [0, 0, 0.08]  # 8 cm above the floor
    stray = np.array([[7.0, 0.3, 0.9], [9.0, -0.5, 0.5]])
    pts = np.concatenate([floor, off, stray])
    sensor = np.eye(4)
    sensor[2, 3] = 1.5
    cloud = PointCloud(points=pts, sensors=sensor[None], sensor_names=("s",))
    params = dict(radius=0.05, radius_per_m=0.015, min_neighbors=6)
    plain = run("denoise", cloud, **params)
    assert len(plain) < 0.5 * len(floor)  # most of the grazing floor has too few neighbours
    kept = run("denoise", cloud, **params, grazing_reach=3).points
    on_floor = np.abs(kept[:, 2]) < 0.01
    assert on_floor.sum() > 0.97 * len(floor)
    assert (~on_floor).sum() == 0  # neither the points above the floor nor the strays
