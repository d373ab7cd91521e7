"""The shape priors of the `complete` stage on hand-made partial scans with known surfaces."""

from __future__ import annotations

import numpy as np
import pytest

from dtpipe.stages import _priors


def tank_surface(n: int, seed: int = 0, r: float = 0.6, dome: float = 0.25) -> np.ndarray:
    """n points (n, 3) on a tank at (2, 1): a shell of radius r (0.6 m) from 0.3 to 1.8 m, a dome
    (0.25 m) high on it, and four 8 cm legs just inside the shell down to the floor."""
    rng = np.random.default_rng(seed)
    part = rng.choice(3, n, p=[0.7, 0.2, 0.1])
    a = rng.uniform(0, 2 * np.pi, n)
    shell = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(0.3, 1.8, n)]
    u = np.sqrt(rng.uniform(0, 1, n))  # radius / r on the dome, uniform by area in plan
    cap = np.c_[r * u * np.cos(a), r * u * np.sin(a), 1.8 + dome * np.sqrt(1 - u**2)]
    leg = rng.integers(0, 4, n) * (np.pi / 2) + np.pi / 4
    legs = np.c_[(r - 0.1) * np.cos(leg) + rng.uniform(-0.04, 0.04, n),
                 (r - 0.1) * np.sin(leg) + rng.uniform(-0.04, 0.04, n), rng.uniform(0.0, 0.3, n)]  # fmt: skip
    p = np.where((part == 0)[:, None], shell, np.where((part == 1)[:, None], cap, legs))
    return p + [2.0, 1.0, 0.0]


def off_tank(p: np.ndarray, r: float = 0.6, dome: float = 0.25) -> np.ndarray:
    """Distance (m,) of points from the tank's shell, dome and bottom (legs aside)."""
    q = p - [2.0, 1.0, 0.0]
    rho = np.linalg.norm(q[:, :2], axis=1)
    shell = np.where(q[:, 2] <= 1.8, np.abs(rho - r), np.inf)
    u = np.clip(rho / r, 0, 1)
    cap = np.where(q[:, 2] >= 1.8, np.abs(q[:, 2] - (1.8 + dome * np.sqrt(1 - u**2))), np.inf)
    below = np.where(q[:, 2] < 0.3, np.abs(rho - r), np.inf)  # where the legs stand: the shell's line
    bottom = np.where(rho <= r, np.abs(q[:, 2] - 0.3), np.inf)
    return np.minimum(np.minimum(shell, cap), np.minimum(below, bottom))


def test_the_cylinder_prior_revolves_the_scanned_profile_round_the_hidden_side():
    whole = tank_surface(6000)
    seen = whole[whole[:, 0] < 2.0]  # the half towards a scanner at x < 2
    pts, normals = _priors.cylinder(seen, 0.02)
    back = pts[pts[:, 0] > 2.3]
    assert len(back) > 500  # the far side is there
    # on the shell and the dome, not on a cylinder to the dome's top or a lid across it, and the
    # legs are not revolved into a skirt
    off = off_tank(pts)
    assert np.quantile(off, 0.95) < 0.02 and np.median(off) < 0.01
    assert pts[:, 2].min() > 0.25 and (pts[:, 2] < 0.31).sum() > 500  # closed underneath, above the legs
    above = pts[pts[:, 2] > 2.0]  # the dome's radius there: 0.36 m
    assert len(above) and np.linalg.norm(above[:, :2] - [2.0, 1.0], axis=1).max() < 0.42
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    outward = np.einsum("ij,ij->i", normals[:, :2], pts[:, :2] - [2.0, 1.0])
    assert (outward >= -1e-9).mean() > 0.99


def test_the_cylinder_prior_closes_a_dome_seen_only_from_below():
    """The tank's dome (0.25 m high on a 0.6 m shell) seen only up to 1.95 m, as scanners below it
    see it: the prior goes on along the dome's curve to its apex instead of a flat lid at 1.95 m."""
    whole = tank_surface(8000)
    seen = whole[(whole[:, 0] < 2.0) & (whole[:, 2] < 1.95)]
    pts, normals = _priors.cylinder(seen, 0.02)
    off = off_tank(pts)  # a flat lid at 1.95 m: p95 6.7 cm, 11 cm at most
    assert np.quantile(off, 0.95) < 0.03 and off.max() < 0.05
    assert pts[:, 2].max() > 2.0  # the apex is at 2.05 m
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # a flat-topped drum keeps its flat lid, at its top, however a stray return over it lies
    drum = whole[whole[:, 2] <= 1.8]
    drum = np.r_[drum[drum[:, 0] < 2.0], [[1.7, 1.0, 1.85]]]
    flat, _ = _priors.cylinder(drum, 0.02)
    assert abs(flat[:, 2].max() - 1.8) < 0.01 and (np.abs(flat[:, 2] - flat[:, 2].max()) < 1e-9).sum() > 500


def test_the_cylinder_prior_fits_a_deep_dome_from_its_lower_half():
    """A dome half as deep as its shell's 1 m radius, seen to 0.3 m above its base, as a scanner below
    it sees it: the head's base and depth are fitted together, so the apex stands where it does
    (from the last band at 98 % of the full radius, 10 cm above the base, the apex fell 9 cm short)."""
    whole = tank_surface(30000, r=1.0, dome=0.5)
    seen = whole[(whole[:, 0] < 2.0) & (whole[:, 2] < 2.1)]
    pts, _ = _priors.cylinder(seen, 0.02)
    assert abs(pts[:, 2].max() - 2.3) < 0.03
    off = off_tank(pts, r=1.0, dome=0.5)
    assert np.quantile(off, 0.95) < 0.02 and off.max() < 0.04


def test_the_cylinder_prior_refuses_points_on_no_arc():
    rng = np.random.default_rng(1)
    wall = np.c_[rng.uniform(0, 2, 500), np.zeros(500), rng.uniform(0, 1, 500)]  # a flat panel
    pts, normals = _priors.cylinder(wall, 0.02)
    assert len(pts) == 0 and normals.shape == (0, 3)


