"""From the kept pairs to poses: loop checks over three scans, connected groups, the maximum spanning
tree whose edges give the starting poses, and open3d's pose-graph optimisation of the rest."""

from __future__ import annotations

import itertools
import logging
from typing import Any

import numpy as np

from dtpipe.stages.registration.geometry import information, rotation_deg
from dtpipe.stages.registration.icp import Fit

log = logging.getLogger(__name__)

LOOP_DEG = 1.0  # a loop of three pairs agrees when it closes within this and 2 voxels

Edges = dict[tuple[int, int], Fit]  # (i, j) -> scan j's fit onto scan i, i < j


def inconsistent(
    edges: Edges, scores: dict[tuple[int, int], float], shift: float
) -> list[tuple[int, int, int]]:
    """Pairs to drop because the loops of three scans they close disagree (by more than LOOP_DEG or
    `shift` metres): (i, j, a third scan).

    One at a time, the pair with the most disagreeing loops beyond agreeing ones (ties: the lower
    score) goes, until no pair has more disagreeing loops than agreeing ones.
    """
    edges = dict(edges)
    T = {e: f.T for e, f in edges.items()}
    T.update({(j, i): np.linalg.inv(f.T) for (i, j), f in edges.items()})
    dropped = []
    while True:
        votes = {e: [0, 0, -1] for e in edges}  # agree, disagree, a disagreeing third scan
        nodes = sorted({k for e in edges for k in e})
        for a, b, c in itertools.combinations(nodes, 3):
            if (a, b) not in edges or (b, c) not in edges or (a, c) not in edges:
                continue
            D = np.linalg.inv(T[(a, c)]) @ T[(a, b)] @ T[(b, c)]
            ok = rotation_deg(D) <= LOOP_DEG and np.linalg.norm(D[:3, 3]) <= shift
            for e, third in (((a, b), c), ((b, c), a), ((a, c), b)):
                votes[e][0 if ok else 1] += 1
                if not ok:
                    votes[e][2] = third
        worst = max(edges, key=lambda e: (votes[e][1] - votes[e][0], -scores[e]), default=None)
        if worst is None or votes[worst][1] <= votes[worst][0]:
            return dropped
        dropped.append((*worst, votes[worst][2]))
        del edges[worst]


def components(n: int, edges: list[tuple[int, int]]) -> list[set[int]]:
    """Connected groups of 0..n-1, ordered by their first member."""
    parent = list(range(n))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for i, j in edges:
        parent[root(i)] = root(j)
    groups: dict[int, set[int]] = {}
    for k in range(n):
        groups.setdefault(root(k), set()).add(k)
    return sorted(groups.values(), key=min)


def spanning_tree(ref: int, weights: dict[tuple[int, int], float]) -> list[tuple[int, int]]:
    """Maximum spanning tree from `ref` (Prim): edges (i, j), i < j, in the order they join."""
    inside, tree = {ref}, []
    while True:
        cands = [(w, e) for e, w in weights.items() if (e[0] in inside) != (e[1] in inside)]
        if not cands:
            return tree
        _, e = max(cands, key=lambda c: (c[0], -c[1][0], -c[1][1]))
        tree.append(e)
        inside |= set(e)


def along_tree(
    ref: int, pose: np.ndarray, tree: list[tuple[int, int]], edges: Edges
) -> dict[int, np.ndarray]:
    """Poses (4, 4) by scan: `ref` at `pose`, each other scan chained to it along the `tree` edges."""
    poses = {ref: pose}
    for i, j in tree:  # in the order they join the tree
        if i in poses:
            poses[j] = poses[i] @ edges[(i, j)].T
        else:
            poses[i] = poses[j] @ np.linalg.inv(edges[(i, j)].T)
    return poses


def optimise(
    o3d: Any,
    poses: dict[int, np.ndarray],
    ref: int,
    edges: Edges,
    tree: set,
    dist: float,
    names: list[str],
) -> tuple[dict[int, np.ndarray], set]:
    """Optimise `poses` over every kept pair: tree edges certain, the others loop closures that
    the line process may prune (matching within `dist`). Returns the poses and the pairs left in
    the graph; `names` name the scans in the log."""
    reg = o3d.pipelines.registration
    order = sorted(poses, key=lambda k: (k != ref, k))  # the reference is node 0
    node = {k: i for i, k in enumerate(order)}
    world = poses[ref]
    graph = reg.PoseGraph()
    for k in order:
        graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(world) @ poses[k]))
    for (i, j), f in edges.items():  # source j, target i
        graph.edges.append(
            reg.PoseGraphEdge(node[j], node[i], f.T, information(f.matched), uncertain=(i, j) not in tree)
        )
    reg.global_optimization(
        graph,
        reg.GlobalOptimizationLevenbergMarquardt(),
        reg.GlobalOptimizationConvergenceCriteria(),
        reg.GlobalOptimizationOption(
            max_correspondence_distance=dist, edge_prune_threshold=0.25, reference_node=0
        ),
    )
    kept = {(order[e.target_node_id], order[e.source_node_id]) for e in graph.edges}
    pruned = sorted(set(edges) - kept)
    if pruned:
        log.info("pose graph pruned %s", ", ".join(f"{names[i]} <- {names[j]}" for i, j in pruned))
    return {k: world @ np.asarray(graph.nodes[node[k]].pose) for k in order}, kept
