"""The `complete` stage on one object: FMPNet and the shape priors, the self-check that picks
among them, free space, and the model in the cache key."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dtpipe import registry
from dtpipe.artifacts import PointCloud
from dtpipe.completion import checkpoint, ops
from dtpipe.completion.model import FMPNet, FMPNetConfig

TINY = FMPNetConfig(n_points=256, groups=16, group_size=16, width=32, embed=(16, 32, 64), heads=2, fpn=32,
                    decoder_depth=1, decoder_heads=2, mlp_ratio=2.0, global_dim=64, input_queries=8,
                    predicted_queries=8, points_per_query=16)  # fmt: skip


def half_box(n: int = 600, seed: int = 0) -> np.ndarray:
    """The x- and y- faces and the top of a 1 x 0.6 x 0.8 m box standing at (3, 2): what a scanner
    at the origin sees of it."""
    rng = np.random.default_rng(seed)
    p = rng.uniform([2.5, 1.7, 0.0], [3.5, 2.3, 0.8], (n, 3))
    face = rng.integers(0, 3, n)
    p[face == 0, 0] = 2.5
    p[face == 1, 1] = 1.7
    p[face == 2, 2] = 0.8
    return p.astype(np.float32)


HEAD = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1.6], [0, 0, 0, 1]])  # a scanner 1.6 m up


@pytest.fixture
def model_file(tmp_path):
    torch.manual_seed(0)
    return checkpoint.save(tmp_path / "m", FMPNet(TINY))


def run(cloud: PointCloud, scene: PointCloud | None = None, **params) -> PointCloud:
    stage = registry.get("complete")
    return stage.run((cloud, scene), stage.config.model_validate(params))


@pytest.mark.slow
def test_completion_keeps_every_observed_point_and_adds_only_far_predictions(model_file):
    pts = half_box()
    sensors = np.eye(4)[None]
    cloud = PointCloud(pts, intensity=np.linspace(0, 1, len(pts), dtype=np.float32),
                       sensor_index=np.zeros(len(pts), np.uint16), sensors=sensors, sensor_names=("st",),
                       name="object_01", meta={"kind": "object"})  # fmt: skip
    out = run(cloud, model=model_file, fill_distance=0.05, select="fmpnet")
    info = out.meta["completion"]
    assert info["method"] == "fmpnet" and info["scores"] == {}  # chosen, not checked
    assert info["observed"] == len(pts) and info["added"] == len(out) - len(pts) > 0
    np.testing.assert_array_equal(out.points[: len(pts)], pts)
    added = torch.tensor(np.array(out.points[len(pts) :]))[None]
    _, d2 = ops.knn(added, torch.from_numpy(pts)[None], 1)
    assert d2.sqrt().min() > 0.05  # every added point fills a gap
    assert info["model"] == checkpoint.weights_sha256(model_file)
    np.testing.assert_allclose(np.linalg.norm(out.normals, axis=1), 1.0, atol=1e-5)
    # observed normals face the scanner at the origin
    assert np.all(np.einsum("ij,ij->i", out.normals[: len(pts)], -pts) >= 0)
    assert out.intensity.shape == (len(out),) and out.sensor_index.shape == (len(out),)


def test_a_candidate_that_adds_nothing_is_weighed_not_a_crash(model_file, monkeypatch):
    """A completion with no points and no normals (as FMPNet's consensus can give on a sliver):
    the self-check weighs it like any other; the 300M-point site stopped here."""
    from dtpipe.stages import _priors

    monkeypatch.setitem(_priors.PRIORS, "mirror", lambda points, spacing: (np.zeros((0, 3)), None))
    pts = half_box()
    cloud = PointCloud(pts, sensors=np.eye(4)[None], sensor_names=("st",), name="object_01",
                       meta={"kind": "object"})  # fmt: skip
    out = run(cloud, model=model_file, candidates=["mirror", "box"])
    assert out.meta["completion"]["method"] != "mirror" and len(out) >= len(pts)


def test_free_space_keeps_only_what_the_scanner_could_not_have_seen():
    """A scanner 1.6 m above the origin saw two faces and the top of a box: a point behind them is
    hidden; a point in front of them, or beside the box where the scanner's rays passed it, was seen."""
    from dtpipe.completion.freespace import FreeSpace

    pts = half_box(4000)
    cloud = PointCloud(pts, sensor_index=np.zeros(len(pts), np.uint16), sensors=HEAD[None],
                       sensor_names=("st",), name="object_01", meta={"kind": "object"})  # fmt: skip

    def _hidden(probes, c, margin=0.0):
        return FreeSpace(c, None).hidden(probes, margin)

    probes = np.array([
        [3.4, 2.2, 0.4],  # inside the box, behind the near faces: hidden
        [3.5, 2.0, 0.3],  # on the far face: hidden
        [2.2, 1.9, 0.4],  # between the scanner and the near x face: seen
        [3.0, 3.2, 0.4],  # beside the box, no point of it in that direction: seen
        [3.0, 2.0, 1.5],  # above the top: seen
    ])  # fmt: skip
    np.testing.assert_array_equal(_hidden(probes, cloud, margin=0.05), [True, True, False, False, False])
    # without any scanner pose nothing can be ruled out
    assert _hidden(probes, PointCloud(pts, name="object_01")).all()


@pytest.mark.slow
def test_with_free_space_every_added_point_lies_behind_the_scanned_surface(model_file):
    pts = half_box(4000)
    cloud = PointCloud(pts, sensor_index=np.zeros(len(pts), np.uint16), sensors=HEAD[None],
                       sensor_names=("st",), name="object_01", meta={"kind": "object"})  # fmt: skip
    free, full = (
        run(cloud, model=model_file, fill_distance=0.05, free_space=f, select="fmpnet") for f in (True, False)
    )
    info = free.meta["completion"]
    assert info["added"] + info["seen_dropped"] == full.meta["completion"]["added"]
    assert info["seen_dropped"] > 0
    added = free.points[len(pts) :]
    # hidden from the scanner: beyond the near faces x = 2.5 and y = 1.7, below the top z = 0.8
    assert np.all((added[:, 2] < 0.85) & ((added[:, 0] > 2.45) & (added[:, 1] > 1.65)))


def test_structure_and_tiny_objects_pass_through(model_file):
    floor = PointCloud(half_box(), name="floor", meta={"kind": "structure"})
    assert run(floor, model=model_file) is floor
    few = PointCloud(half_box(20), name="object_02", meta={"kind": "object"})
    assert run(few, model=model_file, min_points=64) is few


@pytest.mark.slow
def test_test_time_adaptation_changes_the_prediction_not_the_observed_points(model_file):
    cloud = PointCloud(half_box(), name="object_03", meta={"kind": "object"})
    plain = run(cloud, model=model_file, fill_distance=0.02, select="fmpnet")
    adapted = run(
        cloud, model=model_file, fill_distance=0.02, select="fmpnet_adapted", adapt_steps=2, adapt_lr=1e-3
    )
    np.testing.assert_array_equal(adapted.points[: len(cloud)], cloud.points)
    assert adapted.meta["completion"]["method"] == "fmpnet_adapted"
    assert len(plain) != len(adapted) or not np.allclose(plain.points, adapted.points)


def test_adaptation_settings_without_the_adapted_candidate_are_refused():
    from dtpipe.config import validated
    from dtpipe.errors import ConfigError

    stage = registry.get("complete")
    with pytest.raises(ConfigError, match="fmpnet_adapted"):
        validated(stage.config, {"adapt_steps": 5})
    validated(stage.config, {"adapt_steps": 5, "candidates": ["fmpnet", "fmpnet_adapted"]})


def test_the_weights_file_is_in_the_cache_key_by_content(tmp_path, model_file):
    from dtpipe import config, engine
    from dtpipe.cache import Cache
    from dtpipe.io import RawScan, write_scan

    write_scan(tmp_path / "s.ply", RawScan(half_box().astype(np.float64), None, None, None, "s", None))
    yaml = (
        "name: c\ninputs: [s.ply]\nstages:\n  - type: ingest\n  - type: complete\n    model: m.safetensors\n"
    )
    (tmp_path / "p.yaml").write_text(yaml)

    def key():
        p = engine.plan(config.load(tmp_path / "p.yaml"), Cache(tmp_path / "cache"))
        return next(s.key for s in p.steps if s.tag == "complete")

    first = key()
    torch.manual_seed(1)
    checkpoint.save(tmp_path / "m", FMPNet(TINY))  # same file name, other weights
    assert key() != first


@pytest.mark.slow
def test_completion_turns_with_the_object(model_file):
    """The stage aligns each footprint with the axes first: an object turned about Z is completed
    as the same object, turned."""
    pts = half_box().astype(np.float64)
    a = np.radians(30.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    centre = np.array([3.0, 2.0, 0.0])
    turned = ((pts - centre) @ rz.T + centre).astype(np.float32)
    outs = [run(PointCloud(p, name="object_01", meta={"kind": "object"}), model=model_file, fill_distance=0.05,
                select="fmpnet") for p in (pts.astype(np.float32), turned)]  # fmt: skip
    added = [o.points[len(pts) :].astype(np.float64) for o in outs]
    back = (added[1] - centre) @ rz + centre  # the turned object's additions, turned back
    assert len(added[0]) > 0 and abs(len(added[0]) - len(added[1])) <= 0.02 * len(added[0])
    a_, b_ = (torch.from_numpy(v.astype(np.float32))[None] for v in (added[0], back))
    # the same up to the thinning, whose world-anchored grid keeps other representatives (spacing ~2 cm)
    assert float(ops.chamfer(a_, b_, "l1")) < 3e-3


def scanned(parts: list[tuple], station=(0.0, 0.0, 1.6), res: float = 0.4, only: int | None = None,
            ceiling: float | None = None, extra: tuple | None = None):  # fmt: skip
    """A scan from `station` of boxes [(size, centre)] (and an `extra` mesh: vertices, faces) on
    a floor before a wall (and under a `ceiling` that high): the object cloud (every box's
    points, or box `only`'s), the scene cloud (all of it) and the scan."""
    from dtpipe.synth.scanner import TLS, Noise, scan
    from dtpipe.synth.scene import Scene, SceneObject
    from dtpipe.synth.shapes import box

    objs = tuple(
        SceneObject(f"b{i}", "cabinet", *box(size, centre), np.eye(4))
        for i, (size, centre) in enumerate(parts)
    )
    if extra is not None:
        objs += (SceneObject("mesh", "pipe_rack", *extra, np.eye(4)),)
    floor = SceneObject("floor", "floor", *box((40, 40, 0.2), (0, 0, -0.1)), np.eye(4))
    wall = SceneObject("wall", "wall", *box((0.2, 40, 6), (12, 0, 3)), np.eye(4))
    structure = (floor, wall)
    if ceiling is not None:
        structure += (SceneObject("ceiling", "ceiling", *box((40, 40, 0.2), (0, 0, ceiling + 0.1)), np.eye(4)),)
    pose = np.eye(4)
    pose[:3, 3] = station
    s = scan(Scene(objs, structure, np.array([[-20, -20, 0], [20, 20, 6]])), pose,
             tls=TLS(h_res_deg=res, v_res_deg=res), noise=Noise.ideal(), seed=0)  # fmt: skip
    world = s.points @ pose[:3, :3].T + pose[:3, 3]

    def cloud(mask, name):
        return PointCloud(world[mask].astype(np.float32), sensor_index=np.zeros(int(mask.sum()), np.uint16),
                          sensors=pose[None], sensor_names=("st",), name=name, meta={"kind": "object"})  # fmt: skip

    mine = s.object_index >= 0 if only is None else s.object_index == only
    return cloud(mine, "object_01"), cloud(np.ones(len(world), bool), "scene"), s


@pytest.mark.slow
def test_the_self_check_completes_a_box_with_a_prior_and_records_every_score(model_file):
    # a 1.2 x 0.8 x 1.0 m cabinet 3 m away: its front, one side and its top are seen
    obj, scene, _ = scanned([((1.2, 0.8, 1.0), (3.0, 1.0, 0.5))])
    out = run(obj, scene, model=model_file)
    info = out.meta["completion"]
    assert set(info["scores"]) == {"fmpnet", "box", "cylinder", "mirror"}
    for s in info["scores"].values():
        assert {"recall", "precision", "plausible", "score", "trials"} <= set(s) and s["trials"] >= 1
    assert info["method"] in ("box", "mirror")
    assert info["scores"]["box"]["score"] > info["scores"]["cylinder"]["score"]
    added = out.points[len(obj) :].astype(np.float64)
    assert len(added) > 0.3 * len(obj)
    # on the true box, on its hidden back and far side: within 3 cm of one of its faces (the scan's
    # last points stop short of the far edges by up to a point spacing, 2 cm here), most within 1 cm
    off = np.abs((np.abs(added - [3.0, 1.0, 0.5]) - [0.6, 0.4, 0.5]).max(1))
    assert off.max() < 0.03 and np.median(off) < 0.01
    assert (added[:, 0] > 3.55).mean() > 0.2  # the back


def test_a_box_fitted_across_a_shallow_recess_stays_plausible(model_file):
    # a cabinet whose front is set back 6 cm between two pilasters: the box's front face stands in
    # front of the recess, where the scanner saw through, but by less than plausible_depth
    parts = [((1.14, 0.6, 1.0), (3.03, 1.0, 0.5)), ((1.2, 0.1, 1.0), (3.0, 0.65, 0.5)),
             ((1.2, 0.1, 1.0), (3.0, 1.35, 0.5))]  # fmt: skip
    obj, scene, _ = scanned(parts, res=0.2)  # 1 cm apart: the recess is deeper than 3 spacings
    strict = run(obj, scene, model=model_file, candidates=["box"], plausible_depth=0.0)
    lenient = run(obj, scene, model=model_file, candidates=["box"])
    q0, q1 = (o.meta["completion"]["scores"]["box"]["plausible"] for o in (strict, lenient))
    assert q1 > q0 + 0.1 and q1 > 0.9


def test_a_shape_no_candidate_explains_is_left_as_scanned(model_file):
    # a thin T: a post and a bar far apart, seen from one side; a box or a cylinder round it
    # would stand where the scanner saw through
    obj, scene, _ = scanned([((0.05, 0.05, 1.6), (3.0, 0.0, 0.8)), ((0.05, 1.6, 0.05), (3.0, 0.0, 1.6))])
    out = run(obj, scene, model=model_file, candidates=["box", "cylinder"])
    assert out.meta["completion"]["method"] == "none" and len(out) == len(obj)
    scores = out.meta["completion"]["scores"]
    assert scores["box"]["plausible"] < 0.7  # most of the box stands where the scanner saw the wall
    assert scores["cylinder"]["score"] == 0  # the points lie on no arc: no cylinder at all


def test_the_whole_scene_occludes_and_a_grazing_surface_is_not_seen_through():
    from dtpipe.completion.freespace import FreeSpace

    # an occluder between the scanner and a box: the box's middle is in its shadow
    obj, scene, s = scanned([((0.8, 0.8, 1.0), (4.0, 0.0, 0.5)), ((0.3, 0.3, 2.0), (2.0, 0.0, 1.0))], only=0)
    probe = np.array([[3.55, 0.0, 0.5]])  # just in front of the box's face, in the occluder's shadow
    alone, whole = FreeSpace(obj, None), FreeSpace(obj, scene)
    assert not alone.hidden(probe, 0.02)[0]  # the box alone: no return of it there, so rays seem to pass
    assert whole.hidden(probe, 0.02)[0]  # with the occluder in the scene: behind it, hidden
    free = np.array([[3.4, 0.6, 0.5]])  # beside both, where the scanner's rays reached the wall
    assert not whole.hidden(free, 0.02)[0]
    # the same point on a surface the ray would meet at 85 degrees could not have returned
    ray = free[0] - [0, 0, 1.6]
    ray /= np.linalg.norm(ray)
    along = np.cross(ray, [0, 0, 1.0])
    normal = np.cross(along, ray)
    normal = (np.cos(np.radians(85)) * ray + np.sin(np.radians(85)) * normal / np.linalg.norm(normal))[None]
    assert whole.hidden(free, 0.02, normal)[0]


def test_a_level_that_stands_where_the_scanner_saw_through_is_dropped(model_file, monkeypatch):
    # a low plinth with a post at its near corner, 2 m before a scanner 1.6 m up: the top of the
    # post is the object's top, and the level there, which the stage adds to a mirrored object,
    # would span the plinth's footprint, in the air the scanner saw the wall through (at 70
    # degrees: a steeper plane could not be ruled out), but for the post's shadow. The mirror is
    # made to reflect a scan seen from one side (which its own check declines: MIRROR_NEW)
    from dtpipe.stages import _priors

    monkeypatch.setattr(_priors, "MIRROR_NEW", 1.0)
    parts = [((0.8, 0.8, 0.3), (2.0, 0.0, 0.15)), ((0.1, 0.1, 0.6), (1.65, 0.15, 0.6))]
    obj, scene, _ = scanned(parts, res=0.3)
    out = run(obj, scene, model=model_file, select="mirror")
    info = out.meta["completion"]
    assert info["finishes"] == {"levels": 0, "undersides": 0, "boards": 0, "facets": 0, "lids": 0, "pipes": 0,
                                "beams": 0, "loads": 0, "posts": 0}  # no slab
    added = out.points[len(obj) :].astype(np.float64)
    high = added[added[:, 2] > 0.8]
    posts = np.array([[1.65, 0.15], [2.35, 0.15], [1.65, -0.15], [2.35, -0.15]])  # and its reflections
    gap = np.abs(high[:, None, :2] - posts[None]).max(2).min(1)
    # on the posts (5 cm half-width): no level across the plinth (in the post's shadow, 46 points)
    assert len(high) and gap.max() < 0.07
    world = obj.points.astype(np.float64)
    pts, _, _ = _priors.levels(world, 0.02)
    top = pts[pts[:, 2] > 0.8]
    assert np.ptp(top[:, 0]) > 0.6  # the level itself spans the plinth: the stage dropped it


def test_a_mirrored_table_gets_its_underside_facing_down(model_file):
    # a 1.2 x 0.8 m top 6 cm thick at 0.75 m on four legs inset 5 cm, 3 m before a scanner 1.6 m
    # up: no scanner sees under it; the edge it sees shows how thick the top is
    legs = [((0.06, 0.06, 0.69), (3.0 + sx * 0.49, sy * 0.29, 0.345)) for sx in (-1, 1) for sy in (-1, 1)]
    obj, scene, _ = scanned([((1.2, 0.8, 0.06), (3.0, 0.0, 0.72)), *legs])
    out = run(obj, scene, model=model_file, select="mirror")
    added = out.points[len(obj) :].astype(np.float64)
    under = np.abs(added[:, 2] - 0.69) < 0.02
    inside = (np.abs(added[:, 0] - 3.0) < 0.5) & (np.abs(added[:, 1]) < 0.3)
    assert (under & inside).sum() > 0.5 * 1.0 * 0.6 / out.meta["completion"]["spacing"] ** 2  # most of it
    normals = out.normals[len(obj) :]
    assert (normals[under & inside, 2] < -0.9).mean() > 0.95  # out of the slab: down


def test_a_machine_seen_from_below_its_top_gets_its_lids_and_hidden_sides(model_file):
    # a 1.2 x 2 x 1.3 m body with a 0.5 x 0.8 x 0.5 m head on its top, 3 m before a scanner 1.2 m
    # up and off to one side: it sees the front and one side of each, no top and neither back
    body, head = ((1.2, 2.0, 1.3), (3.5, 0.0, 0.65)), ((0.5, 0.8, 0.5), (3.5, 0.0, 1.55))
    obj, scene, _ = scanned([body, head], station=(0.0, -2.5, 1.2), res=0.3)
    out = run(obj, scene, model=model_file, candidates=["cylinder"])  # nothing else closes it
    info = out.meta["completion"]
    assert info["method"] == "none" and info["finishes"]["lids"] > 0
    added = out.points[len(obj) :].astype(np.float64)

    def off(p, size, centre):  # distance of points (m, 3) to a box's surface
        q = np.abs(p - centre) - np.asarray(size) / 2
        return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))

    miss = np.minimum(off(added, *body), off(added, *head))
    assert np.median(miss) < 0.015 and np.quantile(miss, 0.95) < 0.04  # within a cell of the grid (4 cm)
    spacing = info["spacing"]
    top = added[np.abs(added[:, 2] - 1.3) < 0.02]
    assert len(top) > 0.6 * (1.2 * 2.0 - 0.5 * 0.8) / spacing**2  # the body's top, but under the head
    assert not ((np.abs(top[:, 0] - 3.5) < 0.2) & (np.abs(top[:, 1]) < 0.35)).any()
    assert (np.abs(added[:, 2] - 1.8) < 0.02).sum() > 0.6 * 0.5 * 0.8 / spacing**2  # the head's top
    back = added[np.abs(added[:, 0] - 4.1) < 0.03]  # the body's back, down to the floor
    assert back[:, 2].min() < 0.1 and np.ptp(back[:, 1]) > 1.8