def test_the_cylinder_prior_is_no_vessel_for_a_table():
    """A 1.6 x 0.8 m table top 5 cm thick on four legs: its top's points spread round any axis,
    its legs stand at four azimuths; no surface of revolution explains it."""
    rng = np.random.default_rng(2)
    top = np.c_[rng.uniform(-0.8, 0.8, 3000), rng.uniform(-0.4, 0.4, 3000), rng.uniform(0.7, 0.75, 3000)]
    corner = rng.integers(0, 4, 800)
    legs = np.c_[np.where(corner % 2, 0.7, -0.7), np.where(corner // 2, 0.3, -0.3), rng.uniform(0, 0.7, 800)]
    pts, _ = _priors.cylinder(np.concatenate([top, legs]), 0.02)
    assert len(pts) == 0


def grid(x: tuple, y: tuple, z: tuple, step: float = 0.02) -> np.ndarray:
    """Points `step` apart on an axis-aligned rectangle (one of x, y, z a single value)."""
    axes = [np.arange(a[0], a[1] + 1e-9, step) if len(a) == 2 else np.array(a) for a in (x, y, z)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def rack(seen_depth: float) -> np.ndarray:
    """A 2 x 0.5 m rack: four 4 cm posts to 1.6 m and boards at 0.4, 0.9 and 1.6 m, of whose tops a
    scanner in front (y < 0) sees only the `seen_depth` nearest it; the top board's top is unseen."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 1.6)) for x in (0.0, 1.96) for y in (0.0, 0.5)]
    posts += [grid((x,), (0.0, 0.5), (0.0, 1.6), 0.04) for x in (0.0, 2.0)]  # the side frames
    boards = [grid((0.0, 2.0), (0.0, seen_depth), (z,)) for z in (0.4, 0.9)]
    boards += [grid((0.0, 2.0), (0.0,), (z - 0.03, z)) for z in (0.4, 0.9, 1.6)]  # their front edges
    return np.concatenate(posts + boards)


def test_the_levels_carry_each_board_of_a_rack_across_it():
    pts, normals, parts = _priors.levels(rack(seen_depth=0.1), 0.02)
    np.testing.assert_allclose(np.abs(normals), np.broadcast_to([0, 0, 1.0], normals.shape))
    up = normals[:, 2] > 0
    for z in (0.4, 0.9, 1.6):  # every board, the top one found at the rack's top edge
        board = pts[up & (np.abs(pts[:, 2] - z) < 0.02)]
        assert len(np.unique(parts[up & (np.abs(pts[:, 2] - z) < 0.02)])) == 1
        assert board[:, 1].max() > 0.45 and board[:, 0].max() > 1.9 and board[:, 0].min() < 0.1  # to the back
        assert board[:, 1].min() > -0.03 and board[:, 1].max() < 0.53  # and no farther
        # its front edge stops 3 cm down: a board, with an underside (a level of its own)
        under = pts[~up & (np.abs(pts[:, 2] - (z - 0.03)) < 0.021)]
        assert len(under) > 0.9 * len(board)
    assert len(np.unique(parts)) == 6


def test_the_levels_stop_at_a_wall_rising_from_them():
    """A desk 0.6 m deep at 0.8 m in front of a cabinet 2 m tall: the desk's level does not run on
    into the cabinet, whose top is its own level."""
    desk = grid((0.0, 1.0), (0.0, 0.6), (0.8,))
    front = grid((0.0, 1.0), (0.0,), (0.0, 0.8))
    cabinet = grid((0.0, 1.0), (0.6,), (0.8, 2.0))  # its front, rising from the desk
    sides = np.concatenate([grid((x,), (0.0, 1.0), (0.0, 2.0), 0.04) for x in (0.0, 1.0)])
    rim = grid((0.0, 1.0), (1.0,), (1.9, 2.0))  # the top of its back, seen over it
    pts, _, _ = _priors.levels(np.concatenate([desk, front, cabinet, sides, rim]), 0.02)
    low = pts[np.abs(pts[:, 2] - 0.8) < 0.05]
    assert len(low) and low[:, 1].max() < 0.66 and low[:, 1].max() > 0.55
    top = pts[np.abs(pts[:, 2] - 2.0) < 0.05]
    assert top[:, 1].min() < 0.05 and top[:, 1].max() > 0.95  # the top spans the whole footprint


def test_a_table_top_gets_its_underside_and_a_cabinet_none():
    """A 1.6 x 0.8 m top 6 cm thick at 0.75 m on four legs inset 5 cm, seen from above: its top,
    its edges on the scanner's two sides and the legs. The edge stops 6 cm down: a slab, whose
    underside the level adds (normals down). A cabinet's sides run on down: no underside."""
    top = grid((0.0, 1.6), (0.0, 0.8), (0.75,))
    edges = [grid((0.0, 1.6), (0.0,), (0.69, 0.75)), grid((0.0,), (0.0, 0.8), (0.69, 0.75))]
    legs = [grid((x, x + 0.06), (y,), (0.0, 0.69)) for x in (0.05, 1.49) for y in (0.05, 0.75)]
    pts, normals, parts = _priors.levels(np.concatenate([top, *edges, *legs]), 0.02, eye=1.6)
    under = pts[normals[:, 2] < 0]
    assert len(under) and np.allclose(under[:, 2], 0.69, atol=0.021)  # the edge's lowest point
    assert under[:, 0].max() > 1.5 and under[:, 1].max() > 0.7  # the whole top, the unseen half too
    assert len(np.unique(parts[normals[:, 2] < 0])) == 1 and set(np.unique(parts)) > set(parts[normals[:, 2] < 0])
    cabinet = np.concatenate([top, grid((0.0, 1.6), (0.0,), (0.0, 0.75)), grid((0.0,), (0.0, 0.8), (0.0, 0.75))])
    _, normals, _ = _priors.levels(cabinet, 0.02, eye=1.6)
    assert len(normals) and (normals[:, 2] > 0).all()
    _, normals, _ = _priors.levels(np.concatenate([top, *edges, *legs]), 0.02, eye=0.5)  # seen from below
    assert (normals[:, 2] > 0).all()


def shelf() -> np.ndarray:
    """A 3 x 0.6 m shelf, 4 cm boards on four posts to 2.2 m, scanned from the front (y < 0) at
    1.45 m: the board at 0.5 m seen from above on its front third, the one at 1.44 m only at its
    front edge (its top met at grazing angles), the one at 2.0 m from below on its front third;
    a box 0.4 m wide on the lowest board, seen in front and on top; and a foot sticking out 15
    cm in front of a post at the floor."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.2)) for x in (0.0, 2.96) for y in (0.0, 0.6)]
    boards = [grid((0.04, 2.96), (0.0, 0.2), (0.5,)), grid((0.04, 2.96), (0.0, 0.2), (1.96,))]
    boards += [grid((0.04, 2.96), (0.0,), (z - 0.04, z), 0.01) for z in (0.5, 1.44, 2.0)]  # their front edges
    box = [grid((1.0, 1.4), (0.1,), (0.5, 0.8)), grid((1.0, 1.4), (0.1, 0.5), (0.8,))]
    foot = grid((0.0, 0.04), (-0.15, 0.0), (0.0, 0.04))
    return np.concatenate(posts + boards + box + [foot])


def test_boards_carry_each_board_across_the_shelf_both_faces():
    pts, normals, parts = _priors.boards(shelf(), 0.02, eye=1.45)
    np.testing.assert_allclose(np.abs(normals), np.broadcast_to([0, 0, 1.0], normals.shape))
    for bottom, top in ((0.46, 0.5), (1.4, 1.44), (1.96, 2.0)):
        for z, up in ((top, True), (bottom, False)):
            face = pts[((normals[:, 2] > 0) == up) & (np.abs(pts[:, 2] - z) < 0.021)]
            assert len(face) > 2000, (z, up)  # 3 x 0.6 m, 2 cm apart: 4,500
            assert face[:, 1].max() > 0.55 and face[:, 0].min() < 0.1 and face[:, 0].max() > 2.9  # to the back  # fmt: skip
            assert face[:, 1].min() > -0.03 and face[:, 1].max() < 0.65  # and no farther (not to the foot)
        board = (pts[:, 2] > bottom - 0.03) & (pts[:, 2] < top + 0.03)
        assert len(np.unique(parts[board])) == 1  # both faces judged as one
    assert len(np.unique(parts)) == 3
    assert not (np.abs(pts[:, 2] - 0.8) < 0.03).any()  # the box's top spans no shelf


def test_boards_find_a_board_at_the_scanners_height_under_boxes_standing_flush_on_it():
    """A 3 x 0.6 m shelf: a 4 cm board at 1.36 m seen only at its front edge from the scanners'
    height, with grazing returns off the front 3 cm of its top (its edge's normals turn every way
    between), and boxes standing on half of it 1 cm behind its edge (no gap above the edge there).
    Both faces are carried to the back, as one board; the boxes make none."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.0)) for x in (0.0, 2.96) for y in (0.0, 0.6)]
    edge = grid((0.04, 2.96), (0.0,), (1.32, 1.36), 0.01)
    top = grid((0.04, 2.96), (0.005, 0.03), (1.36,), 0.01)
    boxes = [grid((x, x + 0.7), (0.01,), (1.36, 1.7), 0.01) for x in (0.2, 1.6)]
    pts, normals, parts = _priors.boards(np.concatenate(posts + [edge, top] + boxes), 0.01, eye=1.45)
    assert len(np.unique(parts)) == 1
    for z, up in ((1.36, True), (1.32, False)):
        face = pts[((normals[:, 2] > 0) == up) & (np.abs(pts[:, 2] - z) < 0.011)]
        assert len(face) > 0.8 * 2.9 * 0.6 / 0.01**2  # 17,400 a spacing apart
        assert face[:, 1].max() > 0.55 and face[:, 1].min() > -0.03 and face[:, 1].max() < 0.65
    assert np.isin(np.round(pts[:, 2], 3), [1.32, 1.36]).all()


def test_boards_carry_a_board_seen_only_at_the_racks_end_across_the_board_that_spans_it():
    """A 3 x 0.8 m rack seen end on (from x > 3): its 4 cm bottom board's top seen along all its
    length, the two boards above it only at their edges along the end (x = 3). Each spans the
    rack as the bottom board does, both faces; a 4 cm edge across the rack away from its end (a
    box's lid), or one at the end twice as thick, makes none."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.2)) for x in (0.0, 2.96) for y in (0.0, 0.76)]
    bottom = [grid((0.0, 3.0), (0.0, 0.8), (0.5,)), grid((2.98,), (0.0, 0.8), (0.46, 0.5))]
    ends = [grid((2.98,), (0.04, 0.76), (z - 0.04, z), 0.01) for z in (1.2, 1.9)]
    pts, normals, parts = _priors.boards(np.concatenate(posts + bottom + ends), 0.02, eye=1.0)
    assert len(np.unique(parts)) == 3
    for lo, hi in ((1.16, 1.2), (1.86, 1.9)):
        for z, up in ((hi, True), (lo, False)):
            face = pts[((normals[:, 2] > 0) == up) & (np.abs(pts[:, 2] - z) < 0.011)]
            assert len(face) > 0.8 * 3.0 * 0.8 / 0.02**2, (z, up)  # 6,000 a spacing apart
            assert face[:, 0].min() < 0.1 and face[:, 0].max() > 2.9 and np.ptp(face[:, 1]) > 0.7
    lid = grid((1.3,), (0.04, 0.76), (1.5, 1.54), 0.01)
    thick = grid((2.98,), (0.04, 0.76), (1.52, 1.62), 0.01)
    pts, _, parts = _priors.boards(np.concatenate(posts + bottom + [lid, thick]), 0.02, eye=1.0)
    assert len(np.unique(parts)) == 1 and not (pts[:, 2] > 0.6).any()
    # a top frame's 3 cm end rail seen from afar, one return high (a thin board's edge): none
    y = np.arange(0.05, 0.75, 0.03)
    rail = np.c_[np.full_like(y, 2.99), y, 2.2 - 0.03 * np.random.default_rng(0).uniform(0.0, 1.0, len(y))]
    pts, _, parts = _priors.boards(np.concatenate(posts + bottom + [rail]), 0.02, eye=1.0)
    assert len(np.unique(parts)) == 1 and not (pts[:, 2] > 0.6).any()


def test_boards_take_an_edge_along_the_front_as_thick_as_the_racks_board_for_another():
    """A 3 x 0.6 m rack: its 4 cm bottom board seen from above all over, and a board at the
    scanners' height seen only at its front edge along 0.7 m (under `BOARD_SPAN`): as thick as
    the bottom board and along the front within it, it spans the rack as that board does. An
    edge there twice as thick, or as thick but 30 cm back from the front, is none."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.0)) for x in (0.0, 2.96) for y in (0.0, 0.56)]
    bottom = [grid((0.0, 3.0), (0.0, 0.6), (0.5,)), grid((0.0, 3.0), (0.0,), (0.46, 0.5), 0.01)]

    def boards_at_1_4(lo: float, y: float) -> np.ndarray:
        edge = grid((0.5, 1.2), (y,), (lo, 1.4), 0.01)
        pts, normals, _ = _priors.boards(np.concatenate(posts + bottom + [edge]), 0.02, eye=1.45)
        return pts[(pts[:, 2] > 1.2) & (pts[:, 2] < 1.5)]

    board = boards_at_1_4(1.36, 0.0)
    assert len(board) > 0.8 * 2 * 3.0 * 0.6 / 0.02**2  # both faces, 4,500 each a spacing apart
    assert board[:, 0].min() < 0.1 and board[:, 0].max() > 2.9 and np.ptp(board[:, 1]) > 0.55
    assert np.isin(np.round(board[:, 2], 3), [1.36, 1.4]).all()
    assert len(boards_at_1_4(1.3, 0.0)) == 0 and len(boards_at_1_4(1.36, 0.3)) == 0


def test_boards_end_where_their_faces_do_not_at_the_posts_standing_proud_of_them():
    """A 3 x 0.6 m shelf whose four posts stand 8 cm proud of its boards in front and behind,
    its boards at 0.4 and 0.9 m seen from above all over: each board's faces end within a
    spacing of its returns, not at the posts' faces."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 1.2)) for x in (0.0, 2.96) for y in (-0.08, 0.68)]
    posts += [grid((x,), (-0.08, 0.68), (0.0, 1.2), 0.04) for x in (0.0, 3.0)]
    boards = [grid((0.04, 2.96), (0.0, 0.6), (z,)) for z in (0.4, 0.9)]
    boards += [grid((0.04, 2.96), (0.0,), (z - 0.03, z), 0.01) for z in (0.4, 0.9)]
    pts, _, parts = _priors.boards(np.concatenate(posts + boards), 0.02, eye=1.45)
    assert len(np.unique(parts)) == 2
    assert pts[:, 1].min() > -0.03 and pts[:, 1].max() < 0.63  # not out to the posts at -0.08 and 0.68
    assert pts[:, 1].max() > 0.57 and pts[:, 0].min() < 0.1 and pts[:, 0].max() > 2.9


def test_boards_count_a_boards_edge_with_its_face_along_the_object():
    """A 3 x 0.6 m shelf's 4 cm board at 1.9 m, above the scanner: seen from below on its first
    0.7 m (a neighbour hides the rest) and at its front edge over 0.8 m further on; each shows it
    along less than `BOARD_SPAN` of the shelf, together along more, so it is a board, carried to
    the back. Face and edge along the same 0.7 m are none."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.2)) for x in (0.0, 2.96) for y in (0.0, 0.6)]
    under = grid((0.04, 0.7), (0.0, 0.3), (1.9,))

    def board_of(*edges: tuple[float, float]) -> np.ndarray:
        pts, normals, _ = _priors.boards(np.concatenate(posts + [under] + [grid(e, (0.0,), (1.9, 1.94), 0.01)
                                                                            for e in edges]), 0.02, eye=1.5)  # fmt: skip
        return pts[np.abs(pts[:, 2] - 1.92) < 0.03]

    board = board_of((1.5, 2.3))
    assert len(board) > 0.8 * 2 * 2.9 * 0.6 / 0.02**2  # both faces, 8,700 each a spacing apart
    assert board[:, 1].max() > 0.55 and board[:, 0].min() < 0.1 and board[:, 0].max() > 2.9
    assert len(board_of((0.04, 0.7))) == 0


def far_rack(pieces: tuple[float, float] = (0.0, 3.9), inset: float = 0.0) -> np.ndarray:
    """A 3.9 x 0.9 m rack seen from afar in front (y < 0) and at its end (x = 0): 5 cm decks at
    0.74, 1.38 and 2.0 m of which the scan shows only pieces of the front edge 6 cm long every 50 cm
    between x = `pieces` (`inset` behind the front), boxes set back 20 cm on them (their fronts),
    the end frame across its depth, and sparse streaks of strays 2-25 cm behind it (mixed pixels
    between it and the wall, each streak 4 returns a centimetre apart, so none is a lone stray)."""
    rng = np.random.default_rng(3)
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.6)) for x in (0.0, 3.86) for y in (0.0, 0.9)]
    frame = [grid((0.0,), (0.0, 0.9), (0.0, 2.6))]
    edges = [grid((x, x + 0.06), (inset,), (z - 0.05, z), 0.01) for z in (0.74, 1.38, 2.0)
             for x in np.arange(pieces[0] + 0.1, pieces[1] - 0.1, 0.5)]  # fmt: skip
    boxes = [grid((x, x + 0.6), (0.2,), (z, z + 0.4)) for z in (0.74, 1.38, 2.0) for x in (0.2, 1.1, 2.0, 2.9)]
    start = np.c_[rng.uniform(0.0, 3.9, 60), rng.uniform(0.92, 1.15, 60), rng.uniform(0.3, 2.5, 60)]
    strays = (start[:, None, :] + np.arange(4)[None, :, None] * np.array([0.0, 0.0, 0.01])).reshape(-1, 3)
    return np.concatenate(posts + frame + edges + boxes + [strays])


