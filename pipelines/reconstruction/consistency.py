"""Cycle consistency of pairwise registrations: edges that their triangles contradict.

Three fragments i < j < k with kept edges i->j, j->k and i->k close a loop: composed, the
first two must give the third. A wrong edge (a registration that matched the wrong part of a
repetitive scene) breaks every loop it is part of, while a correct edge closes most of its
loops. Greedily, the edge whose loops contradict it most (more contradicting than closing
loops) is rejected, and the loops are counted again without it, until no edge is
contradicted more than it is supported. An edge in no loop keeps its verdict (nothing
contradicts it), and so do edges that only their shared loops contradict (one bad triangle
cannot say which of its three edges is wrong; the line-process optimisation decides). This
is the triangle form of cycle-consistency edge pruning (Zach, Klopschitz & Pollefeys 2010);
it matters where no odometry chain holds the graph together (fragment folders), which the
line-process optimisation needs to tell loop closures apart.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .odometry import transform_deviation

# How far the composed loop may move points 1 m from the origin (metres): a back-end's answer
# before ICP may be a few centimetres off on each edge; a wrong edge is off by decimetres.
CYCLE_TOLERANCE = 0.25


def _loop_errors(edges: dict[tuple[int, int], np.ndarray]
                 ) -> dict[tuple[int, int], list[float]]:
    """For every edge, the cycle errors of the triangles it closes with two other edges."""
    nodes = sorted({n for pair in edges for n in pair})
    errors: dict[tuple[int, int], list[float]] = {pair: [] for pair in edges}
    for a, i in enumerate(nodes):
        for b, j in enumerate(nodes[a + 1:], a + 1):
            if (i, j) not in edges:
                continue
            for k in nodes[b + 1:]:
                if (j, k) in edges and (i, k) in edges:
                    composed = edges[(j, k)] @ edges[(i, j)]
                    error = transform_deviation(composed, edges[(i, k)])
                    for pair in ((i, j), (j, k), (i, k)):
                        errors[pair].append(error)
    return errors


def contradicted_edges(edges: Sequence[dict[str, Any]], tolerance: float = CYCLE_TOLERANCE
                       ) -> dict[int, str]:
    """Indices into `edges` (kept ones; source -> target transformations) that their loops
    contradict, each with the reason; rejected in the order found."""
    kept = {(e["source"], e["target"]): np.asarray(e["transformation"])
            for e in edges if e["kept"]}
    index = {(e["source"], e["target"]): n for n, e in enumerate(edges) if e["kept"]}
    rejected: dict[int, str] = {}
    while True:
        errors = _loop_errors(kept)
        margins = {pair: sum(x > tolerance for x in loop) - sum(x <= tolerance for x in loop)
                   for pair, loop in errors.items()}
        ranked = sorted(margins, key=lambda pair: (margins[pair], max(errors[pair], default=0.0)),
                        reverse=True)
        if not ranked or margins[ranked[0]] <= 0:
            return rejected
        worst = ranked[0]
        if len(ranked) > 1 and (margins[ranked[1]], max(errors[ranked[1]], default=0.0)) == (
                margins[worst], max(errors[worst])):
            return rejected           # tied: the same loops contradict both
        loop = errors[worst]
        bad = sum(x > tolerance for x in loop)
        rejected[index[worst]] = (f"contradicted by {bad} of the {len(loop)} loops it closes "
                                  f"(cycle error up to {max(loop):.2f} m at 1 m, tolerance "
                                  f"{tolerance} m)")
        del kept[worst]
