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