def test_boards_carry_a_board_seen_from_afar_only_at_pieces_of_its_front_edge_back_to_the_rack():
    pts, normals, parts = _priors.boards(far_rack(), 0.02, eye=1.5)
    assert len(np.unique(parts)) == 3
    for lo, hi in ((0.69, 0.74), (1.33, 1.38), (1.95, 2.0)):
        for z, up in ((hi, True), (lo, False)):
            face = pts[((normals[:, 2] > 0) == up) & (np.abs(pts[:, 2] - z) < 0.011)]
            assert len(face) > 0.6 * 3.9 * 0.9 / 0.02**2, (z, up)  # 8,800 a spacing apart
            assert face[:, 1].min() > -0.03 and face[:, 1].max() > 0.85  # to the back ...
            assert face[:, 1].max() < 0.96  # ... not into the strays behind it
    # pieces along half its length only, or a line of them 20 cm behind the front: no board
    for rack in (far_rack(pieces=(0.0, 1.9)), far_rack(inset=0.2)):
        assert len(_priors.boards(rack, 0.02, eye=1.5)[0]) == 0


def sparse_shelf(underside: np.ndarray) -> np.ndarray:
    """A 1.7 x 0.7 m shelf whose 3 cm top board at 2.0 m is seen from below at the returns
    `underside` (m, 3) and at its front edge on 0.3 m only."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.03)) for x in (0.0, 1.66) for y in (0.0, 0.7)]
    edge = grid((0.6, 0.9), (0.0,), (2.0, 2.03), 0.01)
    return np.concatenate(posts + [underside, edge])


def test_boards_find_a_board_a_sparse_scan_returns_in_lines_far_apart():
    """Five scan lines 30 cm apart, a return every 4 cm 0.32 m back from the front: 45 returns,
    fewer than 0.04 m^2 of returns 2 cm apart hold, make a board across the shelf. Two lines along
    its front 10 cm apart (42 returns) are a rail's underside: none."""
    lines = np.concatenate([grid((x,), (0.0, 0.32), (2.0,), 0.04) for x in (0.2, 0.5, 0.8, 1.1, 1.4)])
    pts, normals, _ = _priors.boards(sparse_shelf(lines), 0.02, eye=1.4)
    under = pts[(normals[:, 2] < 0) & (np.abs(pts[:, 2] - 2.0) < 0.02)]
    assert len(under) and under[:, 0].min() < 0.1 and under[:, 0].max() > 1.6 and under[:, 1].max() > 0.65
    rail = np.array([(x, y, 2.0) for x in np.arange(0.1, 1.6, 0.07) for y in (0.0, 0.1)])
    assert len(_priors.boards(sparse_shelf(rail), 0.02, eye=1.4)[0]) == 0


def far_shelving(front: np.ndarray) -> np.ndarray:
    """A 1.6 x 0.6 m shelving unit on four 5 cm posts to 1.8 m, scanned from afar in front (y < 0):
    the returns `front` (m, 3) along its front, the top of a board at 0.4 m seen from above."""
    posts = [grid((x, x + 0.05), (y, y + 0.05), (0.0, 1.8)) for x in (0.0, 1.55) for y in (0.0, 0.55)]
    return np.concatenate([*posts, grid((0.05, 1.55), (0.0, 0.5), (0.4,), 0.04), front])


def one_high(z: float, rng: np.random.Generator) -> np.ndarray:
    """A 3 cm board's front edge at `z` (its top) seen from afar: one return every 3 cm along the
    front, each at its own height on the edge."""
    x = np.arange(0.08, 1.5, 0.03)
    return np.c_[x, np.zeros_like(x), z - 0.03 * rng.uniform(0.0, 1.0, len(x))]


def test_boards_find_a_thin_board_seen_from_afar_at_its_edge_one_return_high():
    """Boards at 1.2 and 1.75 m that the scan shows only at their 3 cm front edges, one return
    high (too few for an edge's run, `_Levels.edges`), get both faces across the shelving, each
    within a centimetre of the edge's top and bottom. A wall in front returned as sparsely, one
    return every 4 cm at every height, shows no board, nor do such returns 30 cm inside the
    footprint (a sloping panel's)."""
    rng = np.random.default_rng(3)
    pts, normals, parts = _priors.boards(far_shelving(np.concatenate([one_high(1.22, rng), one_high(1.77, rng)])),
                                         0.02, eye=1.45)  # fmt: skip
    assert len(np.unique(parts)) == 2
    for bottom, top in ((1.19, 1.22), (1.74, 1.77)):
        for z, up in ((top, True), (bottom, False)):
            face = pts[((normals[:, 2] > 0) == up) & (np.abs(pts[:, 2] - z) < 0.01)]
            assert len(face) > 0.8 * 1.5 * 0.5 / 0.02**2, (z, up)  # 1,875 a spacing apart
            assert face[:, 1].max() > 0.5 and face[:, 0].min() < 0.1 and face[:, 0].max() > 1.45  # to the back
    assert not (np.abs(pts[:, 2] - 0.4) < 0.1).any()  # the board seen from above shows no edge
    x, z = np.meshgrid(np.arange(0.08, 1.5, 0.04), np.arange(0.5, 1.8, 0.2))
    wall = np.c_[x.ravel(), np.zeros(x.size), z.ravel() + rng.uniform(-0.1, 0.1, x.size)]
    assert len(_priors.boards(far_shelving(wall), 0.02, eye=1.45)[0]) == 0
    x = np.arange(0.08, 1.5, 0.03)  # a panel sloping 3 cm across, inside the footprint, returned as sparsely
    panel = np.c_[x, np.full_like(x, 0.3), 1.19 + 0.03 * np.random.default_rng(3).uniform(0.0, 1.0, len(x))]
    assert len(_priors.boards(far_shelving(panel), 0.02, eye=1.45)[0]) == 0


def test_boards_find_a_thin_boards_edge_on_the_far_side_of_the_footprint_set_back_from_the_posts():
    """The same boards seen from behind the footprint's far side (y > 0), their edges 2.5 cm
    back from the faces of 5 cm posts 0.62 m apart front to back, which the grid of 4 cm cells
    rounds up to 0.64 m: the rim is measured from the footprint's side, not the grid's last
    cell, and both boards are found."""
    rng = np.random.default_rng(3)
    posts = [grid((x, x + 0.05), (y, y + 0.05), (0.0, 1.8)) for x in (0.0, 1.55) for y in (0.0, 0.57)]
    edges = np.concatenate([one_high(1.22, rng), one_high(1.77, rng)]) + [0.0, 0.595, 0.0]
    pts, normals, parts = _priors.boards(np.concatenate([*posts, grid((0.05, 1.55), (0.12, 0.595), (0.4,), 0.04), edges]),
                                         0.02, eye=1.45)  # fmt: skip
    assert len(np.unique(parts)) == 2
    for top in (1.22, 1.77):
        face = pts[(normals[:, 2] > 0) & (np.abs(pts[:, 2] - top) < 0.01)]
        assert len(face) > 0.8 * 1.5 * 0.5 / 0.02**2 and face[:, 1].min() < 0.1  # back to the far posts


def test_boards_span_a_top_seen_only_at_both_its_ends():
    """A 2 x 0.8 m table far from the scanners: its 6 cm top returned only at its edges across
    both ends (too short along the table for a board of its own), its legs below. The top gets
    both faces from end to end; seen at one end alone, none; over a shelf seen from above, once."""
    legs = [grid((x, x + 0.06), (y,), (0.0, 0.9)) for x in (0.05, 1.89) for y in (0.05, 0.69)]
    ends = [grid((x,), (0.0, 0.8), (0.9, 0.96), 0.01) for x in (0.0, 2.0)]
    pts, normals, parts = _priors.boards(np.concatenate(legs + ends), 0.02, eye=1.5)
    assert len(np.unique(parts)) == 1
    for z, up in ((0.96, True), (0.9, False)):
        face = pts[((normals[:, 2] > 0) == up) & (np.abs(pts[:, 2] - z) < 0.011)]
        assert len(face) > 0.8 * 2.0 * 0.8 / 0.02**2, (z, up)  # 4,000 a spacing apart
        assert face[:, 0].min() < 0.05 and face[:, 0].max() > 1.95 and np.ptp(face[:, 1]) > 0.75
    assert len(_priors.boards(np.concatenate(legs + ends[:1]), 0.02, eye=1.5)[0]) == 0
    # with a shelf under it seen from above, the top, seen mostly at one end, is one board, not two
    shelf = [grid((0.0, 2.0), (0.0, 0.8), (0.3,)), grid((0.0, 2.0), (0.0,), (0.26, 0.3), 0.01)]
    ends[1] = grid((2.0,), (0.0, 0.3), (0.9, 0.96), 0.01)
    pts, _, parts = _priors.boards(np.concatenate(legs + ends + shelf), 0.02, eye=1.5)
    assert len(np.unique(parts)) == 2 and len(np.unique(np.round(pts, 4), axis=0)) == len(pts)