def test_an_l_shaped_machine_gets_no_lid_over_the_notch_its_scanner_looked_into(model_file):
    # a 1.2 x 2 x 1.3 m body with a 0.3 x 0.5 m panel as tall beside it, flush with its front, 2.5 m
    # before a scanner 1.2 m up off the panel's end: it sees the body's end wall past the panel,
    # through the notch the rim's hull closes
    body, panel = ((1.2, 2.0, 1.3), (3.5, 0.0, 0.65)), ((0.3, 0.5, 1.3), (3.05, -1.25, 0.65))
    obj, scene, _ = scanned([body, panel], station=(2.0, -4.0, 1.2), res=0.3)
    out = run(obj, scene, model=model_file, candidates=["cylinder"])
    info = out.meta["completion"]
    assert info["method"] == "none" and info["finishes"]["lids"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    top = added[np.abs(added[:, 2] - 1.3) < 0.02]
    assert len(top) > 0.6 * 1.2 * 2.0 / info["spacing"] ** 2  # the body's top
    notch = (added[:, 0] > 3.3) & (added[:, 0] < 4.05) & (added[:, 1] > -1.45) & (added[:, 1] < -1.1)
    assert not notch.any()


def test_a_pipe_rack_gets_its_pipes_closed_all_round_and_its_posts_behind(model_file):
    # three 2.5 m pipes on two H supports, their undersides 2 m up, 1.2 m before a scanner 1.4 m up
    from dtpipe.synth.shapes import box, concat, cylinder, pose

    pipes = [(0.4, 0.06), (0.9, 0.08), (1.4, 0.1)]  # x of the axis, radius; along y
    meshes = [cylinder(r, 2.5, pose(np.pi / 2, np.pi / 2, (x, -1.25, 2.0 + r)), 24) for x, r in pipes]
    for y in (-1.0, 1.0):
        meshes += [box((0.1, 0.1, 2.0), (x, y, 1.0)) for x in (0.2, 1.6)] + [box((1.5, 0.1, 0.1), (0.9, y, 1.95))]
    v, f = concat(meshes)
    v = v + [2.5, 0.0, 0.0]
    obj, scene, _ = scanned([], station=(1.5, 0.0, 1.4), res=0.2, extra=(v, f))
    out = run(obj, scene, model=model_file, candidates=["cylinder"])
    info = out.meta["completion"]
    assert info["finishes"]["pipes"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    on = np.zeros(len(added), bool)
    for x, r in pipes:
        radial = np.hypot(added[:, 0] - 2.5 - x, added[:, 2] - 2.0 - r)
        on |= (np.abs(radial - r) < 0.015) & (np.abs(added[:, 1]) < 1.3)
        tops = on & (added[:, 2] > 2.0 + 1.8 * r) & (np.abs(added[:, 0] - 2.5 - x) < 0.3 * r)
        assert np.ptp(added[tops, 1]) > 2.0  # its top, end to end
    posts = np.zeros(len(added), bool)  # the supports' posts, seen on two faces, get the two behind
    for x in (0.2, 1.6):
        for y in (-1.0, 1.0):
            inside = np.all(np.abs(added[:, :2] - [2.5 + x, y]) <= 0.05 + 0.01, axis=1)
            posts |= inside & (np.abs(added[:, :2] - [2.5 + x, y]).max(1) >= 0.05 - 0.01)
    assert info["finishes"]["posts"] > 0
    assert (on | posts).mean() > 0.9


def test_a_conveyor_gets_the_back_and_bottom_of_the_rail_its_scanner_sees(model_file):
    # a 3 m conveyor 2.5 m before a scanner 1.6 m up: box-section rails 10 cm wide from 0.5 to
    # 0.9 m, its bed's top 5 cm lower between them, on legs; the near rail's outer face and top
    # are seen, its inner face and bottom are not
    rails = [((3.0, 0.1, 0.4), (1.5, y, 0.7)) for y in (0.05, 0.65)]
    bed = [((3.0, 0.46, 0.26), (1.5, 0.35, 0.72))]
    legs = [((0.06, 0.06, 0.5), (x, y, 0.25)) for x in (0.1, 2.9) for y in (0.05, 0.65)]
    obj, scene, _ = scanned([*rails, *bed, *legs], station=(1.5, -2.5, 1.6), res=0.2)
    out = run(obj, scene, model=model_file, candidates=["cylinder"])  # nothing else completes it
    info = out.meta["completion"]
    assert info["finishes"]["beams"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    back = added[(np.abs(added[:, 1] - 0.1) < 0.03) & (added[:, 2] > 0.5) & (added[:, 2] < 0.88)]
    assert np.ptp(back[:, 0]) > 2.5 and np.ptp(back[:, 2]) > 0.3  # the rail's inner face, end to end
    bottom = added[(np.abs(added[:, 2] - 0.5) < 0.02) & (added[:, 1] > -0.01) & (added[:, 1] < 0.11)]
    assert np.ptp(bottom[:, 0]) > 2.5


def test_a_tables_legs_get_the_faces_their_scanner_does_not_see(model_file):
    # a 1.6 x 0.8 m table 0.75 m high, its 8 cm legs inset 5 cm, seen from a corner 2.4 m off at
    # 1.6 m: each leg it sees on two faces gets the two behind them, from the floor as high as
    # the seen faces show (the top hides a far leg's upper part)
    top = ((1.6, 0.8, 0.05), (2.8, 1.4, 0.725))
    corners = [(x, y) for x in (2.09, 3.51) for y in (1.09, 1.71)]
    legs = [((0.08, 0.08, 0.7), (x, y, 0.35)) for x, y in corners]
    obj, scene, _ = scanned([top, *legs], station=(0.8, -0.6, 1.6), res=0.2)
    out = run(obj, scene, model=model_file, candidates=["cylinder"])  # nothing else completes it
    info = out.meta["completion"]
    assert info["finishes"]["posts"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    faces, on_legs = 0, np.zeros(len(added), bool)  # each leg's faces away from the scanner: +x and +y
    for x, y in corners:
        near = (np.abs(added[:, 0] - x) < 0.06) & (np.abs(added[:, 1] - y) < 0.06) & (added[:, 2] < 0.7)
        for axis, at in ((0, x + 0.04), (1, y + 0.04)):
            on = near & (np.abs(added[:, axis] - at) < 0.025)  # where the returns across it end
            on_legs |= on
            if on.sum() > 20:  # the face less its strip beside the seen one (added only beyond fill_distance)
                faces += 1
                assert added[on, 2].min() < 0.02 and added[on, 2].max() > 0.3  # from the floor up
    assert faces >= 6  # of the 8: a far leg may hide behind a near one
    assert on_legs.sum() >= info["finishes"]["posts"]  # nothing else but the legs' hidden faces


def test_a_box_on_a_rack_shelf_above_the_scanner_gets_its_top_back_to_the_racks_far_side(model_file):
    # a 2 x 0.6 m rack 2.5 m before a scanner 1.1 m up, 4 cm boards at 0.7, 1.3 and 1.9 m on four
    # posts; on the board at 1.3 m a 0.8 x 0.5 x 0.35 m box, of which the scanner sees the front
    rack = [((2.0, 0.6, 0.04), (1.0, 0.3, z - 0.02)) for z in (0.7, 1.3, 1.9)]
    rack += [((0.04, 0.04, 2.0), (x, y, 1.0)) for x in (0.02, 1.98) for y in (0.02, 0.58)]
    box_ = ((0.8, 0.5, 0.35), (0.6, 0.3, 1.475))  # its top at 1.65 m, from y 0.05 to 0.55
    obj, scene, _ = scanned([*rack, box_], station=(1.0, -2.5, 1.1), res=0.2)
    out = run(obj, scene, model=model_file, candidates=["cylinder"])  # nothing else completes it
    info = out.meta["completion"]
    assert info["finishes"]["loads"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    top = added[np.abs(added[:, 2] - 1.65) < 0.03]
    assert len(top) > 0.7 * 0.8 * 0.5 / info["spacing"] ** 2 / 4  # over the box, at least half as dense as the scan
    assert top[:, 0].min() > 0.15 and top[:, 0].max() < 1.05  # over the box alone
    assert top[:, 1].min() < 0.1 and top[:, 1].max() > 0.5 and top[:, 1].max() < 0.64  # front to back


def test_a_shelf_gets_both_faces_of_its_boards_across_its_depth(model_file):
    # a 2 m long, 0.5 m deep shelf 3 m before a scanner 1.3 m up: 5 cm boards at 0.5 m (its top
    # seen), at 1.3 m (seen at its front edge) and at 2.0 m (its underside seen) on four posts
    posts = [((0.04, 0.04, 2.1), (3.0 + sx * 0.23, sy * 0.98, 1.05)) for sx in (-1, 1) for sy in (-1, 1)]
    boards = [((0.5, 1.92, 0.05), (3.0, 0.0, z - 0.025)) for z in (0.5, 1.3, 2.05)]
    obj, scene, _ = scanned([*posts, *boards], station=(0.0, 0.0, 1.3), res=0.2)
    out = run(obj, scene, model=model_file, candidates=["cylinder"])  # nothing else completes it
    info = out.meta["completion"]
    assert info["method"] == "none" and info["finishes"]["boards"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    on = [np.abs(added[:, 2] - z) < 0.015 for z in (0.45, 1.25, 1.3, 2.05)]
    back = added[:, 0] > 3.15  # the hidden back of the boards, beyond what the scanner saw of them
    for face in on:
        assert (face & back).sum() > 0.5 * 0.1 * 1.9 / info["spacing"] ** 2
    assert np.any(on, axis=0).mean() > 0.9  # what it adds lies on the boards
    assert added[:, 0].max() < 3.27 and added[:, 0].min() > 2.73  # and not beyond the shelf's depth


def test_a_deck_seen_from_below_gets_its_top_cut_back_from_where_a_scanner_saw_through(model_file):
    # a 1.2 x 0.8 m deck 6 cm thick at 2.5 m on four posts, 1.4 m before a scanner 1.3 m up, with
    # a 0.5 x 0.2 m lip on the near half of its right side: its underside is seen, its top is not.
    # The top, carried across the deck's hull reflected across its middle, runs on into the
    # notch beside the lip, where the scanner sees the ceiling: that is cut off, the rest is kept.
    posts = [((0.04, 0.04, 2.47), (2.0 + sx * 0.55, sy * 0.2, 1.235)) for sx in (-1, 1) for sy in (-1, 1)]
    deck, lip = ((1.2, 0.8, 0.06), (2.0, 0.0, 2.5)), ((0.5, 0.2, 0.06), (1.65, -0.5, 2.5))
    obj, scene, _ = scanned([deck, lip, *posts], station=(0.0, 0.0, 1.3), res=0.2, ceiling=3.0)
    out = run(obj, scene, model=model_file, candidates=["cylinder"])  # nothing else completes it
    info = out.meta["completion"]
    assert info["method"] == "none" and info["finishes"]["boards"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    top = added[np.abs(added[:, 2] - 2.53) < 0.015]
    on_deck = (np.abs(top[:, 0] - 2.0) < 0.6) & (np.abs(top[:, 1]) < 0.4)
    assert on_deck.sum() > 0.6 * 1.2 * 0.8 / info["spacing"] ** 2  # most of the deck's top, to its back
    assert top[on_deck, 0].max() > 2.5
    notch = (top[:, 0] > 2.05) & (top[:, 1] < -0.45)
    assert not notch.any()


def test_a_finishing_prior_adds_nothing_twice():
    from dtpipe.stages.complete import _join

    def fill(pred, new):
        n = len(pred)
        return {"pred": np.asarray(pred, float), "normals": np.zeros((n, 3)), "idx": np.zeros(n, int),
                "far": np.ones(n, bool), "new": np.asarray(new), "oriented": np.zeros(n, bool), "plausible": 1.0}  # fmt: skip

    mirrored = fill([[0, 0, 0], [1, 0, 0]], [True, False])
    levels = fill([[0.01, 0, 0], [1.01, 0, 0], [3, 0, 0]], [True, True, True])
    out = _join(mirrored, levels, 0.05)
    # the level's point beside an added one is neither added nor counted as seen; the one beside
    # a point the mirror does not add (seen) is added; so is the one far from both
    np.testing.assert_array_equal(out["new"], [True, False, False, True, True])
    np.testing.assert_array_equal(out["far"] & ~out["new"], [False, True, False, False, False])
    assert out["finish_added"] == 2 and len(out["pred"]) == 5


def test_a_slab_gets_its_underside_whatever_the_self_check_chose(model_file):
    # the table of the test above, with a candidate that explains nothing of it: it stays as
    # scanned but for the underside of its top; told to add nothing (select: none), nothing
    legs = [((0.06, 0.06, 0.69), (3.0 + sx * 0.49, sy * 0.29, 0.345)) for sx in (-1, 1) for sy in (-1, 1)]
    obj, scene, _ = scanned([((1.2, 0.8, 0.06), (3.0, 0.0, 0.72)), *legs])
    out = run(obj, scene, model=model_file, candidates=["cylinder"])
    info = out.meta["completion"]
    assert info["method"] == "none" and info["finishes"]["undersides"] == info["added"] > 0
    added = out.points[len(obj) :].astype(np.float64)
    assert np.abs(added[:, 2] - 0.69).max() < 0.02 and (out.normals[len(obj) :, 2] < -0.9).mean() > 0.95
    untouched = run(obj, scene, model=model_file, select="none")
    assert len(untouched) == len(obj) and untouched.meta["completion"]["finishes"] == {}
