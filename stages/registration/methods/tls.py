"""tls: every pair of scans registered with no guess, the pairs that agree as a pose graph."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from dtpipe import progress
from dtpipe.stages.registration.candidates import ransac, top_view
from dtpipe.stages.registration.icp import Diverged, Fit, evaluate, icp
from dtpipe.stages.registration.pose_graph import (
    Edges,
    along_tree,
    components,
    inconsistent,
    optimise,
    spanning_tree,
)
from dtpipe.stages.registration.shared import Registration, Settings

log = logging.getLogger(__name__)

CANDIDATE_ICP_ITERATIONS = 10  # coarse ICP of each candidate before it is scored
# Coarse points of the moving scan in a candidate's ICP and score (it only ranks them).
CANDIDATE_SAMPLE = 5_000
CONFLICT_WEIGHT = 5.0  # candidate score = fitness - CONFLICT_WEIGHT * conflict
CONFLICT_RATIO = 3.0  # a pair is unused above CONFLICT_RATIO x the site's lowest conflict ...
CONFLICT_FLOOR = 0.04  # ... unless that is below CONFLICT_FLOOR


@dataclass
class _Pair:
    i: int
    j: int
    fit: Fit | None  # scan j onto scan i; None when nothing aligned
    conflict: float
    why: str = ""


@dataclass
class _Links:
    """What the pairs say: the edges kept (with their scores), and per scan (n,) its best fitness
    among pairs without conflicts and its worst conflict among pairs fit enough but conflicting."""

    best: np.ndarray
    clashes: np.ndarray
    edges: Edges = field(default_factory=dict)
    scores: dict[tuple[int, int], float] = field(default_factory=dict)


def register(reg: Registration) -> dict[int, np.ndarray]:
    """Poses of the scans linked to the first one (or the largest linked group), in its frame."""
    n = len(reg.scans)
    all_pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    with progress.scaled(0.0, 0.8):
        results = [pair(reg, i, j) for i, j in progress.track(all_pairs, note="pairs")]
    limit = _conflict_limit(results, reg.config)
    links = _links(reg, results, limit)
    contradicted = _drop_contradicted(reg, links.edges, links.scores)
    group, ref = _linked_group(n, links.edges)
    _explain_unlinked(reg, group, ref, links, contradicted, limit)
    poses, used = _poses(reg, group, ref, links)
    names = {s.name: k for k, s in enumerate(reg.scans)}
    for p in reg.pairs:
        p["used"] = (names[p["a"]], names[p["b"]]) in used
    progress.report(0.85, "pose graph")
    if reg.config.refine and len(poses) > 2:
        with progress.scaled(0.85, 0.15):
            reg.refine_onto_rest(poses, ref)
    return poses


def pair(reg: Registration, i: int, j: int) -> _Pair:
    """Register scan j onto scan i globally (T: j's frame -> i's frame)."""
    si, sj = reg.scans[i], reg.scans[j]
    ci, cj = reg.site.coarse(si), reg.site.coarse(sj)
    if min(len(ci.points), len(cj.points)) < 6:
        return _Pair(i, j, None, 0.0, "fewer than 6 points on the coarse grid")
    best = _best_candidate(reg, i, j, _candidates(reg, i, j))
    if best is None:
        return _Pair(i, j, None, 0.0, "no candidate alignment")
    try:
        fit = reg.two_step_icp(sj, ci, reg.site.fine(si), best)
    except Diverged as e:
        return _Pair(i, j, None, 0.0, str(e))
    return _Pair(i, j, fit, reg.site.conflict(i, j, fit.T))


def _candidates(reg: Registration, i: int, j: int) -> list[np.ndarray]:
    """Alignments (4, 4) j -> i to try: RANSAC over FPFH matches (mutual ones when at least 9 are)
    and, for levelled scans, the top-view yaw search."""
    c = reg.config
    ci, cj = reg.site.coarse(reg.scans[i]), reg.site.coarse(reg.scans[j])
    (fi, index_i), (fj, index_j) = reg.site.features(reg.scans[i]), reg.site.features(reg.scans[j])
    j_to_i, _ = index_i(fj)
    i_to_j, _ = index_j(fi)
    src = np.arange(len(fj))
    mutual = i_to_j[j_to_i] == src
    if mutual.sum() >= 9:  # as open3d does: all matches when too few are mutual
        src = src[mutual]
    rng = np.random.default_rng([c.seed, i, j])
    candidates = ransac(
        cj.points[src], ci.points[j_to_i[src]], 1.5 * c.voxel, c.ransac_iterations, c.ransac_confidence, rng
    )
    if c.levelled:
        candidates += top_view(cj.points, ci.points, c.voxel)
    return candidates


def _best_candidate(reg: Registration, i: int, j: int, candidates: list[np.ndarray]) -> np.ndarray | None:
    """The candidate that scores best after a short coarse ICP: its fitness on i's fine grid less
    CONFLICT_WEIGHT times its free-space conflict; None when every candidate diverges."""
    c = reg.config
    ci, fine_i, cj = reg.site.coarse(reg.scans[i]), reg.site.fine(reg.scans[i]), reg.site.coarse(reg.scans[j])
    moving = cj.points[:: -(-len(cj.points) // CANDIDATE_SAMPLE)]
    best: tuple[float, np.ndarray] | None = None
    for T0 in candidates:
        try:
            T = icp(moving, ci, T0, 2 * c.voxel, CANDIDATE_ICP_ITERATIONS).T
        except Diverged:
            continue
        score = evaluate(moving, fine_i, T, reg.dist).fitness - CONFLICT_WEIGHT * reg.site.conflict(i, j, T)
        if best is None or score > best[0]:
            best = (score, T)
    return None if best is None else best[1]


def _conflict_limit(results: list[_Pair], c: Settings) -> float:
    """The most conflict a pair may have and be used: max_conflict, or less on a site whose fit
    pairs conflict little. Conflicts have a floor set by the scanner (mixed pixels, outliers,
    moving things): a pair far above this site's best pair is a mirror image, even when below
    max_conflict."""
    typical = [p.conflict for p in results if p.fit is not None and p.fit.fitness >= c.min_fitness]
    limit = c.max_conflict
    if typical:
        limit = min(limit, max(CONFLICT_FLOOR, CONFLICT_RATIO * min(typical)))
    return limit


def _links(reg: Registration, results: list[_Pair], limit: float) -> _Links:
    """Log and report each pair, and keep those fit enough and within `limit` as edges."""
    c, n = reg.config, len(reg.scans)
    links = _Links(best=np.zeros(n), clashes=np.zeros(n))
    for p in results:
        i, j = p.i, p.j
        a, b = reg.scans[i].name, reg.scans[j].name
        if p.fit is None:
            log.info("%s <- %s: not registered (%s)", a, b, p.why)
            reg.pairs.append({"a": a, "b": b, "fitness": 0.0, "rmse": 0.0, "conflict": 0.0, "used": False})
            continue
        f = p.fit
        ok = f.fitness >= c.min_fitness and p.conflict <= limit
        log.info(
            "%s <- %s: fitness %.2f, RMSE %.3f m, conflict %.3f%s",
            a,
            b,
            f.fitness,
            f.rmse,
            p.conflict,
            "" if ok else " (not used)",
        )
        reg.pairs.append(
            {"a": a, "b": b, "fitness": f.fitness, "rmse": f.rmse, "conflict": p.conflict, "used": False}
        )
        if p.conflict <= limit:
            links.best[[i, j]] = np.maximum(links.best[[i, j]], f.fitness)
        elif f.fitness >= c.min_fitness:
            links.clashes[[i, j]] = np.maximum(links.clashes[[i, j]], p.conflict)
        if ok:
            links.edges[(i, j)] = f
            links.scores[(i, j)] = f.fitness - CONFLICT_WEIGHT * p.conflict
    return links


def _drop_contradicted(reg: Registration, edges: Edges, scores: dict[tuple[int, int], float]) -> set[int]:
    """Drop from `edges` the pairs their loops contradict; the scans they linked."""
    contradicted: set[int] = set()
    for i, j, k in inconsistent(edges, scores, 2 * reg.config.voxel):
        a, b = reg.scans[i].name, reg.scans[j].name
        log.info("%s <- %s: not used, contradicted by its loops through %s", a, b, reg.scans[k].name)
        del edges[(i, j)]
        contradicted |= {i, j}
    return contradicted


def _linked_group(n: int, edges: Edges) -> tuple[set[int], int]:
    """The scans linked to the first one or, if it links to none, the largest linked group; its first scan."""
    groups = components(n, list(edges))
    group = groups[0]
    if len(group) == 1 and n > 1:
        group = max(groups, key=len)
    return group, min(group)


def _explain_unlinked(
    reg: Registration, group: set[int], ref: int, links: _Links, contradicted: set[int], limit: float
) -> None:
    """Say in `reg.failed` why each scan outside `group` did not register."""
    c, best, clashes = reg.config, links.best, links.clashes
    for k in range(len(reg.scans)):
        if k in group:
            continue
        if best[k] < c.min_fitness and clashes[k] > 0:
            why = (
                f"its alignments that fit put up to {clashes[k]:.0%} of the points where the other "
                f"scanner saw empty space (more than {limit:.0%})"
            )
        elif best[k] < c.min_fitness:
            why = f"fitness {best[k]:.2f} against every other scan, below min_fitness {c.min_fitness}"
        elif k in contradicted:
            why = f"its pairs (best fitness {best[k]:.2f}) disagree with the loops through the other scans"
        else:
            why = f"its pairs link it only to scans outside the group of {reg.scans[ref].name}"
        reg.failed[k] = why


def _poses(reg: Registration, group: set[int], ref: int, links: _Links) -> tuple[dict[int, np.ndarray], set]:
    """The group's poses along the spanning tree of its best edges, then, when edges close loops,
    from the pose graph; and the pairs used."""
    edges = {e: f for e, f in links.edges.items() if e[0] in group}
    tree = spanning_tree(ref, {e: links.scores[e] for e in edges})
    poses = along_tree(ref, reg.scans[ref].pose.copy(), tree, edges)
    used = set(tree)
    if len(edges) > len(tree):
        poses, used = optimise(reg.o3d, poses, ref, edges, used, reg.dist, [s.name for s in reg.scans])
    return poses, used