def belt(skirt_top: float) -> np.ndarray:
    """A 4 m belt 0.7 m wide, its top at 0.88 m seen from above and its 3 cm edges in front and
    behind; a rail in front from 0.5 to 0.6 m and a frame behind from 0.5 m up to `skirt_top`;
    three brackets 12 cm deep sticking out behind, their tops as high as the belt's."""
    top = grid((0.0, 4.0), (0.0, 0.7), (0.88,))
    edges = [grid((0.0, 4.0), (y,), (0.85, 0.88), 0.01) for y in (0.0, 0.7)]
    frame = [grid((0.0, 4.0), (0.0,), (0.5, 0.6)), grid((0.0, 4.0), (0.7,), (0.5, skirt_top))]
    brackets = []
    for x in (0.3, 2.0, 3.4):
        brackets += [grid((x, x + 0.3), (0.7, 0.82), (0.88,)), grid((x, x + 0.3), (0.82,), (0.7, 0.88)),
                     grid((x,), (0.7, 0.82), (0.7, 0.88)), grid((x + 0.3,), (0.7, 0.82), (0.7, 0.88))]  # fmt: skip
    return np.concatenate([top, *edges, *frame, *brackets])


def test_boards_end_at_a_skirt_hanging_from_them_not_at_what_sticks_out_past_it():
    """A belt carried to its convex hull would run out to the brackets behind it along its whole
    length (12 cm past its frame). The frame hanging from it along that side ends it there, but
    over the brackets; a frame whose top lies 13 cm under the belt (boxes standing under a deck)
    ends nothing, and nor do the fronts of boxes reaching up to a shelf's deck seen only at its
    front edge, which runs on past them."""

    def far(pts: np.ndarray) -> np.ndarray:  # the belt's top more than 6 cm past its frame
        return pts[(pts[:, 1] > 0.76) & (np.abs(pts[:, 2] - 0.88) < 0.02)]

    pts, _, _ = _priors.boards(belt(skirt_top=0.8), 0.02, eye=1.5)
    assert len(pts) and pts[:, 0].max() > 3.9 and pts[:, 1].max() > 0.8  # the belt, and over the brackets
    out = far(pts)
    assert len(out) and all(any(x - 0.1 <= p <= x + 0.4 for x in (0.3, 2.0, 3.4)) for p in out[:, 0])
    pts, _, _ = _priors.boards(belt(skirt_top=0.72), 0.02, eye=1.5)
    out = far(pts)
    assert (out[:, 0] > 0.8).any() and ((out[:, 0] > 1.0) & (out[:, 0] < 1.8)).any()  # carried past it
    boxes = grid((0.1, 2.9), (0.1,), (0.54, 1.39))  # fronts 10 cm back, tops 1 cm under the deck over them
    pts, _, _ = _priors.boards(np.concatenate([shelf(), boxes]), 0.02, eye=1.45)
    deck = pts[np.abs(pts[:, 2] - 1.44) < 0.021]
    assert len(deck) and deck[:, 1].min() < 0.02  # its front edge runs on past them, and the deck with it


