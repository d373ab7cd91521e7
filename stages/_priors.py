"""Shape priors the `complete` stage weighs against FMPNet: surfaces a partial scan implies.

Each prior takes an object's observed points (n, 3) (world frame, Z up) and the point spacing,
and returns points (m, 3) on the surface it infers, about `spacing` apart, covering the whole
object (seen sides too: the stage keeps only what fills a gap no scanner saw), with their unit
normals (m, 3), or None where the prior does not know them:

- `box`: the upright box of the points (their footprint, floor to top), its four sides and its
  top; suits cabinets, machine tools, control consoles;
- `cylinder`: the surface of revolution of the points about a vertical axis (the least-squares
  circle of the footprint, refitted to the points near it so that legs and fittings do not pull
  it), with the profile the scan shows: the shell's radius at each height, revolved, closed
  underneath, and closed by a lid where it ends, or, where it narrows at its top, by the rest of
  that domed head; suits tanks, drums and silos with flat or domed tops (nothing when the circle
  is wider than the footprint: the points lie on no arc);
- `mirror`: the points reflected across the footprint's two vertical mid-planes and turned half
  a turn about its vertical axis; suits symmetric equipment seen from one side;
- `levels`: every horizontal surface the scan shows below the scanners (table tops, shelf
  boards) and the object's top, if below them too, carried across the object at its height,
  with the undersides of the slabs among them (the stage adds them to a mirrored object: what no side shows, no
  reflection restores);
- `undersides`: the undersides of the slabs the scan shows from above, under what it shows of
  them (the stage adds them to every object);
- `boards`: both faces of every board the scan shows from above, from below or only at its
  upright edge, carried across the object (shelf boards above the scanners or at their height;
  a rack's decks seen from afar, at pieces of their front edges only, back to the rack's back;
  the stage adds them to every object);
- `facets`: every flat face of the scan over the hull of what it shows of it, where a scanner
  met it at a grazing angle or a neighbour's shadow crosses it, and between two pieces of it in
  line (a belt seen only at its ends; the stage adds them to every object);
- `lids`: the top and the hidden sides of every solid block whose walls' upper edges the scan
  shows (a machine's body and the head on it, a cabinet, seen from below their tops; a box on
  a shelf board, seen in front and behind, its top under the next board); the stage adds them
  to objects no other prior closes;
- `pipes`: every pipe or round column the scan shows part of its round, horizontal (a pipe
  rack's, above the scanners) or upright (a robot's base), closed all round; the stage adds
  them to every object;
- `beams`: the hidden back and bottom of every raised box-section beam the scan shows on one
  face and its top (a conveyor's rails), and the same section, top too, for its twin across the
  object seen only on its outer face (a conveyor's far rail); the stage adds them to every object;
- `loads`: the hidden top of every load on a rack's shelf (under another, or on a rack's top
  board) that the scan shows only in front (boxes above the scanners), back to the rack's far
  side or to what the scan shows behind it; the stage adds them to every object;
- `posts`: the hidden faces of every upright box-section post the scan shows on two adjacent
  faces, each from outside alone (a table's legs, a rack's uprights, a pipe rack's posts; an
  angle's flange is seen from both sides), as wide as the faces across them show; the stage adds
  them to objects no other prior closes.

`levels`, `undersides`, `boards` and `loads` take the scanners' lowest height too, `facets`,
`loads` and `posts` each point's scanner, `lids` where the scanners' rays ended; they, `pipes`, `beams` and
`posts` return, third, each point's level, board, face, block, pipe, beam, load or post: the
stage judges each on its own and drops those that stand where a scanner saw through. Strays
trailing off an edge (`_joined`: mixed pixels, each on its own ray) are left out of the box, the
reflections and the levels, undersides, boards, lids, pipes, beams, loads and posts. Those
that turn with the object's footprint or grid it square it with the object's walls
(`footprint`: the turn that lines the walls' returns up sharpest, within a few degrees of their
normals' mean turn).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

MAX_POINTS = 400_000  # per face: a coarser grid beyond it
YAW_REACH = 3.0  # footprint: degrees either way of the walls' mean turn within which the grid is squared to them ...
YAW_STEP = 0.1  # ... in steps of this ...
YAW_BIN = 0.005  # ... where their returns, counted in bins this wide (m) across their faces, lie sharpest
JOIN_REACH = 4.0  # footprint: median spacings within which a surface's point has ...
JOINED = 2  # ... at least this many others (a stray off an edge has fewer)
SECTORS = 36  # cylinder: azimuth sectors a height band's points are counted in
HEAD = 0.95  # cylinder: a profile that ends narrower than this share of its widest ends in a domed head
SHELL = 0.995  # cylinder: a band this near its widest radius is still shell, not head
LEVEL_AREA = 0.04  # levels: m^2 of horizontal surface at one height that make a level
LEVEL_RISE = 0.3  # levels: a wall rising this far above a level bounds it (m)
SLAB = 0.2  # levels: a level whose rim's walls stop within this below it tops a slab, with an underside
EDGE_CLEAR = 0.1  # boards: m of nothing above and below a board's edge, seen alone (and below it, beside it)
EDGE_UPRIGHT = 0.1  # boards: the vertical share of an edge's normals, at most (within 6 degrees of level)
BOARD_SPAN = 0.3  # boards: the share of the object's longer side a board's face or edge must show along
FRONT_RIM = 0.05  # boards: m from the footprint's long side within which a board's front edge seen from afar lies ...
FRONT_RUN = 2 / 3  # ... from end to end: over this share of the side, first to last
FRONT_DENSE = 0.25  # ... back to the farthest line of cells along it with this share of the median line's points
BOARD_END = 0.15  # boards: m from the object's end within which a board's edge seen only there lies (the rack seen end on) ...
END_WITHIN = 0.8  # ... and the share of it that must lie within a board that spans the object
BOARD_REACH = 0.15  # boards: m inside its carried extent within which a board's face returns end where it does (posts round it stick out)
SKIRT_DEPTH = 0.3  # boards: m under a board within which its skirt's walls are looked for ...
SKIRT_SHARE = 0.4  # ... in this share of its columns, at one line in 1 - this share of those
RAIL = 0.12  # boards: m across the object a face's returns must run (90th percentile along it) to be a board's, not a rail's
BOARD_SOLID = 0.05  # boards: the share of a board's inner cells with returns between its faces, at most
MIRROR_NEW = 0.5  # mirror: the share of each copy that may land off the scan, at most
FACETS = 16  # facets: planes looked for in an object's scan, at most
FACET_POINTS = 30  # facets: returns that make a face
FACET_TRIES = 256  # facets: plane hypotheses per face
FACET_FIT = 0.012  # facets: m a face's returns may lie off its plane (at least 1.5 spacings)
FACET_BRIDGE = 0.12  # facets: m between a face's returns that still join them (grazing rays, dropouts)
FACET_AREA = 0.3  # facets: m^2 of hull a face must span to be filled
FACET_COVER = 0.5  # facets: the share of its hull a face's bridged returns must cover
FACET_BAY = 0.2  # facets: the share of its hull the largest stretch with no return near may take
FACET_LINE = 0.8  # facets: the share of the narrower piece's width two pieces of a face in line share
FACET_THIN = 0.5  # facets: points just off a face (1-3 fits, inside its rim) per point on it, at most
LID_EDGE = 8  # lids: cells whose walls end at one height that make a rim
LID_BRIDGE = 0.5  # lids: m between the cells of one rim, at most (corners return little)
LID_AREA = 0.05  # lids: m^2 a rim must enclose
LID_OPEN = 0.1  # lids: the share of a lid's inner cells that may show points below it (an open top)
LID_DEPTH = 0.3  # lids: m a solid's sides run down from its rim (a board's or a deck's edge does not) ...
LID_DEEP = 0.5  # ... in at least this share of the rim's cells, over half that height
LID_SQUARE = 0.7  # lids: how square a rim's walls must be (`_square`; a block's, not a drum's)
LID_CLOSED = 0.9  # lids: the share of an open block's edge its rim must run along to get its top
LID_CLEAR = 0.1  # lids: m of nothing above the rim of a block under something higher (a box on a shelf)
LID_SEEN = 0.15  # lids: m past the cells a scanner saw into under a lid that the cut reaches (empty cells); no side faces them
LID_HIDDEN = 0.02  # lids: ... the share of its inner cells that may show points inside it
LAYER_CELLS = 50_000_000  # lids: an object's cells times height bands, at most, for blocks under others
PIPE_RADIUS = (0.04, 0.5)  # pipes: m, the least and the greatest radius looked for
PIPE_STEP = 0.01  # pipes: m, the cells of the vote over centres and radii
PIPE_ALONG = 0.2  # pipes: a pipe's returns' normals' share along its axis, at most
PIPE_TURN = 0.95  # pipes: ... and their share along the radius through them, at least
PIPE_POINTS = 100  # pipes: returns that make a pipe
PIPE_ARC = 75.0  # pipes: degrees of its section its returns must fill in one stretch (a board's lip fills less)
PIPE_LENGTH = 4.0  # pipes: radii a pipe must run, at least (and 0.3 m)
PIPE_GAP = 0.3  # pipes: m along its axis between a pipe's returns that still join them (a support in front)
PIPE_INNER = 0.02  # pipes: returns inside its section per return on it, at most (a pipe is closed)
PIPE_OUTER = 0.15  # pipes: the returns just outside its round (to 1.5 radii, along its arc) per return on it, at most
PIPE_RISE = 0.2  # pipes: m an upright one must run, at least ...
UPRIGHT_ARC = 150.0  # pipes: ... and the degrees of its section it must fill (every height adds to the same circle)
UPRIGHT_OUTER = 0.05  # pipes: ... and the returns just outside its round (to 1.5 radii, along its arc) per return on it, at most
PIPES = 24  # pipes: peaks of the vote tried per axis
PIPE_VOTERS = 20_000  # pipes: returns that vote, at most
BEAM_WIDTH = 0.25  # beams: m, the widest top a beam's may be (a rail's, not a deck's)
BEAM_FACING = 0.9  # beams: a face's returns' normals' share along a grid axis, at least
LOAD_FACING = 0.95  # loads: a load's front's returns' normals' share across the rack, at least
LOAD_RISE = 0.1  # loads: m a load's front must rise above its board, at least, ...
LOAD_FOOT = 0.1  # loads: ... from within this of the board's top (what stands on it)
LOAD_WIDTH = 0.15  # loads: m along the rack a load's front must run, at least
LOAD_STEP = 0.04  # loads: m a front's top may step from one column to the next of the same load (two boxes side by side step more)
RACK_BOARDS = 3  # loads: boards that make a rack, whose top board carries loads too
POST_WIDTH = 0.2  # posts: m a post's section spans at most along each side (a table's leg, a rack's upright)
POST_HEIGHT = 0.3  # posts: m a post's seen faces stand, at least
POST_FILL = 0.3  # posts: the share of the height bands over that a post's cells hold returns in, at least
POST_FACING = 0.9  # posts: a face's returns' normals' share along a grid axis, at least ...
POST_SQUARE = 0.8  # posts: ... for this share of a post's returns at least (a round column's turn between)
POST_RETURNS = 10  # posts: returns that make one of a post's faces
POST_INSIDE = 0.1  # posts: the share of a face's returns seen from the post's inside, at most (a flange's)
POST_ENDS = 0.98  # posts: the quantile of a face's returns across a post where it ends (a stray runs past)
POST_CLEAR = 0.1  # posts: m past a post's seen face where ...
POST_LINE = 0.2  # posts: ... that face may run on in at most this share of its height (a wall's corner runs on)


def _grid(extent_u: float, extent_v: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) of a grid `spacing` apart over [0, extent_u] x [0, extent_v] (coarser if it would pass MAX_POINTS)."""
    spacing = max(spacing, np.sqrt(extent_u * extent_v / MAX_POINTS))
    nu = max(2, int(np.ceil(extent_u / spacing)) + 1)
    nv = max(2, int(np.ceil(extent_v / spacing)) + 1)
    u, v = np.meshgrid(np.linspace(0, extent_u, nu), np.linspace(0, extent_v, nv), indexing="ij")
    return u.ravel(), v.ravel()


def _joined(points: np.ndarray) -> np.ndarray:
    """The points (n, 3) with at least `JOINED` others within `JOIN_REACH` median spacings: a
    surface's, however sparse (a far edge's points run along it), not the strays trailing off an
    edge (mixed pixels, each on its own ray); all of them where fewer than 16 would be left."""
    return points[_joined_mask(points)]


def _joined_mask(points: np.ndarray) -> np.ndarray:
    """(n,) bool: which of the points (n, 3) `_joined` keeps."""
    from dtpipe.stages import _o3d

    if len(points) < 64:
        return np.ones(len(points), bool)
    o3d = _o3d.o3d()
    q = o3d.core.Tensor(points.astype(np.float32))
    nns = o3d.core.nns.NearestNeighborSearch(q)
    nns.knn_index()
    _, d2 = nns.knn_search(q, 2)
    radius = JOIN_REACH * max(float(np.median(np.sqrt(d2.numpy()[:, 1]))), 1e-6)  # duplicates: 0 apart
    nns.hybrid_index(radius)
    _, _, counts = nns.hybrid_search(q, radius, JOINED + 1)
    keep = counts.numpy() > JOINED
    return keep if keep.sum() >= 16 else np.ones(len(points), bool)


