"""segment: structure planes and equipment objects from a scanned synthetic workshop with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from dtpipe import registry
from dtpipe.artifacts import Collection, PointCloud
from dtpipe.config import validated
from dtpipe.errors import BadInput


def segment(cloud, **params):
    st = registry.get("segment")
    return st.run((cloud,), validated(st.config, params))


@pytest.fixture(scope="module")
def scanned():
    """A 9 x 6 m workshop with 4 machines of different kinds, scanned from 3 stations, merged and
    radius-filtered as the pipeline does (mixed pixels would otherwise bridge neighbours)."""
    from dtpipe.stages.register import merge
    from dtpipe.synth.scanner import TLS, scan
    from dtpipe.synth.scene import make_workshop, stations_for

    scene = make_workshop(
        3, n_objects=4, size=(9.0, 6.0), kinds=["cabinet", "machine_tool", "tank", "shelving"]
    )
    clouds = []
    for i, pose in enumerate(stations_for(scene, 3, 3)):
        s = scan(scene, pose, tls=TLS(h_res_deg=0.5, v_res_deg=0.5), seed=i)
        clouds.append(
            PointCloud(
                points=s.points, pose=pose, sensors=np.eye(4)[None], sensor_names=(f"st{i}",), name=f"st{i}"
            )
        )
    merged = merge(clouds, [c.pose for c in clouds])
    denoise = registry.get("denoise")
    return scene, denoise.run((merged,), validated(denoise.config, {"radius": 0.1, "min_neighbors": 8}))


def test_floor_and_walls_become_structure_and_each_machine_one_object(scanned):
    scene, cloud = scanned
    out = segment(cloud)
    assert isinstance(out, Collection) and out.item_kind == "PointCloud"
    roles = sorted(it.meta["role"] for it in out if it.meta["kind"] == "structure")
    assert roles.count("floor") == 1 and roles.count("wall") == len(scene.structure) - 1
    objects = [it for it in out if it.meta["kind"] == "object"]
    assert [o.name for o in objects] == [f"object_{i:02d}" for i in range(1, len(objects) + 1)]
    assert len(objects) == len(scene.objects)
    # every placed machine's footprint centre lies inside exactly one object's box
    for obj in scene.objects:
        centre, _, _ = obj.footprint()
        assert sum(_inside(centre, o.meta["bbox"]) for o in objects) == 1, obj.id
    # points are partitioned: objects + structure + dropped noise = input
    assert sum(len(it) for it in out) <= len(cloud)
    assert sum(len(it) for it in out) > 0.97 * len(cloud)


def _inside(xy, box) -> bool:
    t = np.radians(box["yaw_deg"])
    d = np.asarray(xy) - box["center"][:2]
    local = [d @ [np.cos(t), np.sin(t)], d @ [-np.sin(t), np.cos(t)]]
    return bool(np.all(np.abs(local) <= np.array(box["size"][:2]) / 2))


def test_object_boxes_match_the_true_footprints(scanned):
    scene, cloud = scanned
    objects = [it for it in segment(cloud) if it.meta["kind"] == "object"]
    for obj in scene.objects:
        centre, _, half = obj.footprint()
        best = next(o for o in objects if _inside(centre, o.meta["bbox"]))
        size = np.sort(best.meta["bbox"]["size"][:2])[::-1]
        true = np.sort(2 * half)[::-1]
        # at most 20 cm larger (edge returns that survive denoising), and smaller only where a side
        # went unseen (a tank seen from one side: what completion is for), never below half
        assert np.all(size <= true + 0.2) and np.all(size >= 0.5 * true), (obj.id, size, true)
        z = best.meta["bbox"]
        assert z["center"][2] - z["size"][2] / 2 < 0.15  # stands on the floor


@pytest.mark.slow
def test_each_machine_is_named_its_kind_and_each_plane_its_role(scanned):
    """The shipped classifier names the four machines of the scanned scene (none of which it was
    trained on) as they were placed; classifier null leaves objects without a class."""
    scene, cloud = scanned
    out = segment(cloud)
    objects = [it for it in out if it.meta["kind"] == "object"]
    for obj in scene.objects:
        centre, _, _ = obj.footprint()
        best = next(o for o in objects if _inside(centre, o.meta["bbox"]))
        assert best.meta["class"] == obj.cls and 0.5 <= best.meta["class_score"] <= 1, (obj.id, best.meta)
    assert all(it.meta["class"] == it.meta["role"] for it in out if it.meta["kind"] == "structure")
    bare = segment(cloud, classifier=None)
    assert not any("class" in it.meta for it in bare if it.meta["kind"] == "object")


def test_a_large_flat_machine_side_is_not_taken_for_a_wall():
    from dtpipe.stages.segment import Config, _structure_role

    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-5, 5, (20000, 2)), np.zeros(20000)]
    wall = np.c_[np.full(8000, 5.0), rng.uniform(-5, 5, 8000), rng.uniform(0, 3, 8000)]
    side = np.c_[
        np.full(3000, 1.0), rng.uniform(-1.5, 1.5, 3000), rng.uniform(0, 2, 3000)
    ]  # a 3 m machine face
    behind = np.c_[rng.uniform(1.0, 2.0, 3000), rng.uniform(-1.5, 1.5, 3000), rng.uniform(0, 2, 3000)]
    pts = np.concatenate([floor, wall, side, behind])
    cfg = Config()
    at = lambda lo, hi: np.r_[np.zeros(lo, bool), np.ones(hi - lo, bool), np.zeros(len(pts) - hi, bool)]  # noqa: E731
    assert _structure_role(pts, at(0, 20000), np.array([0, 0, 1.0, 0]), cfg) == "floor"
    assert _structure_role(pts, at(20000, 28000), np.array([1.0, 0, 0, -5.0]), cfg) == "wall"
    assert _structure_role(pts, at(28000, 31000), np.array([1.0, 0, 0, -1.0]), cfg) is None


def test_upright_box_of_a_rotated_box():
    from dtpipe.stages.segment import upright_box

    rng = np.random.default_rng(1)
    local = rng.uniform([-1.0, -0.3, 0.0], [1.0, 0.3, 1.2], (5000, 3))
    yaw = np.radians(30)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    box = upright_box(local @ R.T + [4.0, -2.0, 0.0])
    np.testing.assert_allclose(box["center"], [4.0, -2.0, 0.6], atol=0.02)
    np.testing.assert_allclose(box["size"], [2.0, 0.6, 1.2], atol=0.02)
    assert abs(box["yaw_deg"] - 30) < 0.5


@pytest.mark.slow
def test_segment_is_deterministic_and_keeps_the_scanners(scanned):
    _, cloud = scanned
    a = segment(cloud)
    b = segment(cloud)
    assert [it.name for it in a] == [it.name for it in b]
    assert all(np.array_equal(x.points, y.points) for x, y in zip(a, b, strict=True))
    assert all(len(it.sensors) == 3 and it.sensor_index is not None for it in a)


@pytest.mark.slow
def test_structure_can_be_left_out_and_tiny_clouds_fail(scanned):
    _, cloud = scanned
    assert all(it.meta["kind"] == "object" for it in segment(cloud, keep_structure=False))
    with pytest.raises(BadInput, match="too few to segment"):
        segment(PointCloud(points=np.zeros((3, 3))))


def test_parts_that_stack_or_nearly_touch_join_and_apart_objects_do_not():
    from dtpipe.stages.segment import _join_near

    rng = np.random.default_rng(2)
    body = rng.uniform([0, 0, 0], [1, 1, 1], (500, 3))
    head = rng.uniform([0.2, 0.2, 1.5], [0.8, 0.8, 2.0], (200, 3))  # 0.5 m above the body
    arc = rng.uniform([1.3, 0, 0], [1.5, 1, 1], (200, 3))  # 0.3 m beside it
    other = rng.uniform([2.5, 0, 0], [3.5, 1, 1], (500, 3))  # 1 m away: another machine
    pts = np.concatenate([body, head, arc, other])
    parts = [np.arange(0, 500), np.arange(500, 700), np.arange(700, 900), np.arange(900, 1400)]
    joined = sorted(_join_near(parts, pts, gap=0.4), key=len)
    assert [len(j) for j in joined] == [500, 900]


def test_a_tanks_arcs_seen_from_opposite_sides_join_however_far_apart_and_neighbours_do_not():
    from dtpipe.stages.segment import _join_round

    rng = np.random.default_rng(3)

    def arc(centre, r, a0, a1, n, noise=0.005):  # an upright cylinder's arc, 1.3 m high
        t = rng.uniform(np.radians(a0), np.radians(a1), n)
        rr = r + rng.normal(0, noise, n)
        return np.c_[centre[0] + rr * np.cos(t), centre[1] + rr * np.sin(t), rng.uniform(0, 1.3, n)]

    near = arc((0, 0), 1.0, 200, 340, 800)  # seen from -y, 150 degrees
    far = arc((0, 0), 1.0, 40, 120, 200)  # from +y: over 1 m from the near arc's ends
    other = arc((3.2, 0), 1.0, 150, 210, 300)  # another tank 1.2 m away, facing the first
    box = rng.uniform([-0.4, 1.3, 0], [0.4, 1.6, 1.0], (300, 3))  # a cabinet beside it
    pts = np.concatenate([near, far, other, box])
    parts = [np.arange(0, 800), np.arange(800, 1000), np.arange(1000, 1300), np.arange(1300, 1600)]
    joined = sorted(_join_round(parts, pts, reach=0.075), key=len)
    assert [len(j) for j in joined] == [300, 300, 1000]
    assert set(joined[-1]) == set(range(1000))
    high = pts.copy()
    high[800:1000, 2] += 1.5  # the far arc 1.5 m higher: a pipe on a support, not the tank
    assert len(_join_round(parts, high, reach=0.075)) == 4


def test_a_small_far_machine_stays_and_every_dropped_cluster_is_listed_with_its_reason():
    from dtpipe.artifacts import Collection

    rng = np.random.default_rng(5)
    floor = np.c_[rng.uniform(-5, 5, (60_000, 2)), np.zeros(60_000)]
    machine = rng.uniform([0, 0, 0], [1, 1, 1], (3000, 3))
    small = rng.uniform([3, 3, 0], [3.4, 3.3, 0.35], (60, 3))  # a 0.4 m box far away: 60 points
    dust = rng.uniform([-3, 2, 0.5], [-2.85, 2.05, 0.55], (30, 3))  # 15 cm of stray returns
    cloud = PointCloud(points=np.concatenate([floor, machine, small, dust]))
    out = segment(cloud, min_plane_points=500, min_object_points=200, cluster_min_points=2)
    objects = [c for c in out.items if c.meta["kind"] == "object"]
    assert len(objects) == 2  # the machine, and the small box: under 200 points but 0.4 m across
    assert 40 <= min(len(c) for c in objects) <= 60  # its points within 3 cm of the floor are floor
    listed = out.meta["dropped"]
    assert out.meta["dropped_clusters"] == len(listed) >= 1
    dust_row = next(d for d in listed if abs(d["centre"][0] + 2.925) < 0.1)
    assert dust_row["points"] == 30 and dust_row["size_m"] < 0.2
    assert (
        "fewer than min_object_points (200)" in dust_row["reason"] and "min_object_size" in dust_row["reason"]
    )
    strict = segment(
        cloud, min_plane_points=500, min_object_points=200, cluster_min_points=2, min_object_size=None
    )
    assert sum(c.meta["kind"] == "object" for c in strict.items) == 1
    # the list travels with the collection through the cache
    blobs, meta = out.dump()
    assert Collection.load(blobs, meta).meta == out.meta