def test_boards_take_a_rail_seen_from_below_for_none():
    """A rack's 4 cm top rail along its front at 2.3 m, seen from below (its underside and front
    face): no board, where a board seen from below on its front 20 cm is one."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.4)) for x in (0.0, 2.96) for y in (0.0, 0.76)]
    boards = [grid((0.0, 3.0), (0.0,), (z - 0.04, z), 0.01) for z in (0.7, 1.4)]
    rail = [grid((0.0, 3.0), (0.0, 0.04), (2.3,), 0.01), grid((0.0, 3.0), (0.0,), (2.3, 2.34), 0.01)]
    pts, _, _ = _priors.boards(np.concatenate(posts + boards + rail), 0.02, eye=1.2)
    assert len(pts) and not (pts[:, 2] > 2.0).any()
    board = [grid((0.0, 3.0), (0.0, 0.2), (2.3,)), grid((0.0, 3.0), (0.0,), (2.3, 2.34), 0.01)]
    pts, _, _ = _priors.boards(np.concatenate(posts + boards + board), 0.02, eye=1.2)
    assert np.ptp(pts[np.abs(pts[:, 2] - 2.3) < 0.05, 1]) > 0.7  # carried to the back


def test_boards_leave_a_cabinet_a_flange_and_a_sloping_panel_alone():
    """A cabinet (sides running from its top to the floor) has no board; nor has the 5 cm flange
    of a column (under a third of the object's length), nor a console whose panel slopes at 70
    degrees across its width (each cell holds a short run of it, on no upright face, and the
    panel goes on down beside it), nor pipes or beams side by side."""
    cabinet = np.concatenate([grid((0.0, 1.0), (0.0, 0.6), (1.2,)), grid((0.0, 1.0), (0.0,), (0.0, 1.2)),
                              grid((0.0,), (0.0, 0.6), (0.0, 1.2))])  # fmt: skip
    assert len(_priors.boards(cabinet, 0.02, eye=1.5)[0]) == 0
    column = np.concatenate([grid((0.0, 0.2), (0.0,), (0.0, 1.5)), grid((-0.1, 0.3), (-0.05,), (0.8, 0.85)),
                             grid((1.0, 3.0), (0.0,), (0.0, 0.05))])  # fmt: skip
    pts, _, _ = _priors.boards(column, 0.02, eye=1.5)
    assert not (np.abs(pts[:, 2] - 0.8) < 0.06).any()
    u, x = np.meshgrid(np.arange(0.0, 0.3, 0.005), np.arange(0.0, 2.0, 0.02), indexing="ij")
    panel = np.c_[x.ravel(), u.ravel() * np.cos(np.radians(70)), 1.0 + u.ravel() * np.sin(np.radians(70))]
    console = np.concatenate([panel, grid((0.0, 2.0), (0.0,), (0.0, 0.98)), grid((0.0, 2.0), (0.12, 0.6), (1.3,))])
    assert len(_priors.boards(console, 0.02, eye=1.5)[0]) == 0
    # pipes side by side above the scanners, seen from below: their bottoms make a level, their
    # sides no upright edge, so no board
    a, x = np.meshgrid(np.linspace(np.pi, 2 * np.pi, 40), np.arange(0.0, 3.0, 0.02), indexing="ij")
    pipes = np.concatenate([np.c_[x.ravel(), y + 0.05 * np.cos(a.ravel()), 2.1 + 0.05 * np.sin(a.ravel())]
                            for y in np.arange(0.0, 0.75, 0.15)])  # fmt: skip
    posts = np.concatenate([grid((x, x + 0.06), (0.3,), (0.0, 2.2)) for x in (0.0, 2.94)])
    assert len(_priors.boards(np.concatenate([pipes, posts]), 0.02, eye=1.5)[0]) == 0
    # a row of beams above the scanners, each one's face seen through the gaps: every face an
    # edge with open space below, but a board's inside holds no returns (`hollow`)
    beams = [grid((0.0, 3.0), (y,), (2.0, 2.1)) for y in (0.0, 0.15, 0.3, 0.45, 0.6)]
    assert len(_priors.boards(np.concatenate([*beams, posts]), 0.02, eye=1.5)[0]) == 0


def conveyor(far_face: bool) -> np.ndarray:
    """A 3 m conveyor: two box-section rails 10 cm wide from 0.5 to 0.9 m (y 0-0.1 and 0.6-0.7)
    and the deck's top at 0.85 m between them, on legs; seen from y < 0 and above: the near
    rail's outer face and top, the deck, the far rail's top and, if `far_face`, its outer face."""
    rails = [grid((0.0, 3.0), (0.0, 0.1), (0.9,)), grid((0.0, 3.0), (0.6, 0.7), (0.9,)), grid((0.0, 3.0), (0.0,), (0.5, 0.9))]
    rails += [grid((0.0, 3.0), (0.7,), (0.5, 0.9))] if far_face else []
    deck = grid((0.0, 3.0), (0.12, 0.58), (0.85,))
    legs = [grid((x, x + 0.06), (y,), (0.0, 0.48)) for x in (0.1, 2.84) for y in (0.02, 0.62)]
    return np.concatenate(rails + [deck] + legs)


def test_beams_close_a_conveyors_rails_behind_and_under():
    """Each rail seen on its outer face and its top gets its hidden inner face (10 cm behind,
    0.5 to 0.9 m) and its bottom (at 0.5 m, under its top), as one beam each, along the rail."""
    pts, normals, parts = _priors.beams(conveyor(far_face=True), 0.02)
    assert len(np.unique(parts)) == 2
    for y_face, y_back, inward in ((0.0, 0.1, 1.0), (0.7, 0.6, -1.0)):
        back = pts[np.isclose(normals[:, 1], inward)]
        back = back[np.abs(back[:, 1] - y_back) < 0.05]
        assert len(back) > 0.8 * 3.0 * 0.4 / 0.02**2 / 2  # 1,500 a spacing apart, half of it
        assert np.abs(back[:, 1] - y_back).max() < 0.025 and back[:, 2].min() < 0.52 and back[:, 2].max() > 0.87
        assert np.ptp(back[:, 0]) > 2.8
        bottom = pts[np.isclose(normals[:, 2], -1) & (np.abs(pts[:, 1] - (y_face + y_back) / 2) < 0.06)]
        assert len(bottom) and np.allclose(bottom[:, 2], 0.5, atol=0.02)
    one = _priors.beams(conveyor(far_face=False), 0.02)
    assert len(np.unique(one[2])) == 1 and (one[0][:, 1] < 0.2).all()  # the far rail's face unseen: no beam


def test_beams_give_a_conveyors_far_rail_seen_without_its_top_the_near_ones_section():
    """The far rail's outer face seen from far off, its top not at all (a grazing angle): its
    twin, the near rail's section mirrored across the mid-plane between the two faces, closes
    its back (at 0.6 m, facing the deck), bottom (0.5 m) and top (0.9 m) along the rail. A far
    side whose face runs down to the floor (a block beside the rail) gets none."""
    near = [grid((0.0, 3.0), (0.0, 0.1), (0.9,)), grid((0.0, 3.0), (0.0,), (0.5, 0.9))]
    deck = grid((0.0, 3.0), (0.12, 0.58), (0.85,))
    legs = [grid((x, x + 0.06), (y,), (0.0, 0.48)) for x in (0.1, 2.84) for y in (0.02, 0.62)]
    far_face = grid((0.0, 3.0), (0.7,), (0.5, 0.9), 0.04)  # sparser: farther from the scanner
    pts, normals, parts = _priors.beams(np.concatenate([*near, far_face, deck, *legs]), 0.02)
    assert len(np.unique(parts)) == 2
    twin = pts[parts == parts[pts[:, 1].argmax()]]
    tn = normals[parts == parts[pts[:, 1].argmax()]]
    back, bottom, top = twin[tn[:, 1] < -0.9], twin[tn[:, 2] < -0.9], twin[tn[:, 2] > 0.9]
    assert len(back) > 1000 and np.abs(back[:, 1] - 0.6).max() < 0.03  # the near rail's measure, 10-12 cm
    assert back[:, 2].min() < 0.52 and back[:, 2].max() > 0.87 and np.ptp(back[:, 0]) > 2.8
    assert len(bottom) and np.allclose(bottom[:, 2], 0.5, atol=0.02) and (bottom[:, 1] > 0.57).all()
    assert len(top) and np.allclose(top[:, 2], 0.9, atol=0.02) and (top[:, 1] > 0.57).all() and (top[:, 1] < 0.71).all()
    block = grid((0.0, 3.0), (0.7,), (0.0, 0.9), 0.04)  # the far side's face runs to the floor
    pts, _, parts = _priors.beams(np.concatenate([*near, block, deck, *legs]), 0.02)
    assert len(np.unique(parts)) == 1 and (pts[:, 1] < 0.2).all()


def test_beams_leave_blocks_benches_and_boards_alone():
    """A block with a 10 cm step on its top (its front runs down to the floor), a bench whose
    top's edge is 4 cm thick, and a shelf board make no beam."""
    block = np.concatenate([grid((0.0, 2.0), (0.0,), (0.0, 1.0)), grid((0.0, 2.0), (0.0, 0.1), (1.0,)),
                            grid((0.0, 2.0), (0.12, 0.8), (0.9,))])  # fmt: skip
    assert len(_priors.beams(block, 0.02)[0]) == 0
    bench = np.concatenate([grid((0.0, 2.0), (0.0,), (0.86, 0.9)), grid((0.0, 2.0), (0.0, 0.1), (0.9,)),
                            grid((0.0, 2.0), (0.12, 0.7), (0.85,))])  # fmt: skip
    assert len(_priors.beams(bench, 0.02)[0]) == 0


def test_facets_fill_a_face_returned_sparsely_and_face_its_scanner():
    """A 1.5 x 1 x 1.2 m box: its front densely returned, its side (x = 1.5) met at a grazing
    angle: rays 10 cm apart, half of them returning nothing. The side is filled over its hull about a spacing apart,
    its normals facing the scanner; points scattered through a volume make no face."""
    rng = np.random.default_rng(0)
    front = grid((0.0, 1.5), (0.0,), (0.0, 1.2))
    side = grid((1.5,), (0.0, 1.0), (0.0, 1.2), 0.1)
    side = side[rng.random(len(side)) < 0.5]
    pts = np.concatenate([front, side])
    origins = np.broadcast_to([3.0, -1.0, 1.5], pts.shape)
    out, normals, parts = _priors.facets(pts, 0.02, origins)
    on_side = np.abs(out[:, 0] - 1.5) < 1e-6
    assert on_side.sum() * 0.02**2 > 0.6  # most of the side's 1.2 m^2 hull
    assert (out[on_side, 1] > -0.04).all() and (out[on_side, 1] < 1.04).all()  # within a cell of its returns
    np.testing.assert_allclose(normals[on_side], np.tile([1.0, 0, 0], (on_side.sum(), 1)), atol=1e-6)
    assert len(np.unique(parts[on_side])) == 1
    clutter, _, _ = _priors.facets(rng.uniform(0, 1, (3000, 3)), 0.02)
    assert len(clutter) == 0


def test_facets_join_a_belt_returned_only_at_its_ends_but_not_faces_out_of_line():
    """A conveyor's belt, 4.2 x 0.45 m at 0.86 m, returned densely 1.2 m in from each end (its
    stations stand there) and not at all between: the face is filled between its two pieces, as
    wide as they are, as a part of its own (the stage keeps it where no scanner saw through). Two
    boards side by side across their length, 30 cm apart, are not joined, nor a machine's side either
    side of a 40 cm recess (each piece taller than wide)."""
    belt = np.concatenate([grid((0.0, 1.2), (0.0, 0.45), (0.86,)), grid((3.0, 4.2), (0.0, 0.45), (0.86,))])
    origins = np.broadcast_to([2.1, -3.0, 1.5], belt.shape)
    out, normals, parts = _priors.facets(belt, 0.02, origins)
    middle = (out[:, 0] > 1.3) & (out[:, 0] < 2.9)
    assert middle.sum() * 0.02**2 > 0.9 * 1.6 * 0.45  # the 0.72 m^2 between, points a spacing apart
    assert np.allclose(out[middle, 2], 0.86) and (out[middle, 1] > -0.03).all() and (out[middle, 1] < 0.48).all()
    ends = (out[:, 0] < 1.1) | (out[:, 0] > 3.1)
    assert len(np.unique(parts[middle])) == 1 and not np.isin(parts[middle], parts[ends]).any()
    np.testing.assert_allclose(normals[middle], np.tile([0, 0, 1.0], (middle.sum(), 1)), atol=1e-6)
    halves = np.concatenate([grid((0.0, 2.4), (0.0, 0.45), (0.86,)), grid((0.0, 2.4), (0.75, 1.2), (0.86,))])
    out, _, _ = _priors.facets(halves, 0.02, np.broadcast_to([1.2, -3.0, 1.5], halves.shape))
    assert len(out) and not ((out[:, 1] > 0.5) & (out[:, 1] < 0.7)).any()
    recess = np.concatenate([grid((0.0, 0.6), (0.0,), (0.0, 1.2)), grid((1.0, 1.6), (0.0,), (0.0, 1.2))])
    out, _, _ = _priors.facets(recess, 0.02, np.broadcast_to([0.8, -3.0, 1.5], recess.shape))
    assert len(out) and not ((out[:, 0] > 0.65) & (out[:, 0] < 0.95)).any()  # each piece wider than long


def test_facets_leave_a_concave_outline_unfilled():
    """A 1.2 x 1.2 m plate with a 0.7 x 0.8 m cut-out from the middle of one side (a C, as a robot
    link's side shows), returned densely: the hull of its returns would close the cut-out, a
    stretch over a quarter of the hull with no return near (`FACET_BAY`), so it is no face to
    fill. The sparse side above has holes as large in all, but none as large alone."""
    plate = grid((0.0,), (0.0, 1.2), (0.0, 1.2))
    cut = (plate[:, 1] > 0.5) & (plate[:, 2] > 0.2) & (plate[:, 2] < 1.0)
    out, _, _ = _priors.facets(plate[~cut], 0.02)
    assert not ((out[:, 1] > 0.6) & (out[:, 2] > 0.3) & (out[:, 2] < 0.9)).any()
    whole, _, _ = _priors.facets(plate, 0.02)  # the plate whole is filled over its hull
    assert len(whole) * 0.02**2 > 1.3  # points a spacing apart over its 1.44 m^2


PIPES = [(0.25, 0.05), (0.55, 0.08), (0.9, 0.1)]  # a rack's pipes along x: y, radius; on beams at z 2


def pipe_rack(rng: np.random.Generator) -> np.ndarray:
    """Three pipes 2.5 m long on the beams of two H supports, scanned from below: each pipe's
    lower half (returns 2 cm apart), the supports' fronts and undersides."""
    pts = []
    for y, r in PIPES:
        turn = np.linspace(np.pi, 2 * np.pi, max(8, int(np.pi * r / 0.02)))
        x, t = (m.ravel() for m in np.meshgrid(np.arange(0.0, 2.5, 0.02), turn))
        pts.append(np.c_[x, y + r * np.cos(t), 2.0 + r + r * np.sin(t)])
    for x in (0.3, 2.2):
        pts += [grid((x - 0.05, x + 0.05), (y,), (0.0, 2.0)) for y in (0.0, 1.1)]  # the posts' fronts
        pts += [grid((x - 0.05, x + 0.05), (0.0, 1.1), (1.9,)), grid((x - 0.05,), (0.0, 1.1), (1.9, 2.0))]  # the beam
    out = np.concatenate(pts)
    return out + rng.normal(0, 0.002, out.shape)


def test_pipes_close_each_pipe_seen_from_below():
    out, normals, parts = _priors.pipes(pipe_rack(np.random.default_rng(0)), 0.02)
    assert len(np.unique(parts)) == len(PIPES)
    for k in np.unique(parts):
        p, n = out[parts == k], normals[parts == k]
        y, r = min(PIPES, key=lambda pipe: abs(pipe[0] - p[:, 1].mean()))
        radial = np.c_[p[:, 1] - y, p[:, 2] - 2.0 - r]
        assert np.abs(np.linalg.norm(radial, axis=1) - r).max() < 0.01  # on the pipe, all round
        assert p[:, 2].max() > 2.0 + 1.95 * r  # its top too
        assert p[:, 0].min() < 0.05 and p[:, 0].max() > 2.43  # from end to end
        np.testing.assert_allclose(n[:, 1:], radial / np.linalg.norm(radial, axis=1, keepdims=True), atol=0.05)


def test_pipes_close_a_round_base_seen_from_one_side():
    """A robot's 0.3 m round base, 0.45 m tall, seen round 200 degrees (its back to a wall), a
    box arm on it: the base is closed all round, up its height; nothing else is a pipe."""
    rng = np.random.default_rng(0)
    turn = rng.uniform(np.radians(-100), np.radians(100), 6000)
    base = np.c_[0.3 * np.cos(turn), 0.3 * np.sin(turn), rng.uniform(0, 0.45, 6000)]
    arm = np.concatenate([grid((x,), (-0.08, 0.08), (0.45, 1.4)) for x in (-0.08, 0.08)]
                         + [grid((-0.08, 0.08), (y,), (0.45, 1.4)) for y in (-0.08, 0.08)])  # fmt: skip
    pts = np.concatenate([base, arm])
    out, normals, parts = _priors.pipes(pts + rng.normal(0, 0.002, pts.shape), 0.02)
    assert len(np.unique(parts)) == 1
    assert np.abs(np.hypot(out[:, 0], out[:, 1]) - 0.3).max() < 0.01 and out[:, 2].max() < 0.47
    assert (out[:, 0] < -0.29).any() and out[:, 2].min() < 0.03  # its back, down to the floor
    np.testing.assert_allclose(normals[:, :2], out[:, :2] / 0.3, atol=0.05)


def test_pipes_leave_beams_boxes_and_tanks_alone():
    """A 0.2 m square beam and a 0.1 m square post 2 m tall, seen all round (returns at random,
    2 and 1.4 cm apart), a machine, a tank's shell: no pipe. The post fills 150° of its
    inscribed round, but its faces' returns run on outside it (`UPRIGHT_OUTER`); a beam of a few
    spacings reads as a pipe (its corners stand 0.41 r out)."""
    rng = np.random.default_rng(0)
    x, u = rng.uniform(0, 2.5, (2, 4, 1250)) * [[[1.0]], [[0.08]]] - [[[0.0]], [[0.1]]]
    side, flat = np.full(1250, 0.1), np.full(1250, -0.1)
    beam = np.concatenate([np.c_[x[0], u[0], side], np.c_[x[1], u[1], flat], np.c_[x[2], side, u[2]],
                           np.c_[x[3], flat, u[3]]]) + [0.0, 0.0, 2.0]  # fmt: skip
    z, u = rng.uniform(0, 2.0, (4, 1000)), rng.uniform(-0.05, 0.05, (4, 1000))
    side, flat = np.full(1000, 0.05), np.full(1000, -0.05)
    post = np.concatenate([np.c_[u[0], side, z[0]], np.c_[side, u[2], z[2]], np.c_[u[1], flat, z[1]],
                           np.c_[flat, u[3], z[3]]])  # fmt: skip
    turn = np.linspace(0, 1.5 * np.pi, 120)
    tank = np.concatenate([np.c_[0.6 * np.cos(turn), 0.6 * np.sin(turn), np.full(120, z)] for z in np.arange(0, 2, 0.02)])
    for pts, spacing in ((beam, 0.02), (post, 0.015), (machine(rng), 0.02), (tank, 0.02)):
        assert len(_priors.pipes(pts + rng.normal(0, 0.002, pts.shape), spacing)[0]) == 0


def test_pipes_leave_a_panel_folded_round_a_circle_alone():
    """A console's hood: a 110 degree arc of 0.2 m radius, 1.2 m long and hollow, reads as a pipe
    (nothing inside it). With a bezel along it, a flat plate across the arc's middle standing
    2.5-6 cm proud, returns lie just outside the round along its arc (`PIPE_OUTER`): a panel's
    folds, no pipe."""
    rng = np.random.default_rng(0)
    x, t = (m.ravel() for m in np.meshgrid(np.arange(0.0, 1.2, 0.02), np.radians(np.arange(150, 260, 1.0))))
    hood = np.c_[x, 0.2 * np.cos(t), 1.8 + 0.2 * np.sin(t)]
    ends = 0.26 * np.array([[np.cos(a), np.sin(a)] for a in np.radians([175, 235])])
    x, u = (m.ravel() for m in np.meshgrid(np.arange(0.0, 1.2, 0.02), np.linspace(0, 1, 30)))
    yz = ends[0] + u[:, None] * (ends[1] - ends[0])
    bezel = np.c_[x, yz[:, 0], 1.8 + yz[:, 1]]
    for pts, found in ((hood, 1), (np.concatenate([hood, bezel]), 0)):
        _, _, parts = _priors.pipes(pts + rng.normal(0, 0.002, pts.shape), 0.02)
        assert len(np.unique(parts)) == found


def machine(rng: np.random.Generator) -> np.ndarray:
    """A 2 x 1.2 x 1.3 m body with a 0.8 x 0.6 x 0.5 m head on the middle of its top, scanned from
    the front and both ends at eye height 1.5 m: no top is seen, nor the body's back or the head's."""
    body = [grid((0.0, 2.0), (0.0,), (0.0, 1.3)), grid((0.0,), (0.0, 1.2), (0.0, 1.3)),
            grid((2.0,), (0.0, 1.2), (0.0, 1.3))]  # fmt: skip
    head = [grid((0.6, 1.4), (0.3,), (1.3, 1.8)), grid((0.6,), (0.3, 0.9), (1.3, 1.8)),
            grid((1.4,), (0.3, 0.9), (1.3, 1.8))]  # fmt: skip
    pts = np.concatenate(body + head)
    return pts + rng.normal(0, 0.002, pts.shape)


def test_lids_close_a_machine_and_its_head_where_their_walls_end():
    pts, normals, parts = _priors.lids(machine(np.random.default_rng(0)), 0.02)
    up = normals[:, 2] > 0.99
    body = pts[up & (np.abs(pts[:, 2] - 1.3) < 0.02)]
    assert body[:, 0].min() < 0.05 and body[:, 0].max() > 1.95 and 1.15 < body[:, 1].max() < 1.23
    over_head = (body[:, 0] > 0.7) & (body[:, 0] < 1.3) & (body[:, 1] > 0.4) & (body[:, 1] < 0.8)
    assert not over_head.any()  # the head stands there
    head = pts[up & (np.abs(pts[:, 2] - 1.8) < 0.02)]
    assert len(head) and head[:, 0].min() > 0.55 and head[:, 0].max() < 1.45 and head[:, 1].max() < 0.93
    assert up.sum() == len(body) + len(head)  # two lids, nothing else on top
    back = normals[:, 1] > 0.99  # the sides no scanner saw: the body's back runs down to its bottom ...
    body_back = pts[back & (pts[:, 1] > 1.1)]
    assert np.abs(body_back[:, 1] - 1.2).max() < 0.03 and body_back[:, 2].min() < 0.05
    head_back = pts[back & (pts[:, 1] < 1.0)]  # ... the head's to the body's top
    assert np.abs(head_back[:, 1] - 0.9).max() < 0.03 and head_back[:, 2].min() > 1.25
    assert len(np.unique(parts)) == 2  # each lid with its sides


def l_shaped(rng: np.random.Generator) -> np.ndarray:
    """A 2 x 1.2 x 1.3 m body with a 0.5 x 0.3 m panel as tall beside it at x 2-2.5, flush with its
    front (y = 0), scanned from the front and both ends at eye height 1.5 m: the scanner at the
    far end looks past the panel at the body's end wall through the notch behind the panel."""
    faces = [grid((0.0, 2.5), (0.0,), (0.0, 1.3)), grid((0.0,), (0.0, 1.2), (0.0, 1.3)),
             grid((2.5,), (0.0, 0.3), (0.0, 1.3)), grid((2.0, 2.5), (0.3,), (0.0, 1.3)),
             grid((2.0,), (0.3, 1.2), (0.0, 1.3))]  # fmt: skip
    pts = np.concatenate(faces)
    return pts + rng.normal(0, 0.002, pts.shape)


def test_lids_leave_out_the_notch_a_scanner_saw_through():
    pts = l_shaped(np.random.default_rng(0))
    notch = lambda p: (p[:, 0] > 2.0) & (p[:, 1] > 0.3)  # noqa: E731
    closed, _, _ = _priors.lids(pts, 0.02)  # the rim's hull closes the notch ...
    assert notch(closed).sum() > 1000

    def ends(p: np.ndarray, beyond: bool = False) -> np.ndarray:
        """Where the far end's scanner's rays through p ended: on the body's end wall behind the
        notch (or, `beyond`, 3 m past the machine, as a ray over a top too steep to return)."""
        out = np.full((1, len(p), 3), np.nan)
        hit = notch(p) & (p[:, 2] < 1.3) if not beyond else (p[:, 2] < 1.3)
        out[0, hit] = np.c_[np.full(hit.sum(), -3.0 if beyond else 2.0), p[hit, 1:]]
        return out

    past, _, _ = _priors.lids(pts, 0.02, through=lambda p: ends(p, beyond=True))
    assert len(past) == len(closed)  # rays that ended beyond the machine prove nothing
    out, normals, _ = _priors.lids(pts, 0.02, through=ends)
    inside = (out[:, 0] > 2.05) & (out[:, 1] > 0.35)
    assert not inside.any()  # neither top nor sides in the notch
    top = out[normals[:, 2] > 0.99]
    assert np.abs(top[:, 2] - 1.3).max() < 0.02 and top[:, 0].min() < 0.05 and top[:, 0].max() > 2.45
    assert (top[top[:, 0] < 1.95, 1].max()) > 1.15  # the body's top to its back
    back = out[(normals[:, 1] > 0.99) & (out[:, 1] > 1.1)]  # the body's back, hidden, runs down to its bottom
    assert len(back) and np.abs(back[:, 1] - 1.2).max() < 0.03 and back[:, 0].max() < 2.05 and back[:, 2].min() < 0.05
    assert not ((normals[:, 1] > 0.99) & (out[:, 1] < 0.5)).any()  # no side before the panel's seen back


BOXES = [(0.1, 0.7, 1.0), (1.0, 1.8, 1.1)]  # on a shelf: x from, x to, top; 0.1 to 0.7 deep


def loaded_shelf(inside: bool = False) -> np.ndarray:
    """Points on a 2 x 0.8 m shelf board at 0.7 m between four posts, the next board at 1.3 m
    (seen at its edges and from below), and the `BOXES` on it seen in front and behind; the
    board's top seen in front of them and between them; and, if `inside`, a tray halfway up
    inside the first box (no box: a crate)."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 1.6)) for x in (0.0, 1.96) for y in (0.0, 0.8)]
    boards = [grid((0.0, 2.0), (y,), (z - 0.03, z)) for y in (0.0, 0.8) for z in (0.7, 1.3)]  # edges
    boards += [grid((0.0, 2.0), (0.0, 0.08), (0.7,)), grid((0.72, 0.98), (0.1, 0.7), (0.7,))]  # its top, seen
    boards += [grid((0.0, 2.0), (0.0, 0.8), (1.27,))]
    faces = [grid((x0, x1), (y,), (0.7, top)) for x0, x1, top in BOXES for y in (0.1, 0.7)]
    tray = [grid((0.15, 0.65), (0.15, 0.65), (0.85,))] if inside else []
    return np.concatenate(posts + boards + faces + tray)


def test_lids_close_boxes_on_a_shelf_below_the_board_over_them():
    """Two boxes on a shelf board at 0.7 m, the next board 20-30 cm over them, seen from in front
    and behind (their tops and sides hidden): each gets its own top, over its own footprint, and
    no sides (between neighbours, where they stand is a guess); the gap between them stays open."""
    pts, normals, parts = _priors.lids(loaded_shelf(), 0.02)
    assert (normals[:, 2] == 1).all()
    for x0, x1, top in BOXES:
        lid = pts[np.abs(pts[:, 2] - top) < 0.03]
        assert len(lid) and lid[:, 0].min() > x0 - 0.05 and lid[:, 0].max() < x1 + 0.05
        assert lid[:, 1].min() < 0.15 and lid[:, 1].max() > 0.65  # front to back
    gap = (pts[:, 0] > 0.75) & (pts[:, 0] < 0.95)
    assert not gap.any()
    assert not (pts[:, 2] > 1.15).any()  # the board over them is no block
    assert len(np.unique(parts)) == 2


def test_lids_stand_a_box_on_a_racks_top_board_on_that_board():
    """A 0.6 x 0.5 x 0.4 m box on a rack's top board (1.3 m, seen at its edges), nothing over it,
    seen in front and on one side: its top and its hidden sides close it down to the board it
    stands on, not to the floor under the rack."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 1.3)) for x in (0.0, 1.96) for y in (0.0, 0.8)]
    boards = [grid((0.0, 2.0), (y,), (z - 0.03, z)) for y in (0.0, 0.8) for z in (0.7, 1.3)]
    box = [grid((0.2, 0.8), (0.1,), (1.3, 1.7)), grid((0.8,), (0.1, 0.6), (1.3, 1.7))]
    pts, normals, parts = _priors.lids(np.concatenate(posts + boards + box), 0.02)
    assert len(np.unique(parts)) == 1
    top = pts[normals[:, 2] == 1]
    assert np.allclose(top[:, 2], 1.7, atol=0.03) and top[:, 0].min() < 0.25 and top[:, 1].max() > 0.55
    sides = pts[normals[:, 2] == 0]
    back, left = sides[normals[normals[:, 2] == 0, 1] > 0.9], sides[normals[normals[:, 2] == 0, 0] < -0.9]
    for side in (back, left):
        assert len(side) and side[:, 2].min() > 1.25 and side[:, 2].max() > 1.6
    assert np.abs(back[:, 1] - 0.6).max() < 0.05 and np.abs(left[:, 0] - 0.2).max() < 0.05


LOADS = [(0.2, 1.0, 0.1, 1.8), (1.4, 2.4, 0.3, 1.65)]  # on a rack's board at 1.4 m: x from, x to, front y, top


def loaded_rack(*extra: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 3 x 0.8 m rack, 4 cm boards at 0.7, 1.4 and 2.1 m on four posts, scanned from the front
    (y < 0) at 1.2 m: the boards seen only at their front edges, and the `LOADS` on the board at
    1.4 m (above the scanner) only in front, one set back 30 cm. Points and their scanner's
    position (n, 3) each."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.4)) for x in (0.0, 2.96) for y in (0.0, 0.76)]
    edges = [grid((0.0, 3.0), (0.0,), (z - 0.04, z), 0.01) for z in (0.7, 1.4, 2.1)]
    fronts = [grid((x0, x1), (y,), (1.4, top)) for x0, x1, y, top in LOADS]
    pts = np.concatenate(posts + edges + fronts + list(extra))
    return pts, np.broadcast_to([1.5, -3.0, 1.2], pts.shape)


def test_loads_close_the_tops_of_boxes_seen_in_front_back_to_the_racks_far_side():
    pts, origins = loaded_rack()
    pts, normals, parts = _priors.loads(pts, 0.02, origins)
    assert (normals == [0.0, 0.0, 1.0]).all() and len(np.unique(parts)) == 2
    for x0, x1, y, top in LOADS:
        on = np.abs(pts[:, 2] - top) < 0.03
        lid = pts[on]
        assert len(np.unique(parts[on])) == 1
        assert len(lid) > 0.8 * (x1 - x0) * (0.8 - y) / 0.02**2, top  # over the box, a spacing apart
        assert lid[:, 0].min() > x0 - 0.04 and lid[:, 0].max() < x1 + 0.04
        assert lid[:, 1].min() > y - 0.04 and lid[:, 1].max() > 0.72 and lid[:, 1].max() < 0.82  # front to back
    assert np.isin(np.round(pts[:, 2], 2), [1.8, 1.65, 1.64, 1.79]).all()  # no other board carries a load


def test_loads_seen_from_both_sides_keep_the_higher_top():
    """A box on the rack's middle board seen in front only up to 1.7 m (the rest of its front in
    a shadow) and behind up to its top at 1.8 m, each by its own scanner: one top, at 1.8 m,
    from its front to its back, not a second one 10 cm under it."""
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.4)) for x in (0.0, 2.96) for y in (0.0, 0.76)]
    edges = [grid((0.0, 3.0), (y,), (z - 0.04, z), 0.01) for z in (0.7, 1.4, 2.1) for y in (0.0, 0.8)]
    front, back = grid((0.2, 1.0), (0.1,), (1.4, 1.7)), grid((0.2, 1.0), (0.7,), (1.4, 1.8))
    pts = np.concatenate(posts + edges + [front, back])
    origins = np.where((pts[:, 1] > 0.4)[:, None], [1.5, 3.8, 1.2], [1.5, -3.0, 1.2])
    out, _, parts = _priors.loads(pts, 0.02, origins)
    assert len(np.unique(parts)) == 1 and np.allclose(out[:, 2], 1.8)
    assert out[:, 1].min() < 0.15 and out[:, 1].max() > 0.65 and out[:, 1].max() < 0.75