def footprint(
    points: np.ndarray,
    spare: int = 3,
    join: bool = False,
    square: bool = False,
    normals: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The upright box of points (n, 3): centre xy (2,), rotation (2, 2) box -> world, half
    extents (2,), bottom z and top z, of the points joined to others (`_joined`, with `join`:
    strays trailing off an edge left out). Its sides and top leave out the `spare` outermost of
    those on each side too, however sparse the far side's points are. It is turned as the
    minimum-area rectangle of the points is, or, with `square`, as their walls are where they
    stand at right angles (`_walls_yaw`: a door proud of a cabinet's front, a stray at a corner
    turn the rectangle by degrees; `normals` (n, 3): the points', where known), then turned
    within `YAW_REACH` to where the walls' returns line up sharpest (`_sharpest`)."""
    from dtpipe.stages._boxes import upright_box

    if join:
        points, normals = _joined(points), None
    if square and normals is None:
        normals = _normals(points)
    yaw = _walls_yaw(normals) if square else None
    yaw = np.radians(upright_box(points)["yaw_deg"]) if yaw is None else yaw
    if square:
        yaw = _sharpest(points, normals, yaw)
    r = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = points[:, :2].astype(np.float64) @ r
    k = min(spare, (len(points) - 1) // 2)
    part = np.sort(local, axis=0)
    lo, hi = part[k], part[len(points) - 1 - k]
    z = np.sort(points[:, 2].astype(np.float64))
    return r @ ((lo + hi) / 2), r, (hi - lo) / 2, float(z[0]), float(z[len(z) - 1 - k])


def box(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the sides and top of the upright box of `points`, strays off its edges left out
    (a hidden back placed by them stands centimetres out)."""
    c, r, h, z0, z1 = footprint(points, join=True, square=True)
    out, normals = [], []
    corners = np.array([[-h[0], -h[1]], [h[0], -h[1]], [h[0], h[1]], [-h[0], h[1]]])
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        length = float(np.linalg.norm(b - a))
        s, z = _grid(length, z1 - z0, spacing)
        xy = a + (b - a) * (s / max(length, 1e-9))[:, None]
        out.append(np.c_[xy, z0 + z])
        edge = (b - a) / max(length, 1e-9)
        normals.append(
            np.broadcast_to([edge[1], -edge[0], 0.0], (len(s), 3))
        )  # outward: corners run anticlockwise
    s, t = _grid(2 * h[0], 2 * h[1], spacing)
    out.append(np.c_[s - h[0], t - h[1], np.full(len(s), z1)])
    normals.append(np.broadcast_to([0.0, 0.0, 1.0], (len(s), 3)))
    local, n = np.concatenate(out), np.concatenate(normals)
    return np.c_[local[:, :2] @ r.T + c, local[:, 2]], np.c_[n[:, :2] @ r.T, n[:, 2]]


def circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle (Kasa's algebraic fit) of points (n, 2): centre (2,), radius."""
    a = np.c_[2 * xy, np.ones(len(xy))]
    b = (xy**2).sum(1)
    (cx, cy, k), *_ = np.linalg.lstsq(a, b, rcond=None)
    return np.array([cx, cy]), float(np.sqrt(max(k + cx**2 + cy**2, 0.0)))


def axis(points: np.ndarray, spacing: float, rounds: int = 2) -> tuple[np.ndarray, float] | None:
    """The vertical axis of points (n, 3) on a round shell: centre xy (2,) and radius, from the
    least-squares circle of the footprint refitted `rounds` times to the points within a tenth of
    the radius (at least 2 spacings) of it; None where the points lie on no arc (the circle is
    wider than the footprint, or most points lie off it)."""
    xy = points[:, :2].astype(np.float64)
    reach = float(np.linalg.norm(np.ptp(xy, axis=0)))  # a circle wider than the footprint explains nothing

    def arc(c: np.ndarray, radius: float) -> bool:
        return bool(np.isfinite(radius) and 0 < radius <= reach and np.linalg.norm(c - xy.mean(0)) <= reach)

    c, radius = circle(xy)
    if not arc(c, radius):
        return None
    for _ in range(rounds):
        near = np.abs(np.linalg.norm(xy - c, axis=1) - radius) < max(0.1 * radius, 2 * spacing)
        if near.sum() < 10:
            break
        c, radius = circle(xy[near])
    on = np.median(np.abs(np.linalg.norm(xy - c, axis=1) - radius)) < max(0.05 * radius, 2 * spacing)
    return (c, radius) if arc(c, radius) and on else None


def cylinder(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the vertical surface of revolution of `points`, its lid and its bottom, with
    outward normals.

    The profile r(z) is the median of the points' distance from the axis in bands two
    spacings high (at most 1.1 x the shell's radius), over the bands whose points spread round the
    axis at least half as widely as the widest band's (in `SECTORS` sectors: legs and posts do
    not), interpolated across the others and revolved a `spacing` apart from the lowest such band
    up; the lid is a disc of the last band's radius at the top, unless the profile, with the bands
    above the shell, narrows there (`_head`): then the head goes on as a quarter-ellipse to its
    apex. The bottom is a disc of the lowest band's radius (a vessel on legs is closed
    underneath). Nothing when those bands span less than half the radius in height (a table's
    top, a ring: no vessel)."""
    points = _joined(points)  # a stray over the top would lift the lid
    found = axis(points, spacing)
    if found is None:
        return np.zeros((0, 3)), np.zeros((0, 3))
    c, radius = found
    d = points[:, :2].astype(np.float64) - c
    rho, azimuth = np.linalg.norm(d, axis=1), np.arctan2(d[:, 1], d[:, 0])
    z = points[:, 2].astype(np.float64)
    z0, z1 = float(z.min()), float(z.max())
    band = max(2 * spacing, (z1 - z0) / 400)
    k = np.minimum(((z - z0) / band).astype(int), max(int(np.ceil((z1 - z0) / band)) - 1, 0))
    sector = ((azimuth + np.pi) / (2 * np.pi) * SECTORS).astype(int) % SECTORS
    bands = [b for b in np.unique(k) if (k == b).sum() >= 3]
    arcs = {b: len(np.unique(sector[k == b])) for b in bands}
    widest = max(arcs.values(), default=0)
    # a band is shell when its points spread round the axis as the best band's do; legs, posts and
    # fittings below or beside a shell stand at a few azimuths and are not revolved
    shell = [b for b in bands if arcs[b] >= widest / 2]
    if not shell or (shell[-1] - shell[0] + 1) * band < radius / 2:  # a slab or a ring is no vessel
        return np.zeros((0, 3)), np.zeros((0, 3))

    def profile(of: list) -> tuple[list, list]:  # the heights and radii of bands
        middles = [z0 + (b + 0.5) * band for b in of]
        return middles, [min(float(np.median(rho[k == b])), 1.1 * radius) for b in of]

    at, r_at = profile(shell)
    heights = np.r_[np.arange(z0 + shell[0] * band, z1 - spacing / 2, spacing), z1]  # the lid at the top
    r = np.interp(heights, at, r_at)
    # the head is fitted to every band above the shell's too: a scanner below a dome sees it at few azimuths
    head = _head(*map(np.array, profile(shell + [b for b in bands if b > shell[-1]])))
    if head is not None:  # a domed head, seen from below: its quarter-ellipse, on to the apex
        base, full, depth = head
        rise = np.arange(base + spacing, base + depth - spacing / 2, spacing)
        heights = np.r_[heights[heights <= base], rise, base + depth]
        r = np.where(heights <= base, np.interp(heights, at, r_at),
                     full * np.sqrt(np.clip(1 - ((heights - base) / depth) ** 2, 0, 1)))  # fmt: skip
    slope = np.gradient(r, heights) if len(heights) > 1 else np.zeros(1)
    pts, nrm = [], []
    for h, rr, dr in zip(heights, r, slope, strict=True):
        m = max(8, int(np.ceil(2 * np.pi * rr / spacing)))
        ang = np.linspace(0, 2 * np.pi, m, endpoint=False)
        radial = np.c_[np.cos(ang), np.sin(ang)]
        pts.append(np.c_[c + rr * radial, np.full(m, h)])
        n = np.c_[radial, np.full(m, -dr)]
        nrm.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    for rr, h, up in ((r[-1], heights[-1], 1.0), (r[0], heights[0], -1.0)):  # the lid and the bottom
        s, t = _grid(2 * rr, 2 * rr, spacing)
        disc = np.c_[s - rr, t - rr]
        disc = disc[np.linalg.norm(disc, axis=1) <= rr]
        pts.append(np.c_[c + disc, np.full(len(disc), h)])
        nrm.append(np.broadcast_to([0.0, 0.0, up], (len(disc), 3)))
    return np.concatenate(pts), np.concatenate(nrm)


def _head(at: np.ndarray, r_at: np.ndarray) -> tuple[float, float, float] | None:
    """Where the profile (radii r_at at heights at, (k,) each) narrows at its top below `HEAD` of
    its widest, the domed head it begins: the height of its base, the full radius, and the depth of
    the quarter-ellipse r = full * sqrt(1 - ((z - base) / depth)^2) whose radii fit the bands'
    best in least squares (the bands below the base at the full radius), over bases from the last
    band at `SHELL` of the full radius to the last at 98 % of it, and depths from the last band up
    to the full radius. A dome leaves its base tangentially: a base at the last band at 98 %, with
    the depth measured from there, left the apex 0.7-9.5 cm low on the benchmark's domes. None for a
    flat top."""
    full = float(r_at.max())
    if r_at[-1] >= HEAD * full:
        return None
    shell, last = (at[np.flatnonzero(r_at >= share * full)[-1]] for share in (SHELL, 0.98))
    best = (np.inf, 0.0, 0.0)
    for base in at[(at >= shell) & (at <= last)]:  # the last band lies above the base
        depths = (at[-1] - base) + np.linspace(0, 1, 201)[:, None] * max(full - (at[-1] - base), 0)
        fit = np.where(at <= base, full, full * np.sqrt(np.clip(1 - ((at - base) / depths) ** 2, 0, 1)))
        miss = ((fit - r_at) ** 2).sum(1)  # (201,)
        k = int(np.argmin(miss))
        if miss[k] < best[0]:
            best = (float(miss[k]), float(base), float(depths[k, 0]))
    return best[1], full, best[2]


def _heights(z: np.ndarray, z0: float, step: float, need: float, cells: np.ndarray | None = None,
             need_cells: float = np.inf) -> list[float]:
    """Heights of the horizontal surfaces among the heights z (k,) of horizontal points: runs of
    bins `step` high from z0 with at least `need` points each, or with points in `need_cells`
    distinct cells (`cells` (k,): each point's cell number), the median of each run."""
    if not len(z):
        return []
    b = np.floor((z - z0) / step).astype(int)
    full = np.bincount(b) >= need
    if cells is not None:
        full |= np.bincount(np.unique(np.c_[b, cells], axis=0)[:, 0], minlength=len(full)) >= need_cells
    full = np.flatnonzero(full)
    runs = np.split(full, np.flatnonzero(np.diff(full) > 1) + 1) if len(full) else []
    return [float(np.median(z[(b >= r[0]) & (b <= r[-1])])) for r in runs]


def _normals(points: np.ndarray) -> np.ndarray:
    """Unit normals (n, 3) of points (n, 3), each of its 16 nearest."""
    from dtpipe.stages import _o3d

    pc = _o3d.cloud(points.astype(np.float64))
    pc.estimate_normals(_o3d.o3d().geometry.KDTreeSearchParamKNN(16))
    return np.asarray(pc.normals)


def _square(normals: np.ndarray) -> complex:
    """The mean of exp(4i azimuth) of the walls among unit normals (n, 3): its angle / 4 turns a
    grid square with them, its size says how square they are (1: a box's faces, all at right
    angles; 0: a drum's, every way); 0 for fewer than 16 walls."""
    flat = np.hypot(normals[:, 0], normals[:, 1])
    wall = (flat > np.sqrt(0.75)) & (flat < 1.01)  # unit normals within 30 degrees of level, not degenerate ones
    if wall.sum() < 16:
        return 0j
    return complex(np.exp(4j * np.arctan2(normals[wall, 1], normals[wall, 0])).mean())


def _walls_yaw(normals: np.ndarray) -> float | None:
    """The turn (radians) that squares the grid with the walls of unit normals (n, 3) (`_square`:
    the front and a side of a box agree, where the minimum-area rectangle of an L of two sides
    may lie along its diagonal); None where the walls agree on none."""
    mean = _square(normals)
    return float(np.angle(mean) / 4) if abs(mean) > 0.5 else None


def _sharpest(points: np.ndarray, normals: np.ndarray, yaw: float) -> float:
    """The turn (radians) within `YAW_REACH` of `yaw` that lines the walls of points (n, 3) with
    unit normals (n, 3) up sharpest: each wall's returns, across it, in the fewest `YAW_BIN`s
    (the sum of the squared counts, per grid axis, over the walls facing along it). The mean of
    a sparse scan's normals turns a degree or two with its scan lines, and a 3 m rack turned 1.5
    degrees off its grid runs 8 cm across it from end to end; its faces' returns do not."""
    wall = np.abs(normals[:, 2]) < 0.3
    xy, facing = points[wall, :2].astype(np.float64), normals[wall, :2]

    def sharpness(turn: float) -> float:
        r = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
        at, along = xy @ r, np.abs(facing @ r) > 0.9
        score = 0.0
        for a in (0, 1):
            if along[:, a].sum() >= 16:
                q = at[along[:, a], a]
                counts = np.bincount(((q - q.min()) / YAW_BIN).astype(np.int64)).astype(np.float64)
                score += float((counts**2).sum()) / len(q)
        return score

    turns = yaw + np.radians(np.arange(-YAW_REACH, YAW_REACH + YAW_STEP / 2, YAW_STEP))
    scores = [sharpness(t) for t in turns]
    k = int(np.argmax(scores))
    return float(turns[k]) if scores[k] > sharpness(yaw) else float(yaw)


class _Levels:
    """What `levels`, `undersides` and `lids` share for points (n, 3) (`pts`: those joined to
    others, `_joined`): the footprint grid (squared with the walls, `footprint`; cells
    `cell` wide, `shape`, each point's cell `ij` (n, 2)), the points' normals' vertical share `nz`
    (n,), and the heights `found` below `eye` where at least `LEVEL_AREA` of horizontal surface
    shows (normals within 25 degrees of vertical; above the scanners, the bottoms of pipes side by
    side would look like one)."""

    def __init__(self, points: np.ndarray, spacing: float, eye: float, origins: np.ndarray | None = None) -> None:
        joined = _joined_mask(points)
        self.pts = pts = points[joined].astype(np.float64)
        self.origins = None if origins is None else origins[joined]  # each point's scanner (n, 3), if known
        self.normals = _normals(pts)
        self.nz = np.abs(self.normals[:, 2])
        self.c, self.r, self.h, self.z0, self.z1 = footprint(pts, square=True, normals=self.normals)
        self.cell = max(2 * spacing, 0.02, float(np.sqrt(4 * self.h.prod() / MAX_POINTS)))
        self.band = max(3 * spacing, 0.03)
        self.gap = max(2 * spacing, 0.02)  # between an edge's points, at most
        self.shape = np.maximum(np.ceil(2 * self.h / self.cell).astype(int), 1)
        self.local = ((pts[:, :2] - self.c) @ self.r + self.h) / self.cell  # in grid units (n, 2)
        self.ij = np.clip(np.floor(self.local).astype(int), 0, self.shape - 1)
        self.centres = np.indices(self.shape).reshape(2, -1).T + 0.5
        # points about a spacing apart in each cell, MAX_POINTS a level at most
        k = max(1, min(round(self.cell / max(spacing, 1e-3)), int(np.sqrt(MAX_POINTS / self.shape.prod()))))
        self.sub = (np.indices((k, k)).reshape(2, -1).T + 0.5) / k
        flat = pts[self.nz > 0.9, 2]
        found = _heights(flat, self.z0, self.gap, LEVEL_AREA / max(spacing, 1e-3) ** 2 / 2)
        self.found = [z for z in found if z < eye]
        self.eye = eye

    def underside(self, height: float, region: np.ndarray) -> float | None:
        """The underside of a slab topped at `height` (below `eye`) over `region` (bool grid), from
        the walls round its rim (points with horizontal normals on the cells either side of the
        region's edge): in each rim cell, followed down from the top, they stop at a gap wider
        than `gap` with nothing below it (down to `SLAB` and two gaps; a box's sparse sides have
        gaps and go on), within `SLAB` below the top and above the object's bottom; or they run
        on (a leg at a corner; a cabinet's sides everywhere). Where at least half the cells (and 3) stop, the lower quartile of
        where they stop; None where fewer do or the slab shows no thickness (half a `gap`)."""
        from dtpipe.stages._planes import dilate, erode

        if height >= self.eye:
            return None
        z, cells, gap = self.pts[:, 2], self.ij, self.gap
        outside = ~erode(region)  # beyond the grid too
        rim = outside & dilate(region)
        below = (self.nz < 0.5) & rim[cells[:, 0], cells[:, 1]] & (z < height) & (z > height - SLAB - 2 * gap)
        key = cells[below, 0] * region.shape[1] + cells[below, 1]
        seen = np.unique(key)
        stops = []
        for k in seen:
            seq = np.r_[height, np.sort(z[below][key == k])[::-1], -np.inf]
            last = int(np.flatnonzero(np.diff(seq) < -gap)[0])  # the lowest height before the first gap
            clear = np.isinf(seq[last + 1])  # and nothing below it
            if last and clear and seq[last] > max(height - SLAB, self.z0 + self.band):
                stops.append(seq[last])
        if len(stops) < max(3, len(seen) / 2):  # too few cells show an edge that stops
            return None
        bottom = float(np.quantile(stops, 0.25))  # a cell's lowest point lies a little above the edge's
        return bottom if height - bottom >= gap / 2 else None

    def edges(self, thin: bool = False) -> list[tuple[float, float, np.ndarray]]:
        """The slabs the scan shows only at their edge (a shelf board at the scanners' height, its
        top met at grazing angles, its underside turned away): heights where at least `LID_EDGE`
        cells each hold a run of points (each within `gap` of the next), at most `SLAB` tall, with
        at least `EDGE_CLEAR` of nothing above and below it in that cell, and either most of them
        on an upright face (`EDGE_UPRIGHT`) or nothing below it in the cells round it either
        (`_open_below`: a thin board's edge, whose normals turn every way between its face and the
        grazing returns off its top). A console's sloping panel, a robot's link or a pipe's side is
        none: its normals tilt and it goes on down beside the cell. Each is its (bottom, top): the
        medians over those cells, and those cells (k, 2).

        With `thin`, the edges of runs too short for that (fewer than 3 points, or under half a
        `gap` tall: a 3 cm board's edge seen from afar, one or two returns high), on the
        footprint's rim alone (`FRONT_RIM`; inside it a face's returns are no edge), with nothing
        within `EDGE_CLEAR` below them in the cells round them either (a sparse wall's returns
        have): their heights' spread (10th to 90th percentile, at least half a `gap`) shows the
        board's thickness (a rail's underside, at one height, shows none)."""
        z, cells = self.pts[:, 2], self.ij[:, 0] * self.shape[1] + self.ij[:, 1]
        order = np.lexsort((z, cells))
        zs, cs, upright = z[order], cells[order], (self.nz < EDGE_UPRIGHT)[order]
        start = np.r_[True, (np.diff(zs) > self.gap) | (np.diff(cs) != 0)]
        run = np.cumsum(start) - 1
        first, last = np.flatnonzero(start), np.r_[np.flatnonzero(start)[1:], len(zs)] - 1
        lo, hi = zs[first], zs[last]
        same_below = np.r_[False, cs[first[1:]] == cs[last[:-1]]]
        same_above = np.r_[cs[first[:-1]] == cs[last[1:]], False]
        below = np.where(same_below, lo - np.r_[-np.inf, hi[:-1]], np.inf)
        above = np.where(same_above, np.r_[lo[1:], np.inf] - hi, np.inf)
        count = np.bincount(run, minlength=len(first))
        tall = (hi - lo >= self.gap / 2) & (count >= 3)
        ok = (hi - lo <= SLAB) & (below >= EDGE_CLEAR) & (above >= EDGE_CLEAR)
        if thin:
            ok &= ~tall & self._rim(cs[first])
            ok[ok] = ~self.any_within(cs[first[ok]], lo[ok] - EDGE_CLEAR, lo[ok] - self.gap / 2,
                                      self.cells(EDGE_CLEAR), (zs, cs))  # fmt: skip
        else:
            ok &= tall
            standing = np.bincount(run, upright, len(first)) >= count / 2  # most of a run's normals level
            ok &= standing | self._open_below(zs, cs, lo, cs[first], ok & ~standing)
        out = []
        for top in _heights(hi[ok], self.z0, self.band, LID_EDGE):
            near = ok & (np.abs(hi - top) <= self.band)
            at = np.unique(cs[first[near]])
            if thin:  # their heights' spread shows the board's thickness
                low, high = np.quantile(lo[near], 0.1), np.quantile(hi[near], 0.9)
            else:
                low, high = np.median(lo[near]), np.median(hi[near])
            if high - low >= self.gap / 2 or not thin:
                out.append((float(low), float(high), np.c_[at // self.shape[1], at % self.shape[1]]))
        return out

    def _rim(self, cells: np.ndarray) -> np.ndarray:
        """Whether each flat cell number (k,) lies within `FRONT_RIM` (or a cell) of a side of the footprint."""
        at = (np.c_[cells // self.shape[1], cells % self.shape[1]] + 0.5) * self.cell
        reach = max(FRONT_RIM, self.cell)
        return np.any((at <= reach) | (at >= 2 * self.h - reach), axis=1)

    def _open_below(
        self, zs: np.ndarray, cs: np.ndarray, lo: np.ndarray, at: np.ndarray, ask: np.ndarray
    ) -> np.ndarray:
        """Whether the cells within `EDGE_CLEAR` of each run's cell `at` (k,) hold no point from
        `EDGE_CLEAR` to half a `gap` below its bottom `lo` (k,), for the runs `ask` (k,) bool that
        end at least `EDGE_CLEAR` above the object's bottom (False for the rest): a board's edge
        has open space below it and beside it (its underside lies at its bottom), a sloping
        panel or a pipe's side goes on down beside it. `zs`, `cs`: the points' heights and flat
        cell numbers, sorted by cell, then height."""
        ask = ask & (lo >= self.z0 + EDGE_CLEAR)
        out = np.zeros(len(at), bool)
        reach = self.cells(EDGE_CLEAR)
        out[ask] = ~self.any_within(at[ask], lo[ask] - EDGE_CLEAR, lo[ask] - self.gap / 2, reach, (zs, cs))
        return out

    def any_within(self, at: np.ndarray, low: np.ndarray, high: np.ndarray, reach: int,
                   keyed: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
        """Whether any point lies from `low` to `high` (k,) high in the cells within `reach` (a
        square window) of each flat cell number `at` (k,) (`keyed`: the points' heights and flat
        cells, sorted by cell, then height, where the caller has them)."""
        n = self.shape[1]
        if keyed is None:
            z, c = self.pts[:, 2], self.ij[:, 0] * n + self.ij[:, 1]
            order = np.lexsort((z, c))
            keyed = z[order], c[order]
        zs, cs = keyed
        if not len(zs):
            return np.zeros(len(at), bool)
        base = float(zs.min())
        span = float(zs.max()) - base + 1.0
        key = cs * span + (zs - base)  # one sorted key: cell, then height
        top = span - 0.5  # above every point, below the next cell's
        low = np.clip(np.asarray(low, float) - base, 0.0, top)
        high = np.clip(np.asarray(high, float) - base, 0.0, top)
        i, j = at // n, at % n
        hit = np.zeros(len(at), bool)
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                ii, jj = i + di, j + dj
                inside = (ii >= 0) & (ii < self.shape[0]) & (jj >= 0) & (jj < n)
                cell = (ii * n + jj)[inside]
                count = (np.searchsorted(key, cell * span + high[inside])
                         - np.searchsorted(key, cell * span + low[inside]))  # fmt: skip
                hit[np.flatnonzero(inside)[count > 0]] = True
        return hit

    def hollow(self, region: np.ndarray, bottom: float, top: float) -> float:
        """The share of `region`'s cells (bool grid) farther than `EDGE_CLEAR` inside its rim that
        hold points between `bottom` and `top`, more than half a `gap` from both (0 for a solid
        slab: its faces and its edge hold all its returns)."""
        from dtpipe.stages._planes import erode

        inner = region
        for _ in range(self.cells(EDGE_CLEAR)):
            inner = erode(inner)
        held = self.occupied(bottom + self.gap / 2, top - self.gap / 2)
        return float((held & inner).sum() / max(inner.sum(), 1))

    def occupied(self, low: float, high: float, flat: bool = False) -> np.ndarray:
        """The cells (bool grid) that hold a point between `low` and `high` high (`flat`: a point
        on a horizontal face, its normal within 25 degrees of vertical)."""
        z = self.pts[:, 2]
        inside = (z > low) & (z < high) & (self.nz > 0.9 if flat else True)
        cells = np.zeros(tuple(self.shape), bool)
        cells[self.ij[inside, 0], self.ij[inside, 1]] = True
        return cells

    def per_cell(self, mask: np.ndarray, highest: bool) -> np.ndarray:
        """The highest (or lowest) height of the points `mask` (n,) bool in each cell (grid; -inf
        or inf where none)."""
        out = np.full(int(self.shape.prod()), -np.inf if highest else np.inf)
        (np.maximum if highest else np.minimum).at(out, (self.ij[:, 0] * self.shape[1] + self.ij[:, 1])[mask],
                                                   self.pts[mask, 2])  # fmt: skip
        return out.reshape(tuple(self.shape))

    def cells(self, metres: float) -> int:
        """The cells that cover `metres`, at least."""
        return int(np.ceil(metres / self.cell))

    def front_low(self, cells: np.ndarray) -> bool:
        """Whether most of the cells (k, 2) lie nearer the footprint's low long side than its high one."""
        a = int(np.argmax(self.shape))
        return bool(np.median(cells[:, 1 - a]) < self.shape[1 - a] / 2)

    def front_cells(self, cells: np.ndarray) -> np.ndarray:
        """The cells (k, 2) within `FRONT_RIM` of the footprint's long side that most of them lie nearer to."""
        a = int(np.argmax(self.shape))
        side = cells[:, 1 - a] if self.front_low(cells) else self.shape[1 - a] - 1 - cells[:, 1 - a]
        return cells[side < self.cells(FRONT_RIM)]

    def front(self, cells: np.ndarray) -> np.ndarray | None:
        """The cells (bool grid) from the footprint's long side back to the object's back, over
        the length that the cells (k, 2) of an edge run along that side (those within
        `FRONT_RIM` of it, at least `LID_EDGE`), where they run from end to end (`FRONT_RUN` of
        it, first to last); else None. The back: the farthest line of cells along the side that
        holds `FRONT_DENSE` of the median line's points (strays behind a rack, the mixed pixels
        between it and the wall, are sparse)."""
        a = int(np.argmax(self.shape))
        depth, near = self.shape[1 - a], self.front_low(cells)  # near: the front is the low side
        along = self.front_cells(cells)[:, a]
        if len(along) < LID_EDGE or along.max() - along.min() + 1 < FRONT_RUN * self.shape[a]:
            return None
        lines = np.bincount(self.ij[:, 1 - a], minlength=depth)
        dense = np.flatnonzero(lines >= FRONT_DENSE * np.median(lines[lines > 0]))
        run = [slice(None), slice(None)]
        run[a] = slice(int(along.min()), int(along.max()) + 1)
        run[1 - a] = slice(0, int(dense.max()) + 1) if near else slice(int(dense.min()), depth)
        out = np.zeros(tuple(self.shape), bool)
        out[tuple(run)] = True
        return out

    def span(self, cells: np.ndarray, shorter: bool = False) -> float:
        """The share of the footprint's longer side (or `shorter` one) along which the cells (k, 2) lie."""
        a = int(np.argmin(self.shape) if shorter else np.argmax(self.shape))
        return float(len(np.unique(cells[:, a])) / self.shape[a])

    def bracketed(self, cells: np.ndarray) -> bool:
        """Whether the cells (k, 2) run across `BOARD_SPAN` of the footprint's shorter side within
        `BOARD_END` of each end of its longer one."""
        a = int(np.argmax(self.shape))
        along = (cells[:, a] + 0.5) * self.cell
        return all(len(np.unique(cells[end, 1 - a])) >= BOARD_SPAN * self.shape[1 - a]
                   for end in (along <= BOARD_END, along >= 2 * self.h[a] - BOARD_END))  # fmt: skip

    def deep(self, cells: np.ndarray) -> float:
        """How far across the footprint's shorter side the cells (k, 2) run in a line along its
        longer one (from the first to the last, m), the 90th percentile over the lines."""
        a = int(np.argmax(self.shape))
        order = np.argsort(cells[:, a], kind="stable")
        line, first = np.unique(cells[order, a], return_index=True)
        across = np.split(cells[order, 1 - a], first[1:])
        return float(np.quantile([q.max() - q.min() + 1 for q in across], 0.9) * self.cell) if len(line) else 0.0

    def hull(self, cells: np.ndarray, mid: np.ndarray) -> np.ndarray:
        """The cells (bool grid) of the convex hull of the cells (k, 2) and their reflections
        across the grid lines at `mid` / 2 (2,) (the footprint's mid-planes: `shape - 1`)."""
        from dtpipe.stages._planes import convex_hull, in_hull

        turned = [[mid[0], 0] + [-1, 1] * cells, [0, mid[1]] + [1, -1] * cells, mid - cells]
        region = in_hull(self.centres, convex_hull(np.concatenate([cells, *turned]) + 0.5)).reshape(self.shape)
        region[cells[:, 0], cells[:, 1]] = True
        return region

    def carried(self, height: float, near: np.ndarray, seeds: np.ndarray, under: float | None = None,
                own: bool = False, over: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """The cells (bool grid) a level at `height` covers: the convex hull of the cells of the
        points `near` it (n,) bool, reflected across the footprint's mid-planes (a top seen on two
        sides spans the box) or, `own`, across those of their own extent (a board seen at its
        front edge and posts spans the rack, not to a foot sticking out below), or the cells
        `over` (bool grid: another board's, for one seen only at the rack's end), less what lies
        beyond a wall rising from it (points with horizontal normals up to `LEVEL_RISE` above: a
        desk does not run on into the cabinet behind it) or, for a slab's underside at `under`, a
        wall that rises from it and runs on below that (a cabinet behind a desk, not a box on a
        shelf), as far as it joins the cells `seeds` (k, 2) (the level's own surface)."""
        from dtpipe.stages._planes import components

        shape, cells = self.shape, self.ij[near]
        free = over.copy() if over is not None else self.hull(cells, cells.min(0) + cells.max(0) if own else shape - 1)
        wall, z = self.nz < 0.5, self.pts[:, 2]
        rising = np.zeros(shape, bool)
        up = wall & (z > height + self.band) & (z < height + LEVEL_RISE)
        rising[self.ij[up, 0], self.ij[up, 1]] = True
        if under is not None:
            on = np.zeros(shape, bool)
            down = wall & (z < under - self.band) & (z > under - LEVEL_RISE)
            on[self.ij[down, 0], self.ij[down, 1]] = True
            rising &= on
        free &= ~rising
        labels, _ = components(free)
        joined = np.unique(labels[seeds[:, 0], seeds[:, 1]])
        return np.isin(labels, joined[joined >= 0])

    def surface(self, region: np.ndarray, height: float) -> np.ndarray:
        """Points (m, 3) about a spacing apart over the cells `region` (bool grid) at `height`."""
        at = np.argwhere(region)
        uv = ((at[:, None, :] + self.sub[None]).reshape(-1, 2)) * self.cell - self.h
        return np.c_[uv @ self.r.T + self.c, np.full(len(uv), height)]


def _stack(surfaces: list[tuple[np.ndarray, float, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surfaces [(points (m, 3), normal's z, part)] as points, normals (0, 0, z) and parts."""
    if not surfaces:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    pts = np.concatenate([p for p, _, _ in surfaces])
    normals = np.concatenate([np.broadcast_to([0.0, 0.0, up], p.shape) for p, up, _ in surfaces])
    return pts, normals, np.concatenate([np.full(len(p), part) for p, _, part in surfaces])


def levels(
    points: np.ndarray, spacing: float, eye: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on every level of `points`: the heights below `eye` (the lowest scanner's) where
    horizontal surface shows (`_Levels`), and the top (the highest height with 8 points within 3
    spacings below it: stray returns above it do not count) where it is below `eye` too (above the
    scanners the highest returns of pipes side by side made a plane across them; `lids` closes a
    solid's top there). A level covers the convex hull of
    the object's points within 3 spacings of its height, reflected across the footprint's
    mid-planes (a board seen at its front edge and posts spans the rack; a top seen on two sides
    spans the box), less what lies beyond a wall rising from it (points with horizontal normals up
    to `LEVEL_RISE` above: a desk does not run on into the cabinet behind it). A level below `eye`
    whose rim shows a slab's edge (`_Levels.underside`: a table's top) gets the slab's underside too, the
    same cells at its bottom. Normals point out of the slab (up, down at an underside); the third
    array numbers each point's level (an underside is a level of its own)."""
    g = _Levels(points, spacing, eye)
    pts, ij = g.pts, g.ij
    found = list(g.found)
    down = np.sort(pts[:, 2])[::-1]
    dense = np.flatnonzero(down[:-7] - down[7:] <= g.band) if len(down) > 8 else []
    top = float(down[dense[0]]) if len(dense) else g.z1  # the highest with 8 points a band below it
    if top < eye and (not found or top - max(found) > g.band):  # a top above the scanners: `lids`
        found.append(top)
    surfaces = []
    for part, height in enumerate(found):
        near = np.abs(pts[:, 2] - height) <= g.band
        flat = near & (g.nz > 0.9)
        if near.sum() < 8:
            continue
        region = g.carried(height, near, ij[flat] if flat.sum() >= 8 else ij[near])
        if not region.any():
            continue
        surfaces.append((g.surface(region, height), 1.0, part))
        bottom = g.underside(height, region)
        if bottom is not None:
            surfaces.append((g.surface(region, bottom), -1.0, len(found) + part))
    return _stack(surfaces)


def undersides(
    points: np.ndarray, spacing: float, eye: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the underside of every slab the scan shows from above (a table's or a
    workbench's top, a shelf board below the scanners): each level of `_Levels` whose own
    horizontal points' hull has a rim that shows a slab's edge (`_Levels.underside`), at the slab's bottom
    over that hull; nothing the scan does not show is carried further. Normals point down; the
    third array numbers each slab."""
    from dtpipe.stages._planes import convex_hull, in_hull

    g = _Levels(points, spacing, eye)
    surfaces = []
    for part, height in enumerate(g.found):
        cells = g.ij[(np.abs(g.pts[:, 2] - height) <= g.band) & (g.nz > 0.9)]
        region = in_hull(g.centres, convex_hull(cells + 0.5)).reshape(g.shape)
        region[cells[:, 0], cells[:, 1]] = True
        bottom = g.underside(height, region)
        if bottom is not None:
            surfaces.append((g.surface(region, bottom), -1.0, part))
    return _stack(surfaces)


def boards(
    points: np.ndarray, spacing: float, eye: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on both faces of every board the scan shows (shelf boards, decks, table tops),
    carried across the object (`_Levels.carried`, reflected across the middle of what lies at its
    height): seen from above below the scanners (`eye`: the lowest one's height) with an upright
    edge (`_Levels.edges`) down from it, its underside where that edge stops; seen from below
    above them with an edge up from it, its top likewise; or seen only at its edge (a board at the
    scanners' height). Where no edge shows at a height, a thin board's seen from afar, one or two
    returns high along the footprint's rim, stands in (`_Levels.edges` with `thin`); an edge too
    short for a board of its own across both ends of the object (`_Levels.bracketed`: a table's
    top seen from afar at its ends alone) spans it where no board is found at its height. A face shows
    `LEVEL_AREA` of returns a spacing apart, or of cells (a sparse scan's lines far apart; then
    over more than `RAIL` across). A board's face, with its edge (a
    neighbour hides some of its face, the angle some of its edge), or its lone edge runs along
    `BOARD_SPAN` of the object (a box on a shelf is no board); an edge seen in pieces too few for
    that (a rack's deck seen from afar, at grazing angles, its boxes hiding the rest) is one where
    they lie along the object's front and run from end to end (`_Levels.front`), and spans the
    object from there back to its back; or, seen only along its end (a rack seen end on: an edge
    within `BOARD_END` of it, along `BOARD_SPAN` of the shorter side, as thick as the widest board
    and `END_WITHIN` over it; not a thin board's, which a top frame's end rail looks like), takes
    the widest board's extent; one along its front too short for a
    board of its own, as thick as boards found, its front cells `END_WITHIN` over what they all
    cover (a rack's middle deck seen between the boxes on it), takes that; a face with no such edge
    is none either (a cabinet's top, pipes' bottoms seen from below: their sides curve); nor is a
    slab whose inside holds returns away from its rim (`_Levels.hollow` over `BOARD_SOLID`: a row
    of pipes seen from below and in front, a frame), nor an underside whose returns run less than
    `RAIL` across (a top rail's). A board whose faces' returns run `RAIL` across ends a spacing
    past them on each side where they reach within `BOARD_REACH` of its carried extent (the posts
    round it stand proud of it), and at a skirt hanging from it along a long side (`_skirted`: a
    conveyor's frame; brackets sticking out past it do not carry its belt out along its whole
    length). Normals point out of the board (up at a top, down at an
    underside); the third array numbers each board, both faces with it, for the stage to judge as
    one."""
    g = _Levels(points, spacing, np.inf)
    surfaces = []
    for part, b in enumerate(_boards(g, spacing, eye)):
        (top, _, _), (bottom, _, _) = b
        own = (g.nz > 0.9) & (g.pts[:, 2] >= bottom - g.band) & (g.pts[:, 2] <= top + g.band)
        for z0, up, r in b:
            pts = g.surface(_skirted(g, r, bottom, top, own), z0)
            if own.sum() >= 8 and g.deep(g.ij[own]) > RAIL:  # its faces show where it ends
                at = (pts[:, :2] - g.c) @ g.r + g.h  # metres in the footprint frame
                seen = g.local[own] * g.cell
                lo, hi = seen.min(0) - spacing, seen.max(0) + spacing
                lo = np.where(lo - at.min(0) <= BOARD_REACH, lo, -np.inf)
                hi = np.where(at.max(0) - hi <= BOARD_REACH, hi, np.inf)
                pts = pts[np.all((at >= lo) & (at <= hi), axis=1)]
            surfaces.append((pts, up, part))
    return _stack(surfaces)


def _skirted(g: _Levels, region: np.ndarray, bottom: float, top: float, own: np.ndarray) -> np.ndarray:
    """The cells (bool grid) of the board `region` of `g` (faces at `bottom` and `top`) less what
    lies more than a cell past a skirt along either long side: walls in its outer half (returns
    whose normals lie across it, each column's outermost) down to `SKIRT_DEPTH` under it, in
    `SKIRT_SHARE` of its columns, at one line (within a cell in 1 - `SKIRT_SHARE` of them),
    hanging from it (its highest returns a band under it at most) and with nothing as high as
    the board past it (in 1 - `SKIRT_SHARE` of the columns where both show). A conveyor's frame
    is one: brackets sticking out past it at the belt's height do not carry the belt out along
    its whole length. Boxes standing under a deck are none: their tops stop short of it, or its
    front edge runs on past them. Cells within a cell of the board's own returns (`own` (n,)
    bool: a bracket's top, a table's top seen over its overhang past the apron) stay."""
    from dtpipe.stages._planes import dilate

    a = int(np.argmax(g.shape))
    b = 1 - a
    z = g.pts[:, 2]
    cols = np.flatnonzero(region.any(axis=b))
    span = np.flatnonzero(region.any(axis=a))
    if not len(cols):
        return region
    half = (span[0] + span[-1] + 1) / 2
    across = np.abs((g.normals[:, :2] @ g.r)[:, b]) > 0.9  # walls facing across the board
    mine = np.isin(g.ij[:, a], cols)
    at_edge = mine & (z >= bottom - g.band / 4) & (z <= top + g.band / 4)  # anything as high as the board
    below = mine & (g.nz < 0.3) & (z < bottom) & (z > bottom - SKIRT_DEPTH)
    cut = np.zeros(tuple(g.shape), bool)
    for sign in (-1.0, 1.0):
        outer = sign * (g.local[:, b] - half) > 0
        lines = []
        for mask in (at_edge & outer, below & outer & across):  # each column's outermost returns
            line = np.full(g.shape[a], np.nan)
            at = g.ij[mask, a]
            order = np.argsort(at, kind="stable")
            col, first = np.unique(at[order], return_index=True)
            if len(col):
                line[col] = [np.quantile(part, 0.9 if sign > 0 else 0.1)
                             for part in np.split(g.local[mask, b][order], first[1:])]  # fmt: skip
            lines.append(line)
        skirt, both = np.isfinite(lines[1]), np.isfinite(lines[0]) & np.isfinite(lines[1])
        if skirt.sum() < SKIRT_SHARE * len(cols) or both.sum() < LID_EDGE:
            continue
        mid = float(np.median(lines[1][skirt]))
        hang = below & outer & across & (np.abs(g.local[:, b] - mid) <= 1)
        if (np.abs(lines[1][skirt] - mid) <= 1).mean() < 1 - SKIRT_SHARE or \
                not hang.any() or np.quantile(z[hang], 0.95) < bottom - g.band or \
                (sign * (lines[0][both] - lines[1][both]) <= 1).mean() < 1 - SKIRT_SHARE:  # fmt: skip
            continue  # no line, or the board (its edge, a deck's front) runs on past it
        centres = np.arange(g.shape[b]) + 0.5
        beyond = sign * (centres - mid) > 1  # cells whose middles lie more than a cell outside it
        cut |= beyond[None, :] if b == 1 else beyond[:, None]
    return region & ~(cut & ~dilate(np.isfinite(g.per_cell(own, highest=True))))


def _boards(g: _Levels, spacing: float, eye: float) -> list[list[tuple[float, float, np.ndarray]]]:
    """The boards of the points of `g` (see `boards`), each as its two faces: (height, normal's
    z, cells (bool grid)), the top first."""
    from dtpipe.stages._planes import dilate

    pts, ij, band = g.pts, g.ij, g.band
    flat = g.nz > 0.9
    need = LEVEL_AREA / max(spacing, 1e-3) ** 2 / 2
    dense = _heights(pts[flat, 2], g.z0, g.gap, need)
    # a face a sparse scan returns in lines far apart: too few points, but over `LEVEL_AREA` of
    # cells and across more than a rail's width (a rail's underside seen from below is none)
    sparse = [h for h in _heights(pts[flat, 2], g.z0, g.gap, need, ij[flat, 0] * g.shape[1] + ij[flat, 1],
                                  LEVEL_AREA / g.cell**2)
              if all(abs(h - d) > band for d in dense) and g.deep(ij[flat & (np.abs(pts[:, 2] - h) <= band)]) > RAIL]
    faces: list = [(h, "top" if h < eye else "under") for h in sorted(dense + sparse)]
    edges = g.edges()  # a face's edge shows its thickness; an edge seen alone must span the object too
    # then those of thin boards seen from afar, one or two returns high, where no edge is found
    thin = [e for e in g.edges(thin=True) if not any(abs(e[1] - hi) <= band for _, hi, _ in edges)]
    edges += thin

    def edge_of(h: float, seen: str) -> tuple[float, float, np.ndarray] | None:  # of a face seen from above or below
        return next((e for e in edges if abs((e[1] if seen == "top" else e[0]) - h) <= band), None)

    def shown(h: float, seen: str) -> np.ndarray:  # the cells of a face and of its edge
        edge = edge_of(h, seen)
        return np.concatenate([ij[flat & (np.abs(pts[:, 2] - h) <= band)], *([] if edge is None else [edge[2]])])

    faces = [(h, seen) for h, seen in faces if g.span(shown(h, seen)) >= BOARD_SPAN]
    alone = [(lo, hi, at) for lo, hi, at in edges if not any(lo - band <= h <= hi + band for h, _ in faces)]
    lone = [((lo, hi), "edge") for lo, hi, at in alone if g.span(at) >= BOARD_SPAN]
    short = [(lo, hi, at) for lo, hi, at in alone if g.span(at) < BOARD_SPAN]  # too little for a board of its own ...
    # ... but a board seen from afar at its front edge alone: few returns, along the front from end to end
    fronts = [((lo, hi), "edge", over) for lo, hi, at in short if (over := g.front(at)) is not None]
    # a board seen only at the rack's end: an edge there along its shorter side, as thick as one
    # that spans it; a thin one's is none (a top frame's end rail, seen one return high, is as thick)
    ends = [(lo, hi, at) for lo, hi, at in short
            if g.span(at, shorter=True) >= BOARD_SPAN and not any(at is e[2] for e in thin)]  # fmt: skip

    def board(h, seen: str, over: np.ndarray | None = None) -> list[tuple[float, float, np.ndarray]]:
        """Both faces of the board at face height `h` (or edge (lo, hi)): (height, normal z, region) each."""
        lo, hi = h if seen == "edge" else (h, h)
        near = (pts[:, 2] >= lo - band) & (pts[:, 2] <= hi + band)
        own = near & flat if seen != "edge" else near
        if near.sum() < 8:
            return []
        seeds = ij[own] if own.sum() >= 8 else ij[near]
        if seen != "edge":
            edge = edge_of(h, seen)
            if edge is None:
                return []  # a face with no edge to show a slab: no board (a cabinet's top, pipes' bottoms)
            lo, hi = (min(edge[0], h - g.gap / 2), h) if seen == "top" else (h, max(edge[1], h + g.gap / 2))
        both = ((hi, 1.0), (lo, -1.0))
        regions = [g.carried(hi, near, seeds, under=None if up > 0 else z0, own=True, over=over)
                   for z0, up in both]  # fmt: skip
        if g.hollow(regions[0], lo, hi) > BOARD_SOLID:
            return []  # returns between its faces, away from its rim: pipes side by side, a frame; no board
        return [(z0, up, r) for r, (z0, up) in zip(regions, both, strict=True)]

    # an underside seen no deeper than `RAIL` is a rail's (the rack's top rail seen from below: a
    # board's shows as far back as the tier under it lets the rays through), and so is the edge
    # at its height: no board (a top seen at the scanners' height shows a strip of grazing returns)
    faces = [(h, seen) for h, seen in faces
             if seen == "top" or g.deep(ij[flat & (np.abs(pts[:, 2] - h) <= band)]) > RAIL]  # fmt: skip
    boards_found = [b for b in (board(h, seen) for h, seen in faces + lone) if b]
    boards_found += [b for b in (board(h, seen, over=over) for h, seen, over in fronts) if b]
    if boards_found and ends:  # the widest board found: what a board seen at the rack's end spans too
        (top, _, widest), (bottom, _, _) = max(boards_found, key=lambda b: b[0][2].sum())
        widest, a = dilate(widest), int(np.argmax(g.shape))
        for lo, hi, at in ends:
            along = (np.median(at[:, a]) + 0.5) * g.cell
            if (min(along, 2 * g.h[a] - along) <= BOARD_END and abs((hi - lo) - (top - bottom)) <= g.gap
                    and widest[at[:, 0], at[:, 1]].mean() >= END_WITHIN):  # fmt: skip
                boards_found += [b for b in [board((lo, hi), "edge", over=widest)] if b]
    # an edge along the front as thick as boards found: another, over what they all cover (one
    # board's overreach, a top frame's seen from below, carries it no farther)
    for lo, hi, at in short:
        alike = [top[2] & under[2] for top, under in boards_found if abs((top[0] - under[0]) - (hi - lo)) <= g.gap]
        rim = g.front_cells(at)
        if not alike or len(rim) < LID_EDGE or any(abs(b[0][0] - hi) <= band or abs(b[1][0] - lo) <= band
                                                   for b in boards_found):  # fmt: skip
            continue
        common = np.logical_and.reduce(alike)
        if dilate(common)[rim[:, 0], rim[:, 1]].mean() >= END_WITHIN:
            boards_found += [b for b in [board((lo, hi), "edge", over=common)] if b]
    # an edge across both ends of the object (a table's top seen from afar at its ends alone): a
    # board between them, where none is found at its height
    for lo, hi, at in short:
        if g.bracketed(at) and not any(abs(b[0][0] - hi) <= band for b in boards_found):
            boards_found += [b for b in [board((lo, hi), "edge")] if b]
    return boards_found


def mirror(points: np.ndarray, spacing: float) -> tuple[np.ndarray, None]:
    """`points` joined to others (`_joined`: a stray off an edge, reflected, stands where a
    scanner saw empty) reflected across both vertical mid-planes of their footprint box and turned
    half a turn about its vertical axis (three copies); none unless at most `MIRROR_NEW` of each
    copy lands farther than `freespace.FILL` spacings from the scan: the object was seen all
    round, and the scan bears each reflection out where it overlaps. A copy that lands mostly
    where nothing was seen (a console seen from behind, its back turned to its front) is a
    guess the scan cannot check, and the copies that it can check say nothing of it."""
    from dtpipe.completion.freespace import FILL
    from dtpipe.stages import _o3d

    points = _joined(points)
    c, r, _, _, _ = footprint(points, square=True)
    local = (points[:, :2] - c) @ r  # box frame
    flips = np.array([(-1, 1), (1, -1), (-1, -1)], float)
    copies = np.concatenate([np.c_[(local * flip) @ r.T + c, points[:, 2]] for flip in flips])
    off = np.linalg.norm(copies - points[_o3d.nearest(points, copies)], axis=1)
    if ((off > FILL * spacing).reshape(len(flips), -1).mean(1) > MIRROR_NEW).any():
        return np.zeros((0, 3)), None
    return copies, None


def _facet_planes(pts: np.ndarray, normals: np.ndarray, fit: float, rng: np.random.Generator):
    """Planes (4,) and their inliers' indices (k,) of points (n, 3) with unit normals (n, 3), the
    largest first: each the best of `FACET_TRIES` hypotheses (a point and its normal) by the
    points within `fit` of it whose normals lie within 60 degrees of its own, refitted to them;
    up to `FACETS` planes, while one holds `FACET_POINTS` points."""
    from dtpipe.stages._planes import fit as fit_plane

    left = np.arange(len(pts))
    for _ in range(FACETS):
        if len(left) < FACET_POINTS:
            return
        seeds = rng.choice(left, min(FACET_TRIES, len(left)), replace=False)
        n, q = normals[seeds], pts[left]
        off = np.abs((q[None] - pts[seeds][:, None]) @ n[..., None])[..., 0]  # (tries, left)
        agree = np.abs(normals[left] @ n.T).T >= 0.5
        best = int(((off <= fit) & agree).sum(1).argmax())
        plane = fit_plane(q[(off[best] <= fit) & agree[best]], n[best])
        on = (np.abs(q @ plane[:3] + plane[3]) <= fit) & (np.abs(normals[left] @ plane[:3]) >= 0.5)
        if on.sum() < FACET_POINTS:
            return
        yield plane, left[on]
        left = left[~on]


def _between(regions: list[np.ndarray]) -> list[np.ndarray]:
    """The stretches (bool rasters) between pieces of one face that lie in line along it (their
    hulls, rasters of the same face, whose first axis is the face's longest direction): for each
    piece and the next along that axis, apart along it, each longer along it than across, whose
    extents across it overlap by `FACET_LINE` of the narrower's, the hull of both, less each,
    between them (a belt that its scanners met only at its ends). Pieces side by side across the
    face, or wider than long (a machine's side either side of a recess), are not joined."""
    from dtpipe.stages._planes import convex_hull, in_hull

    out: list[np.ndarray] = []
    if len(regions) < 2:
        return out
    spans = [(np.flatnonzero(r.any(1)), np.flatnonzero(r.any(0))) for r in regions]
    order = np.argsort([a.min() for a, _ in spans])
    centres = np.indices(regions[0].shape).reshape(2, -1).T + 0.5
    for i, j in zip(order[:-1], order[1:], strict=True):
        (ai, bi), (aj, bj) = spans[i], spans[j]
        overlap = min(bi.max(), bj.max()) - max(bi.min(), bj.min()) + 1
        if aj.min() <= ai.max() or overlap < FACET_LINE * min(len(bi), len(bj)):
            continue
        if len(ai) <= len(bi) or len(aj) <= len(bj):  # the face runs on along it in both
            continue
        cells = np.argwhere(regions[i] | regions[j]) + 0.5
        gap = in_hull(centres, convex_hull(cells)).reshape(regions[i].shape) & ~regions[i] & ~regions[j]
        gap[: ai.max() + 1] = False
        gap[aj.min() :] = False
        if gap.any():
            out.append(gap)
    return out


def facets(points: np.ndarray, spacing: float, origins: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Points on every flat face of the scan (a machine's side, a cabinet's top, a shelf board),
    over the convex hull of what the scan shows of it: the stretches a scanner met at a grazing
    angle and returned only a few points from, and a neighbour's narrow shadow across it. A face is a
    plane of at least `FACET_POINTS` points (`_facet_planes`) split into pieces whose returns lie
    within `FACET_BRIDGE` of each other; a piece is filled when its hull spans `FACET_AREA`, its
    bridged returns cover `FACET_COVER` of it and leave no stretch of it larger than `FACET_BAY`
    uncovered (a concave outline's hull closes a bay: a robot link's side round its cut-out), and
    inside its rim at most `FACET_THIN` points per return lie just off it (a plane through clutter
    is not a face). Two filled pieces of a face in line along it are joined (`_between`: the
    stretch between them, as a piece of its own; a belt its scanners met only at its ends).
    Normals face the scanners that saw the face (`origins` (n, 3): each point's scanner,
    world), else away from the points' centre; the third array numbers each piece."""
    from dtpipe.stages import _o3d
    from dtpipe.stages._planes import components, convex_hull, dilate, erode, frame, in_hull

    pts = points.astype(np.float64)
    if len(pts) < FACET_POINTS:
        return _stack([])
    pc = _o3d.cloud(pts)
    pc.estimate_normals(_o3d.o3d().geometry.KDTreeSearchParamKNN(12))  # sparse faces: their own returns
    normals = np.asarray(pc.normals)
    toward = (origins - pts) if origins is not None else pts - pts.mean(0)
    cell = max(2 * spacing, 0.02)
    bridge = max(1, int(round(FACET_BRIDGE / cell / 2)))
    sub = (np.indices((2, 2)).reshape(2, -1).T + 0.5) / 2  # points about a spacing apart in each cell
    out, part = [], 0
    fit = max(FACET_FIT, 1.5 * spacing)
    for plane, idx in _facet_planes(pts, normals, fit, np.random.default_rng(0)):
        o, u, v = frame(plane, pts[idx].mean(0))
        uv = np.c_[(pts[idx] - o) @ u, (pts[idx] - o) @ v]
        # the raster along the face's own longest direction, so that it turns with the object
        axis = np.linalg.eigh(np.cov(uv.T))[1][:, -1]
        u, v = axis[0] * u + axis[1] * v, -axis[1] * u + axis[0] * v
        uv = np.c_[(pts[idx] - o) @ u, (pts[idx] - o) @ v]
        lo = uv.min(0)
        ij = np.floor((uv - lo) / cell).astype(int)
        shape = tuple(ij.max(0) + 1)
        # the points just off the plane (within 3 fits), by cell: a face has few, clutter as many as on it
        off = np.abs(pts @ plane[:3] + plane[3])
        beside = (off > fit) & (off <= 3 * fit)
        bij = np.floor((np.c_[(pts[beside] - o) @ u, (pts[beside] - o) @ v] - lo) / cell).astype(int)
        bij = bij[np.all((bij >= 0) & (bij < shape), axis=1)]
        crowd = np.zeros(shape, int)
        np.add.at(crowd, (bij[:, 0], bij[:, 1]), 1)
        seen = np.zeros(shape, bool)
        seen[ij[:, 0], ij[:, 1]] = True
        bridged = seen
        for _ in range(bridge):
            bridged = dilate(bridged)
        labels, count = components(bridged)
        centres = np.indices(shape).reshape(2, -1).T + 0.5
        side = 1.0 if (toward[idx] @ plane[:3]).sum() >= 0 else -1.0
        filled: list[np.ndarray] = []  # the hulls of this face's filled pieces (bool rasters)
        for k in range(count):
            mine = labels[ij[:, 0], ij[:, 1]] == k
            if mine.sum() < FACET_POINTS:
                continue
            region = in_hull(centres, convex_hull(ij[mine] + 0.5)).reshape(shape)
            area = region.sum() * cell**2
            if area < FACET_AREA or (bridged & region).sum() < FACET_COVER * region.sum():
                continue
            # the largest stretch of the hull that no return comes near: a concave outline's bay (a
            # robot link's cut-out) is one, a sparse face's holes are many and small
            holes, _ = components(region & ~bridged)
            if np.bincount(holes[holes >= 0], minlength=1).max() > FACET_BAY * region.sum():
                continue
            # less its rim, where the faces beside it meet it
            inner = erode(region)
            if crowd[inner].sum() > FACET_THIN * mine.sum():
                continue
            # points half a cell apart within the hull of the returns themselves, not of their cells
            hull = convex_hull(uv[mine])
            at = ((np.argwhere(region)[:, None, :] + sub[None]).reshape(-1, 2)) * cell + lo
            at = at[in_hull(at, hull)]
            out.append((o + at[:, :1] * u + at[:, 1:] * v, side * plane[:3], part))
            part += 1
            filled.append(region)
        for gap in _between(filled):  # one face's pieces in line, apart where it returned nothing
            at = ((np.argwhere(gap)[:, None, :] + sub[None]).reshape(-1, 2)) * cell + lo
            out.append((o + at[:, :1] * u + at[:, 1:] * v, side * plane[:3], part))
            part += 1
    if not out:
        return _stack([])
    return (np.concatenate([p for p, _, _ in out]),
            np.concatenate([np.broadcast_to(n, p.shape) for p, n, _ in out]),
            np.concatenate([np.full(len(p), k) for p, _, k in out]))  # fmt: skip


def _spread(grid: np.ndarray, reach: int, fill=-np.inf) -> np.ndarray:
    """The largest value of a raster within `reach` cells of each cell over its first two axes (a
    square window; `fill` beyond its edge)."""
    padded = np.pad(grid, [(reach, reach)] * 2 + [(0, 0)] * (grid.ndim - 2), constant_values=fill)
    n, m = grid.shape[:2]
    span = range(-reach, reach + 1)
    return np.max([padded[reach + a : reach + a + n, reach + b : reach + b + m] for a in span for b in span], 0)  # fmt: skip


def _deep(g: _Levels, wall: np.ndarray, height: float, at: np.ndarray, floor: float | None = None) -> float:
    """The share of the rim cells `at` (k, 2) of the grid of `g` whose walls (points `wall` (n,)
    bool), counted with the 8 cells around, fill at least half the bands `g.band` high from
    `height` down `LID_DEPTH` (or 0.8 of the way down to `floor`, else to the object's bottom,
    where that is less)."""
    depth = min(LID_DEPTH, 0.8 * (height - (g.z0 if floor is None else floor)))
    bands = max(1, int(depth / g.band))
    z = g.pts[wall, 2]
    b = np.floor((height + g.band / 2 - z) / g.band).astype(int)
    ok = (b >= 0) & (b < bands)
    occupied = np.zeros((*g.shape, bands), bool)
    occupied[g.ij[wall][ok, 0], g.ij[wall][ok, 1], b[ok]] = True
    around = _spread(occupied, 1, fill=False)
    return float((around[at[:, 0], at[:, 1]].mean(1) >= 0.5).mean())


def _rims(g: _Levels, wall: np.ndarray, top: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """The rims of the points of `g` (walls `wall` (n,) bool; `top` (cells,): each cell's highest
    point), highest first: chains of at least `LID_EDGE` cells (gaps up to `LID_BRIDGE` bridged)
    whose walls end at one height with nothing above them, in the cell or the 8 around (a wall
    that goes on up next door, its returns sparse here, does not end). Each is its height (where
    its walls reach: grazing rays miss an edge's last centimetre) and its cells (k, 2)."""
    from dtpipe.stages._planes import components, dilate

    shape = tuple(g.shape)
    cell = g.ij[:, 0] * shape[1] + g.ij[:, 1]
    wall_top = np.full(int(g.shape.prod()), -np.inf)
    np.maximum.at(wall_top, cell[wall], g.pts[wall, 2])
    edge = np.isfinite(wall_top) & (_spread(top.reshape(shape), 1).ravel() <= wall_top + g.band)
    wall_top = wall_top.reshape(shape)
    rings = []
    for height in sorted(_heights(wall_top.ravel()[edge], g.z0, g.band, LID_EDGE), reverse=True):
        mask = edge.reshape(shape) & (np.abs(wall_top - height) <= g.band)
        grown = mask
        for _ in range(max(1, round(LID_BRIDGE / g.cell / 2))):
            grown = dilate(grown)
        labels, count = components(grown)
        for j in range(count):
            at = np.argwhere(mask & (labels == j))
            if len(at) >= LID_EDGE:
                rings.append((float(np.quantile(wall_top[at[:, 0], at[:, 1]], 0.9)), at))
    return rings


def _sides(g: _Levels, region: np.ndarray, height: float, held: np.ndarray, top: np.ndarray,
           spacing: float, seen: np.ndarray, floor: float) -> list[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """The sides of the lid at `height` over `region` (grid bool) of the points of `g`, as
    [(points (m, 3), outward normal (3,))], one per grid direction: down from its edge to the
    lower lid beside it (within 2 cells: the wall between them is no one's; `held`: each cell's
    lid height), else to `floor` (the object's bottom, or the board the block stands on), but
    not where the region or a higher part (a higher lid, points above it: `top`) is next door.
    k points across each cell, a spacing apart down, where the lid's returns end on that side in
    the cell's strip (a hidden back where its sides end; the outermost tenth left out, strays),
    within the cell or the one inside it, else at the cell's middle. No side faces a cell a
    scanner saw through (`seen`, bool grid) within `LID_SEEN`: the block's face there met that
    scanner's rays, and the scan holds it."""
    shape = tuple(g.shape)
    reach = g.cells(LID_SEEN)
    k = max(1, round(g.cell / max(spacing, 1e-3)))
    along = (np.arange(k) + 0.5) / k
    local = g.local
    own = region[g.ij[:, 0], g.ij[:, 1]]
    beside = _spread(np.where(held < height - g.band, held, -np.inf), 2)
    out = []
    for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        at = np.argwhere(region)
        nb = at + d
        on_grid = np.all((nb >= 0) & (nb < shape), axis=1)
        below = np.full(len(at), floor)
        below[on_grid] = np.maximum(beside[nb[on_grid, 0], nb[on_grid, 1]], floor)
        nbc = np.clip(nb, 0, np.array(shape) - 1)
        rises = np.maximum(held, top)[nbc[:, 0], nbc[:, 1]] > height + g.band  # a higher part next door
        keep = ~(on_grid & (region[nbc[:, 0], nbc[:, 1]] | rises)) & (below < height - g.band)
        for step in range(1, reach + 1):  # no side facing what a scanner saw through
            ahead = at + np.multiply(d, step)
            inside = np.all((ahead >= 0) & (ahead < shape), axis=1)
            keep[inside] &= ~seen[ahead[inside, 0], ahead[inside, 1]]
        at, below = at[keep], below[keep]
        if not len(at):
            continue
        a = 1 - abs(d[0])  # the grid axis the side faces along
        ends = np.full(shape[a], np.nan)
        for strip in np.unique(at[:, a]):
            mine = local[own & (g.ij[:, a] == strip), a]
            if len(mine):
                ends[strip] = np.quantile(mine, 0.9 if d[a] > 0 else 0.1)
        uv = np.repeat(at + 0.5, k, axis=0)
        uv[:, 1 - a] = np.repeat(at[:, 1 - a], k) + np.tile(along, len(at))
        end = ends[np.repeat(at[:, a], k)]
        inward = uv[:, a] - d[a]  # the middle of the cell inside
        lo, hi = np.minimum(inward, uv[:, a]) - 0.5, np.maximum(inward, uv[:, a]) + 0.5
        uv[:, a] = np.where(np.isfinite(end), np.clip(end, lo, hi), uv[:, a])
        low = np.repeat(below, k)
        steps = np.maximum(np.ceil((height - low) / max(spacing, 1e-3)).astype(int), 1)
        rows = np.repeat(np.arange(len(uv)), steps)
        frac = (np.arange(len(rows)) - np.repeat(np.cumsum(steps) - steps, steps) + 0.5) / steps[rows]
        zz = low[rows] + frac * (height - low[rows])
        xy = (uv[rows] * g.cell - g.h) @ g.r.T + g.c
        out.append((np.c_[xy, zz], np.r_[g.r @ np.array(d, float), 0.0]))
    return out


def _runs(g: _Levels, wall: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The walls `wall` (n,) bool of the points of `g` in bands `g.band` high from the object's
    bottom: each point's band (n,), and per cell and band (rows, cols, bands) whether the cell
    holds walls there, whether it or one of the 8 around does (a face's sparse returns fall in
    one cell or the next), and how many bands those run down unbroken from there (0 where none);
    None for an object of more than `LAYER_CELLS` cells and bands."""
    shape, bands = tuple(g.shape), int((g.z1 - g.z0) / g.band) + 2
    if int(np.prod(shape)) * bands > LAYER_CELLS:
        return None
    level = np.clip(((g.pts[:, 2] - g.z0) / g.band).astype(int), 0, bands - 1)
    own = np.zeros((*shape, bands), bool)
    own[g.ij[wall, 0], g.ij[wall, 1], level[wall]] = True
    walls = _spread(own, 1, fill=False)
    band = np.arange(bands, dtype=np.int32)
    last_gap = np.maximum.accumulate(np.where(walls, -1, band), axis=2)  # the last band with no walls, so far
    run = np.where(walls, band - last_gap, 0)
    return level, own, walls, run


def _stand(g: _Levels, runs: tuple, height: float, at: np.ndarray) -> float:
    """Where the walls of the rim cells `at` (k, 2) at `height` begin, running down unbroken
    (`runs`: `_runs`'): the median over the cells."""
    *_, run = runs
    b = int(np.clip((height - g.z0) / g.band, 0, run.shape[2] - 1))
    length = np.maximum(run[at[:, 0], at[:, 1], b], run[at[:, 0], at[:, 1], max(b - 1, 0)])
    return float(np.median(g.z0 + (b - length + 1) * g.band))


def _shelved(g: _Levels, wall: np.ndarray, runs: tuple) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """The rims of the blocks of the points of `g` (walls `wall` (n,) bool, `runs`: `_runs`')
    that stand under something higher (a box on a shelf board, below the board over it), highest
    first: cells (at least `LID_EDGE`, touching, or facing each other across the block:
    `_facing`) whose walls end at one height, having run down unbroken at least `LID_DEPTH` / 2,
    with nothing from a band above there up `LID_CLEAR` in the cell or the 8 around, and
    something above that (with nothing above at all, the rim is `_rims`'). Each is its height
    (as `_rims`'), its cells (k, 2) and the cells (bool grid) its lid may cover (`_facing`)."""
    from dtpipe.stages._planes import components, dilate

    shape, band = tuple(g.shape), g.band
    level, own, walls, run = runs
    ends = own & (run * band >= LID_DEPTH / 2)  # a cell's walls, run down far enough, ...
    ends[..., :-1] &= ~walls[..., 1:]  # ... that end there
    i, j, b = np.nonzero(ends)
    if not len(i):
        return []
    hi = np.full(len(i), -np.inf)  # their highest return in the band
    flat = (i * shape[1] + j) * walls.shape[2] + b  # sorted, as np.nonzero gives them
    mine = (g.ij[wall, 0] * shape[1] + g.ij[wall, 1]) * walls.shape[2] + level[wall]
    k = np.clip(np.searchsorted(flat, mine), 0, len(flat) - 1)
    hit = flat[k] == mine
    np.maximum.at(hi, k[hit], g.pts[wall, 2][hit])
    at = i * shape[1] + j
    ok = ~g.any_within(at, hi + band, hi + LID_CLEAR, 1)  # nothing just above, ...
    higher = np.full(int(ok.sum()), np.inf)
    ok[ok] = g.any_within(at[ok], hi[ok] + LID_CLEAR, higher, 1)  # ... something higher
    i, j, hi = i[ok], j[ok], hi[ok]
    rims = []
    for height in sorted(_heights(hi, g.z0, band, LID_EDGE), reverse=True):
        near = np.abs(hi - height) <= band
        mask = np.zeros(shape, bool)
        mask[i[near], j[near]] = True
        labels, count = components(dilate(mask))
        parts = [np.argwhere(mask & (labels == c)) for c in range(count)]
        for cells, cover in _facing(g, wall, height, [cells for cells in parts if len(cells) >= LID_EDGE]):
            ends = near & np.isin(i * shape[1] + j, cells[:, 0] * shape[1] + cells[:, 1])
            rims.append((float(np.quantile(hi[ends], 0.9)), cells, cover))
    return rims


def _facing(g: _Levels, wall: np.ndarray, height: float,
            parts: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """The rims `parts` at `height` (each its cells (k, 2)) of the points of `g`, joined where two
    face each other across one grid axis (their cells apart along it) over at least half the
    shorter one's span along the other, with no walls (`wall` (n,) bool) between them down
    `LID_DEPTH` / 2 from their height (a box's front and back, its sides hidden by its
    neighbours; not two cabinets side by side). Each is its cells and the cells (bool grid) its
    lid may cover: each part's hull reflected across the middle of its own extent (two sides
    seen span the block: `_Levels.hull`), and between two facing parts, the cells between them
    along the stretch both span."""
    z = g.pts[:, 2]
    near = wall & (z > height - LID_DEPTH / 2) & (z < height + g.band)
    walls = np.zeros(tuple(g.shape), bool)
    walls[g.ij[near, 0], g.ij[near, 1]] = True
    group = list(range(len(parts)))
    cover = [g.hull(p, p.min(0) + p.max(0)) for p in parts]

    def root(k: int) -> int:
        while group[k] != k:
            k = group[k]
        return k

    for a in range(len(parts)):
        for b in range(a + 1, len(parts)):
            for ax in (0, 1):
                (pa, qa), (pb, qb) = ((p[:, ax], p[:, 1 - ax]) for p in (parts[a], parts[b]))
                lo, hi = max(qa.min(), qb.min()), min(qa.max(), qb.max())
                first, second = sorted(((pa.min(), pa.max()), (pb.min(), pb.max())))
                if first[1] >= second[0] or hi - lo + 1 < 0.5 * min(np.ptp(qa) + 1, np.ptp(qb) + 1):
                    continue  # not apart along this axis, or not facing each other along the other
                span = np.zeros(tuple(g.shape), bool)
                if ax == 0:
                    span[first[0] : second[1] + 1, lo : hi + 1] = True
                    between = walls[first[1] + 1 : second[0], lo : hi + 1]
                else:
                    span[lo : hi + 1, first[0] : second[1] + 1] = True
                    between = walls[lo : hi + 1, first[1] + 1 : second[0]]
                if not between.any():
                    ra, rb = root(a), root(b)
                    group[rb] = ra
                    cover[ra] = cover[ra] | cover[rb] | span
    out: dict[int, list[np.ndarray]] = {}
    for k in range(len(parts)):
        out.setdefault(root(k), []).append(parts[k])
    return [(np.concatenate(cells), cover[k]) for k, cells in out.items()]


def _block(g: _Levels, wall: np.ndarray, height: float, at: np.ndarray, region: np.ndarray,
           stand: float | None, bottom: np.ndarray, roof: bool = False) -> tuple[np.ndarray, bool] | None:  # fmt: skip
    """The lid at `height` that the rim cells `at` (k, 2) of the walls `wall` (n,) bool of `g`
    make over the cells `region` (bool grid): those cells and whether it is solid; None
    where it makes none (see `lids`). It stands on `stand`, where its walls begin (a shelf
    board), if that lies `LID_DEPTH` / 2 above the object's bottom and below its rim, and is
    solid where at most `LID_HIDDEN` of its inner cells show points down to there (a box on a
    shelf hides what is behind it), else none; otherwise (or with `stand` None) it stands on the
    object's bottom and is solid where at most `LID_OPEN` of its inner cells show points below
    it (`bottom`: each cell's lowest point). A block that is not solid gets its lid alone where its
    rim runs round `LID_CLOSED` of its edge, or where it is a `roof` (see `lids`)."""
    from dtpipe.stages._planes import dilate, erode

    ring = np.zeros(tuple(g.shape), bool)
    ring[at[:, 0], at[:, 1]] = True
    if abs(_square(g.normals[ring[g.ij[:, 0], g.ij[:, 1]] & wall])) < LID_SQUARE:
        return None  # a drum's rim, a robot's base: no block
    floor = stand if stand is not None and min(stand - g.z0, height - stand) >= LID_DEPTH / 2 else None
    if _deep(g, wall, height, at, floor) < LID_DEEP:
        return None  # a board's edge, a deck's: no solid's sides
    below = bottom < height - g.band if floor is None else g.occupied(floor + g.band, height - g.band)
    inner = region.copy()
    for _ in range(2):
        inner = erode(inner)
    if region.sum() * g.cell**2 < LID_AREA or not inner.any():
        return None
    solid = (inner & below).sum() <= (LID_OPEN if floor is None else LID_HIDDEN) * inner.sum()
    edge_cells = region & ~erode(region)
    closed = (edge_cells & dilate(dilate(ring))).sum() >= LID_CLOSED * edge_cells.sum()
    if not (solid or ((closed or roof) and floor is None)):
        return None  # it shows what is below its top, and its rim does not go round: no block
    return region, solid


def _unseen(g: _Levels, region: np.ndarray, at: np.ndarray, height: float, low: float,
            through: Callable[[np.ndarray], np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The cells of `region` (bool grid), a lid's at `height`, that no scanner saw into, and those
    it saw into (bool grids). A cell is probed at its middle every band from two bands under
    the lid down `LID_DEPTH` (not below `low`); it was seen into where a ray that passed a probe
    ended on the block's own wall (`through`: world points (m, 3) -> where the rays past them
    ended, (scanners, m, 3), NaN where none did; an end within two cells of the region, under
    the lid, in a cell and band that hold wall returns). A ray that ended beyond the block passed
    over a top or a side too steep to return, and one that ended on a top skimmed it: neither
    proves anything. Seen cells count in stretches of `LID_EDGE` (not a stray ray's or a mixed
    pixel's) and reach on across empty cells for `LID_SEEN` (the wall the rays met lies that
    margin beyond them). What is left is kept where it joins the rim cells `at` (k, 2). So the
    lid leaves out the notch beside an L-shaped body's panel, which the rim's hull closes."""
    from dtpipe.stages._planes import components, dilate

    seen_cells = np.zeros(tuple(g.shape), bool)
    heights = np.arange(height - 2 * g.band, max(height - LID_DEPTH, low + g.band) - 1e-9, -g.band)
    if through is None or not region.any() or not len(heights):
        return region, seen_cells
    cells = np.argwhere(region)
    xy = ((cells + 0.5) * g.cell - g.h) @ g.r.T + g.c
    probe = np.c_[np.repeat(xy, len(heights), axis=0), np.tile(heights, len(cells))]
    ends = through(probe).reshape(-1, 3)
    ij = np.floor(((np.nan_to_num(ends[:, :2], nan=-1e9) - g.c) @ g.r + g.h) / g.cell).astype(np.int64)
    on = np.all((ij >= 0) & (ij < g.shape), axis=1) & (np.nan_to_num(ends[:, 2], nan=np.inf) < height + g.band)
    on[on] = dilate(dilate(region))[ij[on, 0], ij[on, 1]]
    wall = g.nz < 0.5  # ... on a wall's returns there (a ray that skims a top ends on the top)
    bands = int((g.z1 - g.z0) / g.band) + 3

    def key(cells: np.ndarray, z: np.ndarray) -> np.ndarray:  # a cell and a band, as one number
        band = np.clip(np.floor((z - g.z0) / g.band).astype(np.int64) + 1, 0, bands - 1)
        return (cells[:, 0] * g.shape[1] + cells[:, 1]) * bands + band

    keys = np.unique(key(g.ij[wall], g.pts[wall, 2]))
    end_key = key(ij[on], ends[on, 2])
    on[on] = np.isin(end_key, keys) | np.isin(end_key - 1, keys) | np.isin(end_key + 1, keys)
    seen = on.reshape(-1, len(cells), len(heights)).any(axis=(0, 2))
    seen_cells[cells[seen, 0], cells[seen, 1]] = True
    labels, count = components(seen_cells)  # a stretch of `LID_EDGE` cells, not a stray ray's
    sizes = np.bincount(labels[seen_cells], minlength=count)
    seen_cells &= np.isin(labels, np.flatnonzero(sizes >= LID_EDGE))
    if seen_cells.any():
        empty = region & ~g.occupied(height - LID_DEPTH, height + g.band)
        for _ in range(g.cells(LID_SEEN)):
            seen_cells |= dilate(seen_cells) & empty
    labels, _ = components(region & ~seen_cells)
    joined = np.unique(labels[at[:, 0], at[:, 1]])
    return np.isin(labels, joined[joined >= 0]), seen_cells


def lids(points: np.ndarray, spacing: float, through: Callable[[np.ndarray], np.ndarray] | None = None,
         eye: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Points on the hidden tops and sides of the solid blocks of `points` (a machine's body and
    the head on it, a cabinet), on the footprint grid of `_Levels` squared with the walls.

    A rim (`_rims`) makes a block where its walls run down `LID_DEPTH` (`_deep`: a board's or a
    deck's edge does not) and stand at right angles (`LID_SQUARE`: a drum's do not). The rim,
    reflected across the middle of its own extent (two sides seen span the block), encloses the
    lid at its height, less the cells a higher lid holds or something rises above and, with
    `through` (world points (m, 3) -> where the rays past them ended; the stage's free space),
    the cells a scanner saw into under it (`_unseen`: the notch beside an L-shaped body), over
    at least `LID_AREA`. A block stands on the object's bottom, or on the board or level its
    walls begin at (`_stand`, at a board's edge or a level, `LID_DEPTH` / 2 above the bottom: a
    box on a rack's top board). Where more than `LID_OPEN` of its inner cells (two in from its
    edge) show points below it (`LID_HIDDEN` down to a board it stands on), it is no solid (a
    bin, a shelf): it gets the lid alone where its rim runs round `LID_CLOSED` of its edge (a
    cabinet open in front) or is a roof: the object's top (no more than `LID_EDGE` cells hold
    anything over it) over `eye`, the lowest scanner's height (a console's canopy over its desk:
    what a scanner sees under a top from below says nothing of it), else nothing. A solid's lid
    gets its sides (`_sides`) down to what it stands on, but none facing what a scanner saw into.
    Normals point out of the block (up, or across at a side); the third array numbers each lid, its
    sides with it (a solid's sides are as hidden as its top), for the stage to judge as one.

    A block under something higher (`_shelved`: a box on a shelf board, the board over it) is a
    layer of its own: its rim also joins the rim it faces (`_facing`: the box's back), its lid
    leaves out the cells a lid of its layer holds or something rises into within `LID_CLEAR`,
    it is solid where its inside shows nothing down to what it stands on (`LID_HIDDEN`), and it
    gets its top alone: between its neighbours its sides' places are guesses (on the benchmark,
    with them the p95 went from 2.5 to 2.8 cm on a workshop)."""
    g = _Levels(points, spacing, np.inf)
    shape, everything = tuple(g.shape), np.ones(len(g.pts), bool)
    top, bottom = g.per_cell(everything, highest=True), g.per_cell(everything, highest=False)
    wall = g.nz < 0.5
    runs = _runs(g, wall)
    held = np.full(shape, -np.inf)  # the height of the lid over each cell
    found = []
    floors = [hi for _, hi, _ in g.edges()] + g.found  # the heights of boards and levels a block may stand on
    for height, at in _rims(g, wall, top):
        free = g.hull(at, at.min(0) + at.max(0)) & np.isinf(held) & (top <= height + g.band)
        stand = _stand(g, runs, height, at) if runs else g.z0  # it stands on the object's bottom, or ...
        on_board = any(abs(stand - f) <= 2 * g.band for f in floors)
        if not (on_board and min(stand - g.z0, height - stand) >= LID_DEPTH / 2):
            stand = None  # ... on a board its walls begin at (a box on a shelf with nothing over it)
        free, seen = _unseen(g, free, at, height, g.z0 if stand is None else stand, through)
        roof = height > eye and (top > height + g.band).sum() < LID_EDGE
        block = _block(g, wall, height, at, free, stand, bottom, roof)
        if block is not None:
            held[block[0]] = height
            found.append((height, *block, False, seen, stand))
    for height, at, cover in _shelved(g, wall, runs) if runs else []:  # ... as does a block under another
        taken = np.zeros(shape, bool)
        for h, region, *_ in found:
            if height - g.band <= h <= height + LID_CLEAR:
                taken |= region
        free = cover & ~taken & ~g.occupied(height + g.band, height + LID_CLEAR)
        stand = _stand(g, runs, height, at)
        free, seen = _unseen(g, free, at, height, max(stand, g.z0), through)
        block = _block(g, wall, height, at, free, stand, bottom)
        if block is not None:
            found.append((height, *block, True, seen, stand))
    out = []
    for lid, (height, region, solid, shelved, seen, stand) in enumerate(found):
        out.append((g.surface(region, height), np.array([0.0, 0.0, 1.0]), lid))
        if solid and not shelved:  # an open block (a cabinet open in front) gets its top alone, ...
            floor = g.z0 if stand is None else max(stand, g.z0)
            out += [(p, q, lid) for p, q in _sides(g, region, height, held, top, spacing, seen, floor)]
    if not out:
        return _stack([])
    return (np.concatenate([p for p, _, _ in out]),
            np.concatenate([np.broadcast_to(q, p.shape) for p, q, _ in out]),
            np.concatenate([np.full(len(p), j) for p, _, j in out]))  # fmt: skip


def _circle_fit(p: np.ndarray, centre: np.ndarray, radius: float, steps: int = 10) -> tuple[np.ndarray, float]:
    """The circle through 2-D points (k, 2) nearest them in least squares (Gauss-Newton from
    `centre` (2,), `radius`) -> centre (2,), radius."""
    x = np.r_[centre, radius]
    for _ in range(steps if len(p) >= 3 else 0):
        v = p - x[:2]
        d = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
        jac = np.c_[-v / d[:, None], -np.ones(len(p))]
        step = np.linalg.lstsq(jac, x[2] - d, rcond=None)[0]
        x = x + step
        if np.abs(step).max() < 1e-6:
            break
    return x[:2], float(x[2])


def longest_arc(angles: np.ndarray, step: float = 10.0) -> tuple[float, float]:
    """The longest stretch of a circle's `step`-degree sectors that angles (k,) (radians) each
    fill -> its degrees and its first angle (radians)."""
    bins = int(round(360 / step))
    full = np.zeros(bins, bool)
    full[np.floor((angles % (2 * np.pi)) / (2 * np.pi) * bins).astype(int) % bins] = True
    if full.all():
        return 360.0, 0.0
    start = int(np.argmin(full))  # from an empty sector round
    rolled = np.r_[np.roll(full, -start), False]
    edges = np.flatnonzero(np.diff(np.r_[False, rolled].astype(int)))
    first, ends = edges[::2], edges[1::2]
    k = int(np.argmax(ends - first))
    return float((ends[k] - first[k]) * step), float(np.radians(((first[k] + start) % bins) * step))


def _on(q: np.ndarray, n2: np.ndarray, centre: np.ndarray, radius: float, fit: float) -> np.ndarray:
    """Which section points q (k, 2), unit section normals n2 (k, 2), lie within `fit` of the
    circle at `centre` (2,) of `radius`, their normals along its radius (`PIPE_TURN`) -> (k,)."""
    v = q - centre
    d = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    return (np.abs(d - radius) < fit) & (np.abs(np.einsum("ij,ij->i", v, n2)) / d > PIPE_TURN)


def _sections(q: np.ndarray, n2: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Candidate circles of the section points q (k, 2) with unit section normals n2 (k, 2):
    each point (`PIPE_VOTERS` of them at most, seeded) votes for the centres a radius in from
    it along its normal, either way, over radii `PIPE_STEP` apart; the strongest cells of the
    vote (each with the 26 around), at most `PIPES`, each a centre (2,) and a radius. Only the
    cells voted for are kept (a 30 m line's section is 10^8 cells)."""
    share = min(1.0, PIPE_VOTERS / max(len(q), 1))
    if share < 1.0:
        pick = np.sort(np.random.default_rng(0).choice(len(q), PIPE_VOTERS, replace=False))
        q, n2 = q[pick], n2[pick]
    radii = np.arange(PIPE_RADIUS[0], PIPE_RADIUS[1] + 1e-9, PIPE_STEP)
    origin = q.min(0) - PIPE_RADIUS[1] - PIPE_STEP
    votes = []
    for sign in (1.0, -1.0):
        centres = q[:, None, :] - sign * radii[None, :, None] * n2[:, None, :]
        cells = np.floor((centres - origin) / PIPE_STEP).astype(np.int64).reshape(-1, 2)
        votes.append(np.c_[cells, np.tile(np.arange(len(radii)), len(q))])
    votes = np.concatenate(votes)
    shape = tuple(int(n) for n in votes.max(0) + 2)
    cells, count = np.unique(np.ravel_multi_index(votes.T, shape), return_counts=True)
    ijk = np.stack(np.unravel_index(cells, shape), 1)
    score = np.zeros(len(cells), np.int64)
    for step in np.indices((3, 3, 3)).reshape(3, -1).T - 1:  # each cell with the 26 around
        near = ijk + step
        ok = np.all((near >= 0) & (near < shape), axis=1)
        key = np.ravel_multi_index(near[ok].T, shape)
        at = np.minimum(np.searchsorted(cells, key), len(cells) - 1)
        hit = cells[at] == key
        score[np.flatnonzero(ok)[hit]] += count[at[hit]]
    out = []
    for _ in range(PIPES):
        best = int(np.argmax(score))
        if score[best] < PIPE_POINTS * share:
            break
        score[np.all(np.abs(ijk - ijk[best]) <= 3, axis=1)] = 0
        i, j, k = ijk[best]
        out.append((origin + (np.array([i, j]) + 0.5) * PIPE_STEP, float(radii[k])))
    return out


def pipes(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points all round the pipes and round columns of `points` (a pipe rack's pipes, seen from
    below: their tops above the scanners; a robot's base, its back to a wall), with outward
    normals, and each point's pipe.

    Along each of the footprint's two axes, and upright, the returns whose normals lie across
    the axis (`PIPE_ALONG`) are cut by a plane across it; their section's circles are found by
    a vote (`_sections`), each refitted to the returns on it (within half a spacing, at least
    5 mm, their normals along its radius, `PIPE_TURN`) and split along the axis where they
    break off (`PIPE_GAP`). A pipe is a stretch of at least `PIPE_POINTS` returns that runs
    `PIPE_LENGTH` radii, fills `PIPE_ARC` of its section in one stretch and holds nothing
    inside it (`PIPE_INNER`): a board's rounded lip fills less of a circle, a box's corner
    and a curved panel have what is behind them inside. Few returns lie just outside its round
    along its arc (out to 1.5 radii, `PIPE_OUTER`: a console's folded front, which a circle
    touches, runs on past it there). An upright one may be short and wide (a robot's base): it
    runs `PIPE_RISE` and fills `UPRIGHT_ARC` instead, and has next to no returns just outside
    its round (`UPRIGHT_OUTER`: a square post read as its inscribed round has its faces'
    returns there, out to its corners)."""
    pts = _joined(points.astype(np.float64))
    normals = _normals(pts)
    _, r, *_ = footprint(pts, square=True, normals=normals)
    fit = max(0.005, spacing / 2)
    z = np.array([0.0, 0.0, 1.0])
    frames = [(np.r_[a, 0.0], np.r_[-a[1], a[0], 0.0], z) for a in r.T]  # axis, across, up
    out = []
    for axis, across, up in [*frames, (z, frames[0][0], frames[0][1])]:
        upright = axis[2] > 0.5
        along = pts @ axis
        q = np.c_[pts @ across, pts @ up]
        n2 = np.c_[normals @ across, normals @ up]
        n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-9)
        free = np.abs(normals @ axis) < PIPE_ALONG
        if free.sum() < PIPE_POINTS:
            continue
        for centre, radius in _sections(q[free], n2[free]):
            for _ in range(4):  # refitted to the returns on it
                centre, radius = _circle_fit(q[free & _on(q, n2, centre, radius, fit)], centre, radius)
            if not PIPE_RADIUS[0] <= radius <= PIPE_RADIUS[1]:
                continue
            mine = np.flatnonzero(free & _on(q, n2, centre, radius, fit))
            free[mine] = False
            if len(mine) < PIPE_POINTS:
                continue
            a = np.sort(along[mine])
            cuts = np.flatnonzero(np.diff(a) > PIPE_GAP)
            for lo, hi in zip(a[np.r_[0, cuts + 1]], a[np.r_[cuts, len(a) - 1]], strict=True):
                run = mine[(along[mine] >= lo) & (along[mine] <= hi)]
                arc, first = longest_arc(np.arctan2(*(q[run] - centre).T[::-1]))
                span, dist = (along >= lo) & (along <= hi), np.linalg.norm(q - centre, axis=1)
                inside = span & (dist < radius - 2 * fit)
                length, need = (PIPE_RISE, UPRIGHT_ARC) if upright else (max(0.3, PIPE_LENGTH * radius), PIPE_ARC)
                if len(run) < PIPE_POINTS or hi - lo < length or arc < need or inside.sum() > PIPE_INNER * len(run):
                    continue
                # a square post's faces run on out to its corners, past its inscribed round; a
                # panel's folds that a circle touches run on past it
                turn = (np.arctan2(q[:, 1] - centre[1], q[:, 0] - centre[0]) - first) % (2 * np.pi)
                outer = span & (dist > radius + 2 * fit) & (dist < 1.5 * radius) & (turn <= np.radians(arc))
                if outer.sum() > (UPRIGHT_OUTER if upright else PIPE_OUTER) * len(run):
                    continue
                around = max(8, int(np.ceil(2 * np.pi * radius / spacing)))
                steps = np.linspace(lo, hi, int(np.ceil((hi - lo) / spacing)) + 1)
                t, th = (m.ravel() for m in np.meshgrid(steps, np.arange(around) * 2 * np.pi / around))
                ring = np.cos(th)[:, None] * across + np.sin(th)[:, None] * up
                out.append((t[:, None] * axis + centre[0] * across + centre[1] * up + radius * ring, ring))
    if not out:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int)
    return (np.concatenate([p for p, _ in out]), np.concatenate([n for _, n in out]),
            np.concatenate([np.full(len(p), k) for k, (p, _) in enumerate(out)]))  # fmt: skip


def _beam_width(top: np.ndarray, at: tuple[int, int], inward: tuple[int, int], height: float, gap: float,
                reach: int) -> int:  # fmt: skip
    """The cells from the face cell `at` inward (`inward`: a grid step) that hold the top of a beam
    at `height` (`top`: each cell's highest point, -inf where empty): a run of tops within `gap`
    of it (one empty cell between them at most), ended by a lower top seen beyond it; 0 where
    none ends so within `reach` cells, or it is under 2 cells wide (no thickness to go by)."""
    last, empty = 0, 0
    for step in range(1, reach + 3):
        i, j = at[0] + inward[0] * step, at[1] + inward[1] * step
        if not (0 <= i < top.shape[0] and 0 <= j < top.shape[1]):
            return 0
        t = top[i, j]
        if not np.isfinite(t):
            empty += 1
            if empty > 1 and not last:
                return 0
        elif abs(t - height) <= gap and empty <= 1:
            last, empty = step, 0
        else:
            return last + 1 if t < height - gap and 2 <= last + 1 <= reach else 0
    return 0


def _open_beyond(top: np.ndarray, d: tuple[int, int]) -> np.ndarray:
    """The cells (bool grid) whose neighbour a grid step `d` away holds nothing (`top`: each cell's
    highest point, -inf where empty), or lies off the grid."""
    beyond = np.pad(np.isinf(top), 1, constant_values=True)
    return beyond[1 + d[0] : 1 + d[0] + top.shape[0], 1 + d[1] : 1 + d[1] + top.shape[1]]


def _twin(g: _Levels, top: np.ndarray, low: np.ndarray, facing: np.ndarray, a: int, sign: int,
          at_line: float, lo: int, hi: int, w: int, height: float, bottom: float) -> float | None:  # fmt: skip
    """The face line (grid units along axis `a`) of a beam's twin: the outer face of a rail like it
    across the object (a conveyor's two rails), facing the other way (`sign`: +1 along the axis)
    where the scan shows it without its top (met from far off, at a grazing angle; `beams` needs
    the top's strip for a rail's width): on the line with the most cells, beyond at least twice
    the beam's width `w` from its face line `at_line`, within its stretch [`lo`, `hi`] along, that
    are the object's outside that way (nothing in the next cell, or in the one after: a face
    astride two cells) and hold face returns (`facing` (n,): normals within `BEAM_FACING` of the
    axis), at least `LID_EDGE` of them, whose returns reach the
    beam's `height` (95th percentile, within a band) and stop where its `bottom` does (5th, within
    a band), with nothing below that in their cells. None where no line does."""
    shape = tuple(g.shape)
    across, along = g.ij[:, a], g.ij[:, 1 - a]
    step = np.zeros(2, int)
    step[a] = sign
    beyond = _open_beyond(top, tuple(step))
    ahead = np.clip(g.ij + step, 0, np.array(shape) - 1)
    outside = beyond[g.ij[:, 0], g.ij[:, 1]] | beyond[ahead[:, 0], ahead[:, 1]]
    far = (across - at_line) * sign >= 2 * w
    mine = facing & outside & far & (along >= lo) & (along <= hi)
    if mine.sum() < LID_EDGE:
        return None
    lines, counts = np.unique(across[mine], return_counts=True)
    near = np.array([counts[np.abs(lines - q) <= 1].sum() for q in lines])
    line = int(lines[np.argmax(near)])
    on = mine & (np.abs(across - line) <= 1)
    cells = np.unique(g.ij[on, 0] * shape[1] + g.ij[on, 1])
    if len(np.unique(along[on])) < LID_EDGE:
        return None
    z = g.pts[on, 2]
    if abs(np.quantile(z, 0.95) - height) > g.band or abs(np.quantile(z, 0.05) - bottom) > g.band:
        return None
    if np.mean(low.ravel()[cells] >= bottom - g.gap) < 0.9:  # it stops there: nothing below
        return None
    return float(np.median(g.local[on, a]))


def beams(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the hidden back and bottom of each raised box-section beam the scan shows on
    one face and its top (a conveyor's side rails, a frame's rails), on the footprint grid of
    `_Levels`: a face (returns whose normals lie within `BEAM_FACING` of a grid axis, in cells
    with nothing in the next one along it: the object's outside) that runs down `LID_DEPTH`
    from the top of its cell to a bottom `LID_DEPTH` / 2 above the object's, with nothing below
    that in its cell (the beam is raised; a block's front goes on down), whose top runs inward
    as a strip (`_beam_width`: at least 2 cells, at most `BEAM_WIDTH`) that ends at a lower top
    seen beyond it (the deck between the rails), with nothing inside it (no return under the
    strip more than two bands below its top: a closed section). `LID_EDGE` such cells along one
    face line, each within `LID_BRIDGE` of the next, make a beam, along as far as the face runs
    on (its cells one within `LID_BRIDGE` of the next): its back is the face's returns there
    (between the face's median bottom and its median top) moved the strip's median width
    inward, its bottom a spacing apart under the strip at that bottom. A rail's twin across the
    object, whose outer face alone the scan shows (`_twin`: a conveyor's far rail, its top met
    at a grazing angle or not at all), gets the rail's section mirrored across the mid-plane
    between the two faces: its back, its bottom and its top's returns. Normals point out of the
    beam (inward, away from the face; down; up on a twin's top); the third array numbers each
    beam."""
    g = _Levels(points, spacing, np.inf)
    shape, z, everything = tuple(g.shape), g.pts[:, 2], np.ones(len(g.pts), bool)
    top, low = g.per_cell(everything, highest=True), g.per_cell(everything, highest=False)
    flat_normals = g.normals[:, :2] @ g.r  # in the grid's frame
    reach = max(2, int(BEAM_WIDTH / g.cell))
    bridge = max(1, int(LID_BRIDGE / g.cell))
    k = max(1, round(g.cell / max(spacing, 1e-3)))
    out: list = []
    made: list[tuple[tuple[int, int], float, int, int]] = []  # each beam's facing, face line and stretch along it
    found: list[tuple] = []  # each beam's facing, face, stretch, width, top, bottom and what its scan shows
    # the returns facing along each grid axis, either way
    facings = [(np.abs(flat_normals[:, a]) > BEAM_FACING) & (g.nz < 0.3) for a in (0, 1)]
    for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        a, sign = (0, d[0]) if d[0] else (1, d[1])  # the grid axis the face faces along, and which way
        facing = facings[a]
        face_top, face_bottom = g.per_cell(facing, highest=True), g.per_cell(facing, highest=False)
        beyond = _open_beyond(top, d)  # nothing in the cell it faces
        with np.errstate(invalid="ignore"):
            face = ((face_top - face_bottom >= LID_DEPTH) & (face_bottom >= g.z0 + LID_DEPTH / 2) & beyond
                    & (np.abs(top - face_top) <= g.band) & (low >= face_bottom - g.gap))  # fmt: skip
        at = np.argwhere(face)
        if not len(at):
            continue
        inward = (-d[0], -d[1])
        first = np.clip(at + inward, 0, np.array(shape) - 1)
        height = np.maximum(top[at[:, 0], at[:, 1]], top[first[:, 0], first[:, 1]])  # a rounded corner
        width = np.array([_beam_width(top, (i, j), inward, h, g.gap, reach) for (i, j), h in zip(at, height, strict=True)])
        for step in range(1, reach + 1):  # a closed section: nothing under its top's strip
            under = np.clip(at + np.multiply(inward, step), 0, np.array(shape) - 1)
            width[(width > step) & (low[under[:, 0], under[:, 1]] < height - 2 * g.band)] = 0
        across, along = at[:, a], at[:, 1 - a]
        sure = np.flatnonzero(width > 0)
        for run in _runs_along(across[sure], along[sure], bridge):
            run = sure[run]
            if len(run) < LID_EDGE:
                continue
            at_line = float(np.median(across[run]))
            line = np.abs(across - at_line) <= 1  # the face runs on: so does the beam
            lo, hi = _reach(np.sort(along[line]), int(along[run].min()), int(along[run].max()), bridge)
            if any(e == d and abs(m - at_line) <= 1 and lo <= h1 and h0 <= hi for e, m, h0, h1 in made):
                continue  # another run on the same face line made this beam
            made.append((d, at_line, lo, hi))
            w, h = int(np.median(width[run])), float(np.median(height[run]))
            b = float(np.median(face_bottom[at[run, 0], at[run, 1]]))
            front = at_line + 0.5 + sign * 0.5  # the face's side of its cell, grid units
            # the back: the face's own returns moved onto it (as dense as the scan there: a denser
            # back outweighs the face in the mesh's fit, which then bulges out past it)
            mine = (facing & (np.abs(g.ij[:, a] - at_line) <= 1) & (g.ij[:, 1 - a] >= lo) & (g.ij[:, 1 - a] <= hi)
                    & (z >= b - g.band) & (z <= h + g.band))  # fmt: skip
            moved = g.local[mine].copy()
            moved[:, a] = front - sign * w
            face_pts = np.c_[(moved * g.cell - g.h) @ g.r.T + g.c, z[mine]]
            ts = np.arange(lo, hi + 1, 1.0 / k) + 0.5 / k
            strip = np.zeros((len(ts) * w * k, 2))
            strip[:, 1 - a] = np.repeat(ts, w * k)
            strip[:, a] = np.tile(front - sign * (np.arange(w * k) + 0.5) / k, len(ts))
            inside = -(g.r @ np.array(d, float))
            beam = len(made) - 1
            out.append((face_pts, np.r_[inside, 0.0], beam))
            bottom = np.c_[(strip * g.cell - g.h) @ g.r.T + g.c, np.full(len(strip), b)]
            out.append((bottom, np.array([0.0, 0.0, -1.0]), beam))
            # what the rail shows and implies, for its twin: its back, its bottom and its top's returns
            cap = (g.ij[:, 1 - a] >= lo) & (g.ij[:, 1 - a] <= hi) & (np.abs(z - h) <= g.band) & (g.nz > 0.9)
            cap &= (g.local[:, a] - front) * sign <= 0
            cap &= (g.local[:, a] - (front - sign * w)) * sign >= 0
            shown = [(moved, z[mine]), (strip, np.full(len(strip), b)), (g.local[cap], z[cap])]
            found.append((d, float(np.median(g.local[mine, a])), lo, hi, w, h, b, shown))
    for d, face, lo, hi, w, h, b, shown in found:  # a conveyor's other rail, its top unseen
        a, sign = (0, d[0]) if d[0] else (1, d[1])
        twin = _twin(g, top, low, facings[a], a, -sign, face, lo, hi, w, h, b)
        other = (-d[0], -d[1])
        if twin is None or any(e == other and abs(m - twin) <= 1 and lo <= h1 and h0 <= hi for e, m, h0, h1 in made):
            continue  # none, or a beam of its own
        made.append((other, twin, lo, hi))
        beam = len(made) - 1
        for (plan, heights), normal in zip(shown, (np.r_[g.r @ np.array(d, float), 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]),
                                           strict=True):  # fmt: skip
            plan = plan.copy()
            plan[:, a] = face + twin - plan[:, a]  # mirrored across the mid-plane between the two faces
            out.append((np.c_[(plan * g.cell - g.h) @ g.r.T + g.c, heights], np.asarray(normal, float), beam))
    if not out:
        return _stack([])
    return (np.concatenate([p for p, _, _ in out]),
            np.concatenate([np.broadcast_to(q, p.shape) for p, q, _ in out]),
            np.concatenate([np.full(len(p), j) for p, _, j in out]))  # fmt: skip


def _runs_along(across: np.ndarray, along: np.ndarray, bridge: int) -> list[np.ndarray]:
    """The cells (their positions `across` a face line and `along` it, (k,)) as runs: on one line
    (within a cell of each other) and each within `bridge` cells of the next along it -> the
    indices of each run."""
    order = np.lexsort((along, across))
    runs, current = [], [order[0]] if len(order) else []
    for q in order[1:]:
        p = current[-1]
        if abs(across[q] - across[p]) <= 1 and along[q] - along[p] <= bridge:
            current.append(q)
        else:
            runs.append(np.array(current))
            current = [q]
    return runs + [np.array(current)] if current else runs


def _reach(line: np.ndarray, lo: int, hi: int, bridge: int) -> tuple[int, int]:
    """[lo, hi] grown along the sorted positions `line` as far as each lies within `bridge` of it."""
    for q in line[line < lo][::-1]:
        if lo - q > bridge:
            break
        lo = int(q)
    for q in line[line > hi]:
        if q - hi > bridge:
            break
        hi = int(q)
    return lo, hi


def _clear_over(g: _Levels, held: set, face: np.ndarray, a: int, cols: np.ndarray) -> np.ndarray:
    """Whether the scanner saw over the front's top in each of the columns `cols` (k,) along grid
    axis `a` (the front's returns `face` (n,) bool): no cell and band of `g` that holds a return
    (`held`: (row, column, band) keys) lies on the ray from the scanner of the column's highest
    return to a band over it, from 10 cm before it back to the scanner (a board's lip in front
    hides the front's top: the edge seen there is its shadow's)."""
    idx = np.flatnonzero(face)
    if not len(idx):
        return np.zeros(len(cols), bool)
    order = idx[np.lexsort((g.pts[idx, 2], g.ij[idx, a]))]
    last = np.r_[g.ij[order[1:], a] != g.ij[order[:-1], a], True]  # each column's highest return
    highest = dict(zip(g.ij[order[last], a].tolist(), order[last].tolist(), strict=True))
    out = np.zeros(len(cols), bool)
    for k, u in enumerate(cols.tolist()):
        if u not in highest:
            continue
        start = g.pts[highest[u]] + [0.0, 0.0, g.band]
        ray = g.origins[highest[u]] - start
        length = float(np.linalg.norm(ray))
        q = start + np.outer(np.arange(0.1, max(length, 0.1), g.cell / 2) / max(length, 1e-9), ray)
        ij = np.floor(((q[:, :2] - g.c) @ g.r + g.h) / g.cell).astype(int)
        inside = np.all((ij >= 0) & (ij < g.shape), axis=1)
        h = np.floor((q[inside, 2] - g.z0) / g.band).astype(int)
        out[k] = not any(key in held for key in zip(ij[inside, 0].tolist(), ij[inside, 1].tolist(), h.tolist(), strict=True))
    return out


def loads(points: np.ndarray, spacing: float, origins: np.ndarray | None = None, eye: float = np.inf
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Points on the hidden tops of the loads a rack's boards carry (boxes on its shelves, above
    the scanners and seen only in front), on the footprint grid of `_Levels`, for points seen from
    `origins` (n, 3: each point's scanner; none without them, as which way a face looks is where
    its scanner stood). On each board (`boards`; `eye`: the scanners' lowest height) under
    another, or on the top board of a rack of `RACK_BOARDS` or more (what stands on a desk's top,
    a lamp, is `lids`'), a load's front is a face across the rack (returns whose normals lie within
    `LOAD_FACING` of its depth, seen from that side) that, in a column along the rack (with the
    one either side, what lies at its depth: a sparse scan's stripes; its returns within 2 cells
    of their median depth), rises from within `LOAD_FOOT` of the board's top at least `LOAD_RISE`
    to under the next board (or the rack's top), and ends there (nothing just over its top at
    its depth: a post runs on up). Columns each within `LID_BRIDGE` of the next whose fronts'
    tops step at most `LOAD_STEP` (or a gap) from one to the next and lie within a band of their
    median, along `LOAD_WIDTH`, make a load. Its top, at that height, runs back from the front
    to the rack's far side (what lies at the board's height and above), in each column only as
    far as the first cell that holds returns inside it (its back seen from behind, a thing
    behind it, a crate's inside) or on the board's top (the ray to it passed over a shorter
    load), less the cells where something rises above it, as far as it joins the front. A column whose front's
    top the scanner did not see over (`_clear_over`: a lip in front hid it) or that rises to the
    next board makes none. Where the tops of loads seen from either side overlap, the higher
    holds (a front's top seen lower than the box's is a shadow's edge). Each covers `LID_AREA`
    and more than a strip (5 cells deep somewhere). Normals point up; the third array numbers
    each load."""
    from dtpipe.stages._planes import components, erode

    if origins is None or len(origins) != len(points):
        return _stack([])
    g = _Levels(points, spacing, np.inf, origins)
    shape, z = tuple(g.shape), g.pts[:, 2]
    a = int(np.argmax(g.shape))  # along the rack; b across it
    b = 1 - a
    boards = sorted((faces[1][0], faces[0][0]) for faces in _boards(g, spacing, eye))  # (bottom, top) each
    if len(boards) < 2:
        return _stack([])  # no shelf under another
    # what bounds each board's loads: the next board's underside; on a rack's top board (one of
    # `RACK_BOARDS` or more: a desk's top over its low board is none), the rack's highest return
    ceilings = [under for under, _ in boards[1:]] + ([float(z.max())] if len(boards) >= RACK_BOARDS else [])
    held = set(zip(g.ij[:, 0].tolist(), g.ij[:, 1].tolist(),
                   np.floor((g.pts[:, 2] - g.z0) / g.band).astype(int).tolist(), strict=True))  # fmt: skip
    across = np.abs((g.normals[:, :2] @ g.r)[:, b]) > LOAD_FACING
    towards = np.sign(((g.origins - g.pts)[:, :2] @ g.r)[:, b])  # the side its scanner stood on
    bridge = max(1, int(LID_BRIDGE / g.cell))
    out: list = []
    for (bottom, floor), ceiling in zip(boards, ceilings, strict=False):
        on = (z > floor + g.band) & (z < ceiling - g.gap)  # what stands on the board
        if on.sum() < LID_EDGE:
            continue
        near, far = np.quantile(g.local[(z > bottom - g.band) & (z < ceiling - g.gap), b], [0.01, 0.99])
        # what stops a load's top going back: returns inside it, or on the board's top
        board_top = g.occupied(floor - g.band, floor + g.band, flat=True)
        found: list[tuple[np.ndarray, float]] = []  # each load's cells and height
        for sign in (-1.0, 1.0):  # fronts seen from -b run back to `far`, from +b to `near`
            face = on & (g.nz < 0.3) & across & (towards == sign)
            if face.sum() < LID_EDGE:
                continue
            depth = np.full(shape[a], np.nan)  # where the front lies in each column: its returns' median
            idx = np.flatnonzero(face)
            idx = idx[np.argsort(g.ij[idx, a], kind="stable")]
            col, first = np.unique(g.ij[idx, a], return_index=True)
            depth[col] = [np.median(part) for part in np.split(g.local[idx, b], first[1:])]
            face[face] = np.abs(g.local[face, b] - depth[g.ij[face, a]]) <= 2  # not what lies before or behind it
            top, foot = np.full(shape[a], -np.inf), np.full(shape[a], np.inf)
            col, across_at, zf = g.ij[face, a], g.local[face, b], z[face]
            for step in (-1, 0, 1):  # each column with the one either side, what lies at its depth
                to = np.clip(col + step, 0, shape[a] - 1)
                with np.errstate(invalid="ignore"):
                    mine = (col + step == to) & (np.abs(across_at - depth[to]) <= 2)
                np.maximum.at(top, to[mine], zf[mine])
                np.minimum.at(foot, to[mine], zf[mine])
            # the front's edge: its last returns' normals turn towards the top, so they are no face's
            with np.errstate(invalid="ignore"):
                edge = on & (np.abs(g.local[:, b] - depth[g.ij[:, a]]) <= 2) & (z > top[g.ij[:, a]]) \
                    & (z <= top[g.ij[:, a]] + 2 * g.band)  # fmt: skip
            np.maximum.at(top, g.ij[edge, a], z[edge])
            seen_top = np.zeros(shape[a], bool)  # the scanner saw over the front's top: no shadow's edge
            tops = np.flatnonzero(np.isfinite(top) & np.isfinite(depth))
            seen_top[tops] = _clear_over(g, held, face, a, tops)
            # the front ends at its top: nothing just over it at its depth (a post runs on up)
            with np.errstate(invalid="ignore"):
                over = (np.abs(g.local[:, b] - depth[g.ij[:, a]]) <= 2) & (z > top[g.ij[:, a]] + g.band) \
                    & (z < np.minimum(top[g.ij[:, a]] + g.band + EDGE_CLEAR, ceiling - g.gap))  # fmt: skip
            seen_top[g.ij[over, a]] = False
            with np.errstate(invalid="ignore"):
                standing = np.flatnonzero((foot <= floor + LOAD_FOOT) & (top >= floor + LOAD_RISE) & np.isfinite(depth)
                                          & (top < ceiling - g.gap - g.band) & seen_top)  # fmt: skip
            groups: list[list[int]] = []
            for u in standing:  # a step between two loads' tops ends one
                if (groups and u - groups[-1][-1] <= bridge and abs(top[u] - top[groups[-1][-1]]) <= max(g.gap, LOAD_STEP)
                        and abs(top[u] - np.median(top[groups[-1]])) <= g.band):  # fmt: skip
                    groups[-1].append(int(u))
                else:
                    groups.append([int(u)])
            for run in groups:
                if (run[-1] - run[0] + 1) * g.cell < LOAD_WIDTH:
                    continue
                height, start = float(np.quantile(top[run], 0.9)), float(np.median(depth[run]))  # as `_rims`
                back = far if sign < 0 else near
                stop = g.occupied(floor + g.band, height - g.band) | board_top
                cols = np.arange(run[0], run[-1] + 1)
                step = 1 if back > start else -1
                lines = np.arange(int(np.floor(start)), int(np.floor(back)) + step, step)
                lines = lines[(lines >= 0) & (lines < shape[b])]
                if not len(lines):
                    continue
                stops = stop[cols][:, lines] if a == 0 else stop[lines][:, cols].T  # (columns, lines)
                stops[:, : g.cells(2 * g.gap) + 1] = False  # the front's own returns
                ends = np.where(stops.any(1), stops.argmax(1), len(lines))
                region, front = np.zeros(shape, bool), np.zeros(shape, bool)
                for u, e in zip(cols, ends, strict=True):
                    cells = (u, lines[: e + 1]) if a == 0 else (lines[: e + 1], u)
                    region[cells] = True
                    front[(u, lines[0]) if a == 0 else (lines[0], u)] = True
                region &= ~g.occupied(height + g.band, ceiling - g.gap)  # something rises above it
                labels, _ = components(region)
                joined = np.unique(labels[front & region])
                region &= np.isin(labels, joined[joined >= 0])
                found.append((region, height))
        # where loads seen from either side overlap, the higher top holds: a front seen lower than
        # the box is the edge of a shadow (a lip in front), never the other way round
        best = np.full(shape, -np.inf)
        for region, height in found:
            best[region] = np.maximum(best[region], height)
        for region, height in found:
            region = region & (best <= height)
            if region.sum() * g.cell**2 >= LID_AREA and erode(erode(region)).any():  # not a strip
                out.append((g.surface(region, height), 1.0, len(out)))
    return _stack(out)


def _held(z: np.ndarray, bottom: float, band: float) -> int:
    """How many height bands `band` tall, counted from `bottom`, the heights `z` (k,) fall in."""
    return len(np.unique(np.floor((z - bottom) / band)))


def _runs_on(g: _Levels, at: np.ndarray, facing: np.ndarray, u: float, axis: int, span: tuple[float, float],
             ends: np.ndarray, bands: int) -> bool:  # fmt: skip
    """Whether the face at `u` along grid `axis` (the points' places `at` and normals `facing` in the
    grid's frame, (n, 2)) runs on within `POST_CLEAR` past either end of its `span` across it (a
    gap off it) in more than `POST_LINE` of the `bands` height bands between `ends` (a rack's
    boards' edges, flush with its uprights, hold a few)."""
    z = g.pts[:, 2]
    on = (g.nz < 0.3) & (np.abs(facing[:, axis]) > POST_FACING) & (np.abs(at[:, axis] - u) <= g.gap) \
        & (z >= ends[0]) & (z <= ends[1])  # fmt: skip
    v = at[on, 1 - axis]
    return any(_held(z[on][past], ends[0], g.band) > POST_LINE * bands
               for past in ((v < span[0] - g.gap) & (v > span[0] - POST_CLEAR),
                            (v > span[1] + g.gap) & (v < span[1] + POST_CLEAR)))  # fmt: skip


def posts(points: np.ndarray, spacing: float, origins: np.ndarray | None = None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Points on the hidden faces of every upright box-section post the scan shows on two
    adjacent faces at least (a table's leg, a rack's upright, a pipe rack's post: the scanners
    see the faces towards them, and nothing of the two behind). A post: cells of the footprint
    grid of `_Levels` whose returns with horizontal normals hold `POST_FILL` of the height bands
    over at least `POST_HEIGHT`, joined, within `POST_WIDTH` along each grid axis; of its
    returns `POST_SQUARE` face along a grid axis (normals within `POST_FACING` of it: a round
    column's turn between) and on each of two adjacent sides `POST_RETURNS` at least, flat
    (within a `gap` of their median), neither running on past the post (`_runs_on`: a wall's
    corner seen only where it is tall). A side not seen (returns down less than `POST_FILL` of
    its height) lies where its few returns do, else where the faces across it end (the
    `POST_ENDS` quantile of their returns in the post's cells); its face, as wide as the post and
    as tall as the seen faces (to the object's bottom where they reach it), is what is returned,
    with normals out of the post. A face more than `POST_INSIDE` of whose returns were seen from the
    post's side of it (`origins` (n, 3): each point's scanner; none without them) is a flange
    seen from both sides, an angle's or a channel's: no post. The third array numbers each post."""
    from dtpipe.stages._planes import components, dilate

    if origins is None or len(origins) != len(points):
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    g = _Levels(points, spacing, np.inf, origins)
    z, at = g.pts[:, 2], g.local * g.cell  # heights, and where in the grid's frame (n, 2, metres)
    facing = g.normals[:, :2] @ g.r  # the normals in the grid's frame (n, 2)
    seen_at = (g.origins[:, :2] - g.c) @ g.r + g.h  # where each point's scanner stood, likewise
    wall = np.flatnonzero(g.nz < 0.3)
    cell = g.ij[wall, 0] * g.shape[1] + g.ij[wall, 1]
    band = np.floor((z[wall] - g.z0) / g.band).astype(int)
    pairs = np.unique(np.c_[cell, band], axis=0)
    keys, first, count = np.unique(pairs[:, 0], return_index=True, return_counts=True)
    low, high = pairs[first, 1], pairs[first + count - 1, 1]
    tall = ((high - low + 1) * g.band >= POST_HEIGHT) & (count >= POST_FILL * (high - low + 1))
    grid = np.zeros(int(g.shape.prod()), bool)
    grid[keys[tall]] = True
    labels, n = components(dilate(grid.reshape(tuple(g.shape))))
    widest = int(POST_WIDTH / g.cell) + 2  # cells, the dilation's one either side
    out: list[tuple[np.ndarray, np.ndarray, int]] = []  # each hidden face's points, normals and post
    found = 0
    for k in range(n):
        cells = np.argwhere(labels == k)
        if np.any(cells.max(0) - cells.min(0) + 1 > widest):
            continue  # a wall's, a cabinet's side
        mine = wall[labels[g.ij[wall, 0], g.ij[wall, 1]] == k]
        square = np.abs(facing[mine]) > POST_FACING  # (m, 2): along grid axis 0, 1
        if square.any(1).mean() < POST_SQUARE:
            continue
        faces = {}  # (axis, sign) -> its position along the axis and its returns
        groups = {}  # axis -> the flat, tall groups of returns facing along it
        for axis in (0, 1):
            on = mine[square[:, axis]]
            on = on[np.argsort(at[on, axis])]
            cut = np.flatnonzero(np.diff(at[on, axis]) > 2 * g.gap) + 1
            groups[axis] = [(float(np.median(at[q, axis])), q) for q in np.split(on, cut)
                            if len(q) >= POST_RETURNS and np.ptp(z[q]) >= POST_HEIGHT
                            and np.quantile(np.abs(at[q, axis] - np.median(at[q, axis])), 0.9) <= g.gap]  # fmt: skip
        for axis in (0, 1):  # which way each faces: out of the post, away from what runs across it
            if len(groups[axis]) >= 2:  # both: the outermost two
                faces[axis, -1.0], faces[axis, 1.0] = groups[axis][0], groups[axis][-1]
            elif groups[axis] and groups[1 - axis]:
                u, q = groups[axis][0]
                behind = np.median(at[np.concatenate([x for _, x in groups[1 - axis]]), axis])
                faces[axis, 1.0 if behind < u else -1.0] = (u, q)
        if {axis for axis, _ in faces} != {0, 1}:
            continue  # one face: how deep the post runs is unknown
        if any(np.mean(np.sign(seen_at[q, axis] - u) != sign) > POST_INSIDE for (axis, sign), (u, q) in faces.items()):
            continue  # a face seen from inside too: a flange, an angle's or a channel's, no box
        ends = np.quantile(z[mine], [0.02, 0.98])
        bands = max(1, int((ends[1] - ends[0]) / g.band) + 1)
        shown = {side for side, (_, q) in faces.items()  # a face returned down its height, not a few grazing returns
                 if _held(z[q], ends[0], g.band) >= POST_FILL * bands}  # fmt: skip
        spans = {}
        for axis in (0, 1):  # the post's extent along each axis: both its faces, or one and where those across it end
            plus, minus = faces.get((axis, 1.0)), faces.get((axis, -1.0))
            if plus and minus:
                spans[axis] = (minus[0], plus[0])
                continue
            u, inward = (plus[0], -1.0) if plus else (minus[0], 1.0)  # the post runs from it, away from where it faces
            depth = (at[mine, axis] - u) * inward
            plane = (depth > -g.gap) & (depth < POST_WIDTH) & (z[mine] >= ends[0]) & (z[mine] <= ends[1])
            plane &= np.any([np.abs(at[mine, 1 - axis] - v) <= g.gap for (other, _), (v, _) in faces.items()
                             if other == 1 - axis], axis=0)  # fmt: skip
            far = float(np.quantile(depth[plane], POST_ENDS))  # the faces across it hold returns: it has some
            spans[axis] = tuple(sorted((u, u + inward * far)))
        if any(not (2 * spacing <= hi - lo <= POST_WIDTH) for lo, hi in spans.values()):
            continue
        if any(_runs_on(g, at, facing, u, axis, spans[1 - axis], ends, bands) for (axis, _), (u, _) in faces.items()):
            continue  # a seen face runs on past it: a wall's corner, seen where it is tall
        bottom = g.z0 if ends[0] - g.z0 <= 2 * g.band else float(ends[0])
        heights = np.arange(bottom, ends[1] + spacing / 2, spacing)
        for axis in (0, 1):
            for sign in (-1.0, 1.0):
                if (axis, sign) in shown:
                    continue
                lo, hi = spans[1 - axis]
                across = np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / spacing)) + 1))
                uv = np.zeros((len(across), 2))
                uv[:, axis], uv[:, 1 - axis] = spans[axis][1 if sign > 0 else 0], across
                plan = (uv - g.h) @ g.r.T + g.c
                face = np.c_[np.repeat(plan, len(heights), 0), np.tile(heights, len(plan))]
                normal = np.zeros(2)
                normal[axis] = sign
                out.append((face, np.broadcast_to(np.r_[g.r @ normal, 0.0], face.shape), found))
        found += 1
    if not out:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    return (np.concatenate([f for f, _, _ in out]), np.concatenate([nn for _, nn, _ in out]),
            np.concatenate([np.full(len(f), part) for f, _, part in out]))  # fmt: skip


PRIORS = {"box": box, "cylinder": cylinder, "mirror": mirror, "levels": levels, "undersides": undersides,
          "boards": boards, "facets": facets, "lids": lids, "pipes": pipes, "beams": beams,
          "loads": loads, "posts": posts}  # fmt: skip
