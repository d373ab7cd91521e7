"""dtpipe.meshes: what decimation and meshing leave is repaired, and the check finds what is left."""

from __future__ import annotations

import numpy as np

from dtpipe import meshes

SQUARE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)


def test_clean_drops_degenerate_duplicate_and_back_to_back_faces_and_unused_vertices():
    v = np.vstack([SQUARE, [[5, 5, 5], [0.5, 0, 0]]])
    f = np.array([[0, 1, 2], [0, 2, 3], [2, 1, 0], [0, 2, 1], [0, 0, 3], [0, 5, 1], [1, 2, 0]])
    # (2,1,0) is (0,1,2) back to back; (0,2,1) and (1,2,0) repeat it; (0,0,3) repeats a vertex;
    # (0,5,1) has no area; vertex 4 is unused
    assert meshes.problems(v, f, None) == ["2 degenerate faces", "3 duplicate faces"]
    cv, cf, (tag,) = meshes.clean(v, f, np.arange(len(v)))
    assert cf.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert tag.tolist() == [0, 1, 2, 3] and len(cv) == 4
    n = meshes.vertex_normals(cv, cf)
    np.testing.assert_allclose(n, [[0, 0, 1]] * 4, atol=1e-6)
    assert meshes.problems(cv, cf, n) == []


def test_a_vertex_whose_faces_cancel_still_gets_a_unit_normal():
    v = np.vstack([SQUARE, [[2, 0, 0]]])
    f = np.array([[0, 1, 2], [0, 2, 1], [1, 4, 2]])  # a triangle back to back with itself, and one more
    n = meshes.vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(n[[0, 1, 2, 4]], axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(n[3], [0, 0, 1])  # used by no face


def test_problems_names_non_unit_normals_and_non_finite_vertices():
    v = SQUARE.copy()
    v[3] = np.nan
    n = np.zeros((4, 3))
    assert meshes.problems(v, np.array([[0, 1, 2]]), n) == [
        "1 vertices not finite",
        "4 normals not of unit length",
    ]


def test_scan_colors_prefers_colour_then_intensity_on_the_given_grey_scale():
    rgb = np.array([[10, 20, 30], [200, 100, 0]], np.uint8)
    assert meshes.scan_colors(rgb, np.array([0.0, 1.0])).tolist() == rgb.tolist()
    grey = meshes.scan_colors(None, np.array([0.0, 50.0, 100.0, 400.0]), limits=(0.0, 100.0))
    assert grey[:, 0].tolist() == [0, 128, 255, 255] and (grey == grey[:, :1]).all()
    spread = meshes.scan_colors(None, np.linspace(0, 1000, 1001))  # default: 1st..99th percentile
    assert spread[0, 0] == 0 and spread[-1, 0] == 255 and spread[500, 0] == 128
    assert meshes.scan_colors(None, None) is None


def _stage(name, *inputs, **params):
    from dtpipe import registry
    from dtpipe.config import validated

    st = registry.get(name)
    return st.run(tuple(inputs), validated(st.config, params))


def test_mesh_and_decimate_carry_the_scans_colour_to_each_vertex():
    from dtpipe.artifacts import PointCloud

    rng = np.random.default_rng(3)
    p = rng.normal(size=(20000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    colors = np.where(p[:, 2:] > 0, [[220, 30, 30]], [[30, 30, 220]]).astype(np.uint8)  # red top, blue bottom
    cloud = PointCloud(points=p, normals=p, colors=colors, name="ball")
    mesh = _stage("mesh", cloud, depth=6)
    v, c = mesh.vertices, mesh.vertex_colors
    assert c is not None and c.shape == (len(v), 3)
    top, bottom = v[:, 2] > 0.2, v[:, 2] < -0.2
    assert (c[top] == [220, 30, 30]).all() and (c[bottom] == [30, 30, 220]).all()
    small = _stage("decimate", mesh, target_reduction=0.8)
    assert len(small.faces) < 0.3 * len(mesh.faces) and small.vertex_colors.shape == (len(small.vertices), 3)
    top, bottom = small.vertices[:, 2] > 0.2, small.vertices[:, 2] < -0.2
    assert (small.vertex_colors[top] == [220, 30, 30]).all()
    assert (small.vertex_colors[bottom] == [30, 30, 220]).all()
    # intensity alone: grey on the scene's range that segment recorded
    grey = PointCloud(
        points=p, normals=p, intensity=(p[:, 2] + 1) * 50, name="ball", meta={"intensity_range": [0, 100]}
    )
    c = _stage("mesh", grey, depth=6).vertex_colors
    assert (c == c[:, :1]).all() and c[:, 0].min() < 40 and c[:, 0].max() > 215
    assert _stage("mesh", cloud.replace(colors=None), depth=6).vertex_colors is None


def test_slivers_that_rounding_could_flatten_are_cleaned_and_what_is_kept_stays_clean():
    # 0.5, 4 and 10.2 nanometres high
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 5e-10, 0], [0.5, 4e-9, 0], [0.5, 1.02e-8, 0]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])
    assert meshes.problems(v, f, None) == ["1 degenerate faces"]  # what a reader would call flat
    _, kept, _ = meshes.clean(v, f)
    assert len(kept) == 1  # clean keeps only the face 10 nanometres high
    rng = np.random.default_rng(0)
    shaken = v + rng.uniform(-5e-10, 5e-10, v.shape)  # the OBJ writer's 9 decimals move a vertex this much
    assert meshes.problems(shaken, np.array([[0, 1, 4]]), None) == []