def test_loads_stop_where_the_scan_shows_what_lies_behind_a_front():
    """A crate (its tray inside seen through its front) gets no top; a short box on the lowest
    board, whose top the scanner sees behind the box's shadow, gets its top over the shadow
    alone; a box whose front's top a lip in front hides (its top could be higher) gets none; a
    vise on a bench (no board over it: `lids`' work) gets none, nor does anything without the
    scanners' positions (which way a front faces is where its scanner stood)."""
    tray = grid((0.25, 0.95), (0.15, 0.75), (1.6,))
    short = [grid((0.5, 1.5), (0.1,), (0.7, 0.9)), grid((0.5, 1.5), (0.4, 0.76), (0.7,))]
    pts, origins = loaded_rack(tray, *short)
    out, _, parts = _priors.loads(pts, 0.02, origins)
    assert len(np.unique(parts)) == 2 and not (out[:, 2] > 1.7).any()  # the crate none, the box beside it its top
    low = out[out[:, 2] < 1.0]
    assert len(low) and np.allclose(low[:, 2], 0.9) and low[:, 1].max() < 0.45 and low[:, 1].min() > 0.06
    assert len(_priors.loads(pts, 0.02)[0]) == 0
    lip = grid((1.35, 2.45), (0.0, 0.06), (1.67,))  # in front of the set-back box, on the ray over its front
    lipped, lipped_origins = loaded_rack(lip)
    shadowed, _, _ = _priors.loads(lipped, 0.02, lipped_origins)
    assert len(shadowed) and not (shadowed[:, 0] > 1.2).any()  # its top unknown: none
    legs = [grid((x, x + 0.04), (y,), (0.0, 0.9)) for x in (0.0, 1.96) for y in (0.0, 0.76)]
    bench = [grid((0.0, 2.0), (0.0, 0.8), (0.9,)), grid((0.0, 2.0), (0.0,), (0.86, 0.9), 0.01)]
    vise = grid((0.8, 1.1), (0.05,), (0.9, 1.1), 0.01)
    bench_pts = np.concatenate(legs + bench + [vise])
    assert len(_priors.loads(bench_pts, 0.02, np.broadcast_to([1.0, -2.0, 1.6], bench_pts.shape))[0]) == 0


def test_loads_close_a_box_on_a_racks_top_board_but_none_on_a_desks():
    """A box on the top board of a rack (three boards or more) gets its top; one on a desk's top
    (two boards: the top over a low shelf) gets none (what stands there is `lids`' work)."""
    pts, origins = loaded_rack(grid((0.4, 1.2), (0.1,), (2.1, 2.25)))
    out, _, parts = _priors.loads(pts, 0.02, origins)
    top = out[np.abs(out[:, 2] - 2.25) < 0.03]
    assert len(np.unique(parts)) == 3 and len(top) > 0.8 * 0.8 * 0.7 / 0.02**2
    assert top[:, 0].min() > 0.36 and top[:, 0].max() < 1.24 and top[:, 1].max() > 0.72
    legs = [grid((x, x + 0.04), (y,), (0.0, 1.8)) for x in (0.0, 2.96) for y in (0.0, 0.76)]
    edges = [grid((0.0, 3.0), (0.0,), (z - 0.04, z), 0.01) for z in (0.7, 1.4)]
    desk = np.concatenate(legs + edges + [grid((0.4, 1.2), (0.1,), (1.4, 1.6))])
    assert len(_priors.loads(desk, 0.02, np.broadcast_to([1.5, -3.0, 1.2], desk.shape))[0]) == 0


def test_loads_give_boxes_of_two_heights_side_by_side_each_its_own_top():
    """Two boxes side by side on a rack's middle board, their tops 5 cm apart (within a band of
    each other): each its own top, at its own height, over its own width."""
    pair = [grid((0.2, 1.0), (0.1,), (1.4, 1.7)), grid((1.04, 1.8), (0.1,), (1.4, 1.75))]
    posts = [grid((x, x + 0.04), (y,), (0.0, 2.4)) for x in (0.0, 2.96) for y in (0.0, 0.76)]
    edges = [grid((0.0, 3.0), (0.0,), (z - 0.04, z), 0.01) for z in (0.7, 1.4, 2.1)]
    pts = np.concatenate(posts + edges + pair)
    out, _, parts = _priors.loads(pts, 0.02, np.broadcast_to([1.5, -3.0, 1.2], pts.shape))
    assert len(np.unique(parts)) == 2
    for x0, x1, top in ((0.2, 1.0, 1.7), (1.04, 1.8, 1.75)):
        lid = out[(out[:, 0] > x0 + 0.05) & (out[:, 0] < x1 - 0.05)]
        assert len(lid) and np.allclose(lid[:, 2], top, atol=0.021), top


def test_lids_leave_a_crate_on_a_shelf_open_where_its_inside_shows():
    """A crate on a shelf board (a tray inside it seen) gets no lid; the box beside it does."""
    pts, normals, _ = _priors.lids(loaded_shelf(inside=True), 0.02)
    assert len(pts) and not (pts[:, 0] < 0.75).any() and np.abs(pts[:, 2] - 1.1).max() < 0.03


def test_lids_leave_open_and_thin_things_open():
    """A bin whose floor shows inside it is no solid: its rim goes round it, so it gets a lid
    but no sides (the stage drops the lid where a scanner saw into the bin); a table whose top's
    edge is a 6 cm slab on four legs closes nothing."""
    walls = [grid((0.0, 1.0), (y,), (0.0, 0.6)) for y in (0.0, 0.8)]
    walls += [grid((x,), (0.0, 0.8), (0.0, 0.6)) for x in (0.0, 1.0)]
    floor = grid((0.05, 0.95), (0.05, 0.75), (0.03,))
    pts, normals, _ = _priors.lids(np.concatenate(walls + [floor]), 0.02)
    assert len(pts) and (normals[:, 2] == 1).all() and np.allclose(pts[:, 2], 0.6, atol=0.01)
    for eye in (np.inf, 1.5):  # under the scanners
        pts, _, _ = _priors.lids(np.concatenate(walls[:3] + [floor]), 0.02, eye=eye)
        assert len(pts) == 0  # one side unseen: its rim does not go round
    edges = [grid((0.0, 1.6), (y,), (0.69, 0.75)) for y in (0.0, 0.8)]
    edges += [grid((x,), (0.0, 0.8), (0.69, 0.75)) for x in (0.0, 1.6)]
    legs = [grid((x, x + 0.06), (y,), (0.0, 0.69)) for x in (0.05, 1.49) for y in (0.05, 0.75)]
    assert len(_priors.lids(np.concatenate(edges + legs), 0.02)[0]) == 0


def console() -> np.ndarray:
    """A 1.8 x 1.0 x 2.6 m console seen from its front (y < 0) and its left end (x < 0): the
    front's top, 2.0-2.6 m, stands flush with the end; under it the desk (0.9 m) runs back to a
    panel 0.5 m in, up to 2.0 m, where a slope returns to the front. Its back and right end
    stand unseen, so the rim at 2.6 m runs along two of its four sides."""
    faces = [grid((0.0, 1.8), (0.0,), (2.0, 2.6)), grid((0.0,), (0.0, 1.0), (0.0, 2.6)),
             grid((0.0, 1.8), (0.0,), (0.0, 0.9)), grid((0.02, 1.8), (0.0, 0.5), (0.9,)),
             grid((0.02, 1.8), (0.5,), (0.9, 1.6)), grid((0.02, 1.8), (0.1, 0.5), (1.9,))]  # fmt: skip
    pts = np.concatenate(faces)
    slope = pts[:, 2] == 1.9  # the slope from the panel's top back out to the front's foot
    pts[slope, 2] = 1.6 + 0.4 * (0.5 - pts[slope, 1]) / 0.4
    return pts + np.random.default_rng(0).normal(0, 0.002, pts.shape)


def test_lids_close_a_top_over_the_scanners_whose_rim_they_see_on_two_sides():
    """Scanners at 1.5 m see the console's desk and panel under its top: no solid, and its rim
    goes round only half of it; the object's top over the scanners is closed all the same (the
    stage keeps it where no scanner saw through it), alone. Seen from over it (or from where
    nobody knows), or under a beam over it, it is closed by nothing."""
    pts, normals, _ = _priors.lids(console(), 0.02, eye=1.5)
    assert len(pts) and (normals[:, 2] > 0.99).all() and np.abs(pts[:, 2] - 2.6).max() < 0.02
    assert pts[:, 0].min() < 0.05 and pts[:, 0].max() > 1.75 and pts[:, 1].min() < 0.05 and pts[:, 1].max() > 0.95
    for eye in (3.0, np.inf):
        assert len(_priors.lids(console(), 0.02, eye=eye)[0]) == 0
    beam = grid((0.8, 1.0), (0.2, 0.9), (2.9,))  # a beam over it (a rack's top board's): no roof
    assert not (_priors.lids(np.concatenate([console(), beam]), 0.02, eye=1.5)[0][:, 2] < 2.7).any()


def test_the_footprint_turns_with_where_the_walls_returns_lie_not_how_their_normals_turn():
    """A 1.6 x 0.8 m box's walls turned 20 degrees, 2 mm noise, their normals given turned 1.5
    degrees more (a sparse scan's, turned with its scan lines): the footprint turns 20 degrees,
    to a tenth of one, as it does with their true normals (`_sharpest`)."""
    rng = np.random.default_rng(0)
    walls = [grid((0.0, 1.6), (y,), (0.0, 1.5)) for y in (0.0, 0.8)] + [grid((x,), (0.0, 0.8), (0.0, 1.5)) for x in (0.0, 1.6)]
    facing = [(0.0, -1.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)]
    normals = np.concatenate([np.broadcast_to(f, w.shape) for w, f in zip(walls, facing, strict=True)])

    def turned(degrees: float) -> np.ndarray:
        a = np.radians(degrees)
        return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])

    pts = np.concatenate(walls) @ turned(20.0).T + rng.normal(0, 0.002, (len(normals), 3))
    for off in (0.0, 1.5):
        _, r, h, _, _ = _priors.footprint(pts, square=True, normals=normals @ turned(20.0 + off).T)
        yaw = np.degrees(np.arctan2(r[1, 0], r[0, 0]))
        assert abs((yaw - 20.0 + 45.0) % 90.0 - 45.0) < 0.1, (off, yaw)
        np.testing.assert_allclose(sorted(2 * h), [0.8, 1.6], atol=0.02)  # and its extents with it, noise and all


def test_strays_off_an_edge_neither_widen_the_mirror_nor_raise_a_top():
    """A 1.2 x 0.8 m table top at 0.75 m seen whole with its front and back, with 8 mixed pixels
    trailing up to 30 cm off its right end (5 spacings and more) and 2-4 cm above it, each on its
    own ray: the reflection stays on the table and its level at its top."""
    top = grid((0.0, 1.2), (0.0, 0.8), (0.75,))
    sides = [grid((0.0, 1.2), (y,), (0.0, 0.75)) for y in (0.0, 0.8)]
    off = np.array([0.1, 0.2, 0.12, 0.25, 0.14, 0.18, 0.3, 0.16])
    strays = np.c_[1.2 + off, np.linspace(0.0, 0.4, 8), 0.77 + 0.02 * (off > 0.15)]
    pts = np.concatenate([top, *sides, strays])
    reflected, _ = _priors.mirror(pts, 0.02)
    assert len(reflected) and reflected[:, 0].min() > -0.02 and reflected[:, 0].max() < 1.22
    levels, normals, _ = _priors.levels(pts, 0.02, eye=1.5)
    assert np.abs(levels[normals[:, 2] > 0, 2] - 0.75).max() < 0.01


def test_the_mirror_reflects_what_the_scan_bears_out_and_guesses_nothing():
    """A 1.6 x 0.8 m console 1.4 m tall whose front (+y) steps back to a desk at 0.9 m, seen
    all round: each reflection lands on the scan (but for the desk), and the mirror gives all
    three. Seen only from behind and its ends, its back turned to its front lands where
    nothing was seen (`MIRROR_NEW`): no reflection."""
    back = grid((0.0, 1.6), (0.0,), (0.0, 1.4))
    ends = [grid((x,), (0.0, 0.8), (0.0, 0.9)) for x in (0.0, 1.6)]
    ends += [grid((x,), (0.0, 0.4), (0.9, 1.4)) for x in (0.0, 1.6)]
    front = [grid((0.0, 1.6), (0.8,), (0.0, 0.9)), grid((0.0, 1.6), (0.4, 0.8), (0.9,)),
             grid((0.0, 1.6), (0.4,), (0.9, 1.4))]  # fmt: skip
    top = grid((0.0, 1.6), (0.0, 0.4), (1.4,))
    whole = np.concatenate([back, *ends, *front, top])
    reflected, _ = _priors.mirror(whole, 0.02)
    assert len(reflected) == 3 * len(whole)
    behind = np.concatenate([back, *ends[:2]])
    assert len(_priors.mirror(behind, 0.02)[0]) == 0


def leg(x: float, y: float, faces: tuple[str, ...], width: float = 0.08, height: float = 0.72,
        rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """An upright `width` square post from the floor at corner (x, y), returned 1 cm apart on the
    `faces` among "-x", "+x", "-y", "+y" (its own face's sign: "-x" is the one at x), 2 mm noise,
    each seen by a scanner 3 m out from it, 1.5 m up: the points and their scanners (n, 3)."""
    rng = rng or np.random.default_rng(0)
    sides = {"-x": grid((x,), (y, y + width), (0.0, height), 0.01), "+x": grid((x + width,), (y, y + width), (0.0, height), 0.01),
             "-y": grid((x, x + width), (y,), (0.0, height), 0.01), "+y": grid((x, x + width), (y + width,), (0.0, height), 0.01)}  # fmt: skip
    out = {"-x": (-3.0, 0.0), "+x": (3.0, 0.0), "-y": (0.0, -3.0), "+y": (0.0, 3.0)}
    pts = np.concatenate([sides[f] for f in faces])
    origins = np.concatenate([np.broadcast_to([x + out[f][0], y + out[f][1], 1.5], sides[f].shape) for f in faces])
    return pts + rng.normal(0, 0.002, pts.shape), origins


def test_posts_close_a_tables_legs_behind_the_faces_seen():
    """A 1.2 x 0.8 m table's top seen from above and its four 8 cm legs each on the two faces
    towards scanners off a corner (-x and -y), one also on its +x face: each leg gets its faces
    not seen, in their planes, across the leg and from the floor up; nothing else."""
    rng = np.random.default_rng(0)
    top = np.c_[rng.uniform(-0.6, 0.6, 8000), rng.uniform(-0.4, 0.4, 8000), np.full(8000, 0.75)]
    corners = [(-0.6, -0.4), (-0.6, 0.32), (0.52, -0.4), (0.52, 0.32)]
    seen = [("-x", "-y"), ("-x", "-y"), ("-x", "-y", "+x"), ("-x", "-y")]
    legs = [leg(x, y, f, rng=rng) for (x, y), f in zip(corners, seen, strict=True)]
    pts = np.concatenate([top] + [p for p, _ in legs])
    origins = np.concatenate([np.broadcast_to([-3.0, -3.0, 2.0], top.shape)] + [o for _, o in legs])
    out, normals, parts = _priors.posts(pts, 0.01, origins)
    assert len(np.unique(parts)) == 4
    for (x, y), f in zip(corners, seen, strict=True):
        mine = (np.abs(out[:, 0] - x - 0.04) < 0.06) & (np.abs(out[:, 1] - y - 0.04) < 0.06)
        p, n = out[mine], normals[mine]
        assert len(p) == (parts == parts[mine][0]).sum()  # one post, all of it here
        for face, axis, at in (("+x", 0, x + 0.08), ("+y", 1, y + 0.08)):
            on = (np.abs(p[:, axis] - at) < 0.01) & (np.abs(n[:, axis]) > 0.5)  # where the faces across it end
            assert on.any() != (face in f)  # a face not seen, and none where one is
            if face not in f:
                assert np.ptp(p[on, 1 - axis]) > 0.07 and p[on, 2].min() < 0.01 and p[on, 2].max() > 0.68
                np.testing.assert_allclose(n[on, axis], 1.0, atol=1e-3)  # out of the leg
        assert np.all((np.abs(p[:, 0] - x - 0.08) < 0.01) | (np.abs(p[:, 1] - y - 0.08) < 0.01))
    assert len(_priors.posts(pts, 0.01)[0]) == 0  # which way a face looks is where its scanner stood


def test_posts_leave_walls_columns_angles_and_faces_seen_alone():
    """None from: a post seen on one face (how deep it runs is unknown), or on all four; an
    8 cm angle, both its flanges seen from outside and one from inside too (`POST_INSIDE`); a
    cabinet's corner whose faces run on past 12 cm, there returned sparsely (`POST_LINE`); a
    round column 10 cm across seen half round (`POST_SQUARE`)."""
    rng = np.random.default_rng(0)
    corner = np.concatenate([grid((0.0,), (0.0, 0.12), (0.0, 1.5), 0.01), grid((0.0, 0.12), (0.0,), (0.0, 1.5), 0.01)])
    beyond = np.concatenate([grid((0.0,), (0.14, 1.0), (0.0, 1.5), 0.01), grid((0.14, 0.8), (0.0,), (0.0, 1.5), 0.01)])
    beyond = beyond[rng.random(len(beyond)) < 0.04]  # the rest of the cabinet's faces, far from the scanner: no cell tall
    turn = rng.uniform(np.pi, 2 * np.pi, 6000)
    column = np.c_[0.05 * np.cos(turn), 0.05 * np.sin(turn), rng.uniform(0, 1.5, 6000)]
    outside, seen_out = leg(0.0, 0.0, ("-x", "-y"), rng=rng)
    inside = grid((0.005,), (0.01, 0.08), (0.0, 0.72), 0.01)  # the -x flange's inner face, 5 mm in, from +x
    scanner = np.array([-3.0, -3.0, 1.5])
    for pts, origins in (leg(0.0, 0.0, ("-x",), rng=rng), leg(0.0, 0.0, ("-x", "+x", "-y", "+y"), rng=rng),
                         (np.concatenate([outside, inside]), np.concatenate([seen_out, np.broadcast_to([3.0, 0.04, 1.5], inside.shape)])),
                         (np.concatenate([corner, beyond]), None),
                         (column, column + 3 * np.c_[np.cos(turn), np.sin(turn), np.zeros_like(turn)])):  # each return seen head on
        origins = np.broadcast_to(scanner, pts.shape) if origins is None else origins
        assert len(_priors.posts(pts + rng.normal(0, 0.002, pts.shape), 0.01, origins)[0]) == 0
    for pts, origins in ((corner, np.broadcast_to(scanner, corner.shape)), (outside, seen_out)):
        assert len(_priors.posts(pts + rng.normal(0, 0.002, pts.shape), 0.01, origins)[0]) > 0  # without what runs on, what shows inside


@pytest.mark.parametrize("name", sorted(_priors.PRIORS))
def test_every_prior_takes_a_degenerate_scan(name):
    """Points repeated five times over (0 apart: a file that stores each return twice and more),
    on one line, at one height, in one spot: each prior returns finite points or none, no error."""
    rng = np.random.default_rng(0)
    for pts in (np.repeat(rng.uniform(0, 1, (40, 3)), 5, axis=0), np.c_[np.linspace(0, 2, 500), np.zeros((500, 2))],
                np.c_[rng.uniform(0, 1, (800, 2)), np.zeros(800)], np.zeros((100, 3))):  # fmt: skip
        out, normals, *_ = _priors.PRIORS[name](pts, 0.02)
        assert np.isfinite(out).all() and (normals is None or len(normals) == len(out))
