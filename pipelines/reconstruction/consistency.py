"""Consistent edges of an unordered fragment set: the placement most pairwise registrations
agree on, and the edges that nothing confirms.

Without an odometry chain (a fragment folder) every edge is a back-end answer, and a wrong
one -- a registration that matched the wrong wall of a box-shaped room -- passes the weak-edge
rule as easily as a right one. Right edges agree with each other (they compose into one
placement of the fragments); wrong ones agree with nothing. So, as in RANSAC over spanning
trees (the consensus form of cycle-consistency pruning: Zach, Klopschitz & Pollefeys 2010;
Huber & Hebert 2003):

1. Hypotheses: spanning forests of the candidate edges, grown by Kruskal's rule in one
   order of trust (edges that close more agreeing triangles first, then larger overlap) and
   in `HYPOTHESES` seeded random orders that favour such edges. Each places the fragments
   along its tree.
2. An edge agrees with a hypothesis if its motion and the hypothesis' move the source
   fragment's centroid and a point 1 m from it within `CYCLE_TOLERANCE` metres of each other,
   times the square root of the tree path's length (answers before ICP are a few centimetres
   off on each edge, and along a tree the errors add up; wrong edges are off by decimetres to
   metres).
3. The hypothesis with the most agreeing edges (ties: the larger summed overlap) wins and is
   refitted on its agreeing edges until that set stops changing (as LO-RANSAC does). The
   path tolerance stops growing at 4 edges (`MAX_PATH_GROWTH`), so that a deep tree cannot
   let a wrong edge through.
4. Every edge that disagrees is rejected.
5. A rejected edge competes with the path of agreeing edges it contradicts. Where that path
   crosses a bridge of the agreeing edges (an edge no loop of agreeing edges confirms), the
   bridge has no more support than its rival: one bad loop cannot say which of its edges is
   wrong, so the bridge is rejected too and the fragments beyond it are not placed through it.
6. A guess (an answer the back-end itself calls ambiguous, or one that can slide along a
   plane: `guess` set by the weak-edge rule) takes no part in steps 1-5: on its own it
   cannot say which of two alignments is right. A fragment outside the placement joins
   where an answer the bridge rule left undecided and another open answer (undecided, or an
   ambiguous guess) agree on where it lies: together they close the loop that neither had
   (`loop_placed_fragments`). Guesses alone never place a fragment: on real scans
   GeoTransformer's ambiguous answers are wrong alike.
7. Once the kept edges have settled, a guess that agrees with their placement, nearer it
   than any rival alignment could lie (`GUESS_CONFIRMATION`), is right after all (the
   placement picked its alignment) and is kept, adding a loop (`confirmed_guesses`); one
   that disagrees stays out and contests nothing.

The line-process optimisation that follows then works on edges that agree with each other;
on RGB-D sequences the odometry chain plays this part and this module is not used.
"""
from __future__ import annotations

from itertools import combinations
from typing import Any, NamedTuple, Sequence

import numpy as np

from o3d_geotr.registration.lgr import LGRConfig

from .motions import deviation, deviations

# How far two motions of one edge may move the source's points (metres, at its centroid plus
# the rotation angle at 1 m) per sqrt(edge on the path): a back-end's answer before ICP may
# be a few centimetres off; a wrong edge is off by decimetres.
CYCLE_TOLERANCE = 0.25
HYPOTHESES = 200            # seeded random spanning forests, beside the ordered one
MAX_PATH_GROWTH = 2.0      # the path tolerance stops growing at 4 edges
REFITS = 5                  # refits of the winning hypothesis on its agreeing edges
SEED = 0
# How near the placement must lie to a guess to confirm it (metres, as the tolerance): nearer
# than to any rival alignment, and GeoTransformer's rivals lie more than its
# `ambiguity_distance` from the answer.
GUESS_CONFIRMATION = LGRConfig.ambiguity_distance / 2


class Rejection(NamedTuple):
    """Why the consensus rejects an edge, and whether nothing decided against it: the bridge
    rule rejects an edge that a rival contradicts where no loop confirms either, so a loop
    found later may still confirm it (`loop_placed_fragments`)."""
    reason: str
    undecided: bool = False


class _Forest:
    """A spanning forest of some edges: parent links, depths and node poses per component."""

    def __init__(self, n_nodes: int, motions: dict[tuple[int, int], np.ndarray],
                 tree: Sequence[tuple[int, int]]):
        neighbours: dict[int, list[tuple[int, np.ndarray]]] = {i: [] for i in range(n_nodes)}
        for s, t in tree:
            motion = motions[(s, t)]                  # s -> t
            neighbours[s].append((t, motion))
            neighbours[t].append((s, np.linalg.inv(motion)))
        self.poses = [np.identity(4) for _ in range(n_nodes)]       # node -> component root
        self.parent, self.depth, self.root = [-1] * n_nodes, [0] * n_nodes, [-1] * n_nodes
        for start in range(n_nodes):
            if self.root[start] >= 0:
                continue
            self.root[start], frontier = start, [start]
            while frontier:
                node = frontier.pop()
                for other, motion in neighbours[node]:    # motion: node -> other
                    if self.root[other] < 0:
                        self.root[other], self.parent[other] = start, node
                        self.depth[other] = self.depth[node] + 1
                        self.poses[other] = self.poses[node] @ np.linalg.inv(motion)
                        frontier.append(other)

    def path(self, s: int, t: int) -> list[tuple[int, int]]:
        """The tree edges (as (child, parent)) between s and t of one component."""
        up_s, up_t = [], []
        while self.depth[s] > self.depth[t]:
            up_s.append((s, self.parent[s]))
            s = self.parent[s]
        while self.depth[t] > self.depth[s]:
            up_t.append((t, self.parent[t]))
            t = self.parent[t]
        while s != t:
            up_s.append((s, self.parent[s]))
            up_t.append((t, self.parent[t]))
            s, t = self.parent[s], self.parent[t]
        return up_s + up_t


class _Components:
    """Union-find over nodes 0..n-1."""

    def __init__(self, n_nodes: int):
        self.root = list(range(n_nodes))

    def find(self, i: int) -> int:
        while self.root[i] != i:
            self.root[i] = self.root[self.root[i]]
            i = self.root[i]
        return i

    def join(self, s: int, t: int) -> bool:
        """Join the components of s and t; False if they were one already."""
        a, b = self.find(s), self.find(t)
        self.root[a] = b
        return a != b


def _kruskal(n_nodes: int, order: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """The spanning forest that takes each edge of `order` that joins two components."""
    components = _Components(n_nodes)
    return [(s, t) for s, t in order if components.join(s, t)]


def _triangle_support(motions: dict[tuple[int, int], np.ndarray], centres: Sequence[np.ndarray],
                      tolerance: float) -> dict[tuple[int, int], int]:
    """For each edge, how many triangles it closes with two other edges whose composition
    agrees with it (within the tolerance of a two-edge path): right edges close many, a
    wrong edge closes them only with other wrong edges that happen to agree."""
    linked: dict[int, set[int]] = {}
    for s, t in motions:
        linked.setdefault(s, set()).add(t)
        linked.setdefault(t, set()).add(s)
    support = dict.fromkeys(motions, 0)
    triangles = [(i, j, k) for i, j in motions for k in sorted(linked[i] & linked[j])
                 if k > j]                     # each triangle i < j < k once
    if not triangles:
        return support
    composed = np.array([motions[(j, k)] @ motions[(i, j)] for i, j, k in triangles])
    closing = np.array([motions[(i, k)] for i, _, k in triangles])
    at = np.array([centres[i] for i, _, _ in triangles], dtype=float)
    agree = deviations(composed, closing, at) <= tolerance * np.sqrt(2)
    for (i, j, k), agrees in zip(triangles, agree):
        if agrees:
            for pair in ((i, j), (j, k), (i, k)):
                support[pair] += 1
    return support


class _Hypotheses:
    """Scores placements of one candidate edge set."""

    def __init__(self, n_nodes: int, motions: dict[tuple[int, int], np.ndarray],
                 overlaps: dict[tuple[int, int], float], centres: Sequence[np.ndarray],
                 tolerance: float):
        self.n, self.motions, self.overlaps = n_nodes, motions, overlaps
        self.pairs = sorted(motions)
        self.stacked = np.array([motions[p] for p in self.pairs])
        self.sources = np.array([centres[s] for s, _ in self.pairs], dtype=float)
        self.ends = tuple(np.array([p[k] for p in self.pairs]) for k in (0, 1))
        self.tolerance = tolerance
        self.support = _triangle_support(motions, centres, tolerance)

    def deviations(self, poses: Sequence[np.ndarray]) -> dict[tuple[int, int], float]:
        """Per edge: its deviation from the motion that node poses `poses` imply."""
        stacked = np.array(poses)
        implied = np.linalg.inv(stacked)[self.ends[1]] @ stacked[self.ends[0]]
        return dict(zip(self.pairs, deviations(self.stacked, implied, self.sources).tolist()))

    def evaluate(self, order: Sequence[tuple[int, int]]) -> tuple[tuple[int, float], _Forest,
                                                                  set[tuple[int, int]]]:
        forest = _Forest(self.n, self.motions, _kruskal(self.n, order))
        errors = self.deviations(forest.poses)
        agreeing = {pair for pair in self.pairs if errors[pair] <= self.limit(forest, pair)}
        return (len(agreeing), sum(self.overlaps[p] for p in agreeing)), forest, agreeing

    def limit(self, forest: _Forest, pair: tuple[int, int]) -> float:
        """The tolerance on an edge: grows with the square root of its tree path, up to
        `MAX_PATH_GROWTH` times the tolerance (a deep tree must not let wrong edges by)."""
        return self.tolerance * min(np.sqrt(max(len(forest.path(*pair)), 1)), MAX_PATH_GROWTH)

    def trusted(self, first: set[tuple[int, int]] = frozenset()) -> list[tuple[int, int]]:
        """The edges of `first`, then the others, each by agreeing triangles and overlap."""
        return sorted(self.pairs, key=lambda p: (p not in first, -self.support[p],
                                                 -self.overlaps[p], p))

    def best(self) -> tuple[_Forest, set[tuple[int, int]]]:
        """The winning hypothesis, refitted: its forest and the edges that agree with it."""
        pairs = self.pairs
        rng = np.random.default_rng(SEED)
        weights = np.array([1.0 + self.support[p] for p in pairs])
        # random orders that favour supported edges (weighted sampling without replacement:
        # sort by u ** (1 / w), Efraimidis & Spirakis 2006)
        orders = [self.trusted()] + [[pairs[k] for k in np.argsort(-rng.random(len(pairs)) ** (1 / weights))]
                                     for _ in range(HYPOTHESES if len(pairs) >= self.n else 0)]
        score, forest, agreeing = max((self.evaluate(order) for order in orders),
                                      key=lambda result: result[0])
        for _ in range(REFITS):
            refit = self.evaluate(self.trusted(agreeing))
            if refit[0] <= score:
                break
            score, forest, agreeing = refit
        return forest, agreeing


def bridges(n_nodes: int, pairs: set[tuple[int, int]],
            candidates: Sequence[tuple[int, int]]) -> set[tuple[int, int]]:
    """The `candidates` (edges of `pairs`) without which their two ends are disconnected."""
    found = set()
    for edge in candidates:
        components = _Components(n_nodes)
        for s, t in pairs:
            if (s, t) != edge:
                components.join(s, t)
        if components.find(edge[0]) != components.find(edge[1]):
            found.add(edge)
    return found


def _kept_hypotheses(edges: Sequence[dict[str, Any]], kept: dict[tuple[int, int], int],
                     centres: Sequence[np.ndarray], tolerance: float) -> _Hypotheses:
    """The consensus scorer of the `kept` edges (pair -> index into `edges`)."""
    motions = {pair: np.asarray(edges[n]["transformation"], dtype=float) for pair, n in kept.items()}
    overlaps = {pair: float(edges[n].get("overlap") or 0.0) for pair, n in kept.items()}
    return _Hypotheses(len(centres), motions, overlaps, centres, tolerance)


def contradicted_edges(edges: Sequence[dict[str, Any]], centres: Sequence[np.ndarray],
                       tolerance: float = CYCLE_TOLERANCE) -> dict[int, Rejection]:
    """Indices into `edges` (the kept ones count; source -> target transformations between
    fragments whose centroids, in their own frames, are `centres`) that the consensus
    placement rejects, each with its reason."""
    kept = {(e["source"], e["target"]): n for n, e in enumerate(edges) if e["kept"]}
    if not kept:
        return {}
    hypotheses = _kept_hypotheses(edges, kept, centres, tolerance)
    motions = hypotheses.motions
    forest, agreeing = hypotheses.best()
    errors = hypotheses.deviations(forest.poses)
    rejected: dict[int, Rejection] = {}
    for pair in sorted(set(kept) - agreeing):
        rejected[kept[pair]] = Rejection(f"contradicted: off the placement that {len(agreeing)} "
                                         f"other edges agree on by {errors[pair]:.2f} m "
                                         f"(tolerance {hypotheses.limit(forest, pair):.2f} m)")
    tree = _Forest(len(centres), motions, _kruskal(len(centres), hypotheses.trusted(agreeing)))
    tree_pairs = {(min(c, p), max(c, p)) for c in range(len(centres))
                  for p in [tree.parent[c]] if p >= 0}
    unconfirmed = bridges(len(centres), agreeing, sorted(tree_pairs & agreeing))
    for rival in sorted(set(kept) - agreeing):
        for child, parent in tree.path(*rival):
            bridge = (min(child, parent), max(child, parent))
            if bridge in unconfirmed and kept[bridge] not in rejected:
                rejected[kept[bridge]] = Rejection(
                    f"ambiguous: edge {rival[0]}-{rival[1]} contradicts it and no loop of "
                    "agreeing edges confirms it, so nothing decides which of the two is wrong",
                    undecided=True)
    return rejected


def confirmed_guesses(edges: Sequence[dict[str, Any]], centres: Sequence[np.ndarray],
                      tolerance: float = CYCLE_TOLERANCE) -> dict[int, str]:
    """Indices into `edges` of the guesses (`guess` set, not kept) that agree with the
    consensus placement of the kept edges (as `contradicted_edges` places them) between two
    fragments the kept edges connect, each with its reason."""
    kept = {(e["source"], e["target"]): n for n, e in enumerate(edges) if e["kept"]}
    guesses = [n for n, e in enumerate(edges) if e.get("guess") and not e["kept"]]
    if not kept or not guesses:
        return {}
    hypotheses = _kept_hypotheses(edges, kept, centres, tolerance)
    forest, agreeing = hypotheses.best()
    confirmed = {}
    for n in guesses:
        s, t = edges[n]["source"], edges[n]["target"]
        if forest.root[s] != forest.root[t]:
            continue
        implied = np.linalg.inv(forest.poses[t]) @ forest.poses[s]
        error = deviation(np.asarray(edges[n]["transformation"], dtype=float), implied, centres[s])
        if error <= min(hypotheses.limit(forest, (s, t)), GUESS_CONFIRMATION):
            confirmed[n] = (f"a guess, but it agrees with the placement that {len(agreeing)} "
                            f"kept edges agree on (off by {error:.2f} m): confirmed")
    return confirmed


class LoopPlacement(NamedTuple):
    """What `loop_placed_fragments` decides: open answers it keeps, and kept edges it opens
    (both by index into the edges, with the reason)."""
    kept: dict[int, str]
    opened: dict[int, str]


def loop_placed_fragments(edges: Sequence[dict[str, Any]], centres: Sequence[np.ndarray],
                          tolerance: float = CYCLE_TOLERANCE) -> LoopPlacement:
    """Open answers that place a fragment outside the consensus placement of the kept edges
    (its largest component). Open: not kept, and either left `undecided` by the bridge rule
    (the back-end had no doubt, but no loop confirmed it) or an ambiguous guess (`guess`
    "ambiguous").

    A fragment joins where an undecided answer and another open answer, to two placed
    fragments, agree on where it lies: they close a loop through the placement, which the
    undecided answer lacked, and no other such pair puts it elsewhere. Guesses alone do not
    place a fragment: GeoTransformer's ambiguous answers on real scans are wrong alike (the
    same shift along a row of cupboards, the same half-turn), so two of them agree as often
    as they are wrong. Sliding guesses never vote: two answers that slide along one plane
    agree wherever they slide to. A joining fragment's kept edges to fragments still outside
    are opened (undecided): they held it in a component the consensus could not attach, and
    would otherwise drag that component in on edges no loop confirms. Fragment by fragment,
    lowest index first, until none joins."""
    kept = {(e["source"], e["target"]): n for n, e in enumerate(edges) if e["kept"]}
    if not kept:
        return LoopPlacement({}, {})
    forest, _ = _kept_hypotheses(edges, kept, centres, tolerance).best()
    main = max(set(forest.root), key=lambda root: (forest.root.count(root), -root))
    placed = {i: forest.poses[i] for i, root in enumerate(forest.root) if root == main}
    undecided = {n for n, e in enumerate(edges) if not e["kept"] and e.get("undecided")}
    answers = undecided | {n for n, e in enumerate(edges)
                           if not e["kept"] and e.get("guess") == "ambiguous"}
    decided = LoopPlacement({}, {})
    grew = True
    while grew:
        grew = False
        for node in sorted(set(range(len(centres))) - set(placed)):
            votes = _placement_votes(edges, sorted(answers), node, placed)
            loops = _Components(len(votes))
            for a, b in combinations(range(len(votes)), 2):
                if deviation(votes[a][2], votes[b][2], centres[node]) <= tolerance * np.sqrt(2):
                    loops.join(a, b)
            groups: dict[int, list[int]] = {}
            for k in range(len(votes)):
                groups.setdefault(loops.find(k), []).append(k)
            standing = [group for group in groups.values()
                        if len(group) >= 2 and any(votes[k][0] in undecided for k in group)]
            if len(standing) != 1:
                continue
            group = standing[0]
            best = max(group, key=lambda k: (votes[k][0] in undecided,
                                             edges[votes[k][0]].get("overlap") or 0.0, -k))
            placed[node] = votes[best][2]
            through = ", ".join(str(votes[k][1]) for k in group)
            for k in group:
                answers.discard(votes[k][0])
                decided.opened.pop(votes[k][0], None)
                decided.kept[votes[k][0]] = (f"open, but {len(group)} answers through fragments "
                                             f"{through} place fragment {node} alike: a loop "
                                             "confirms it")
            for pair, n in kept.items():
                if node in pair and (pair[0] + pair[1] - node) not in placed:
                    decided.opened[n] = (f"opened: fragment {node} joined the placement by a "
                                         "loop, and no loop confirms this edge to a fragment "
                                         "outside it")
                    undecided.add(n)
                    answers.add(n)
            grew = True
    return decided


def _placement_votes(edges: Sequence[dict[str, Any]], answers: Sequence[int], node: int,
                     placed: dict[int, np.ndarray]) -> list[tuple[int, int, np.ndarray]]:
    """Per answer of `answers` between `node` and a `placed` fragment: the answer's index,
    that fragment, and the pose (fragment -> world) it gives `node`."""
    votes = []
    for n in answers:
        s, t = edges[n]["source"], edges[n]["target"]
        other = s + t - node
        if node not in (s, t) or other not in placed:
            continue
        motion = np.asarray(edges[n]["transformation"], dtype=float)      # s -> t
        votes.append((n, other, placed[other] @ (motion if s == node else np.linalg.inv(motion))))
    return votes


def unconfirmed_fragments(n_nodes: int, edges: Sequence[dict[str, Any]]) -> dict[int, list[tuple[int, int]]]:
    """The fragments whose every kept edge is a bridge of the kept edges other than guesses
    (no loop of such edges runs through them), each with those edges: their placement rests
    on single registrations that nothing but a guess cross-checks, so a wrong one there
    cannot be told. A guess kept because it agrees with the placement does not confirm it: on
    real scans GeoTransformer's ambiguous answers agree with a wrong placement as readily
    (`loop_placed_fragments`)."""
    kept = {(e["source"], e["target"]) for e in edges if e["kept"] and not e.get("guess")}
    loose = bridges(n_nodes, kept, sorted(kept))
    found = {}
    for node in range(n_nodes):
        own = sorted(pair for pair in kept if node in pair)
        if own and all(pair in loose for pair in own):
            found[node] = own
    return found


def edges_off_placement(edges: Sequence[tuple[int, int, np.ndarray]],
                        poses: Sequence[np.ndarray], centres: Sequence[np.ndarray],
                        tolerance: float = CYCLE_TOLERANCE) -> list[tuple[int, float]]:
    """Edges (node s, node t, s -> t motion) that the placement `poses` (node -> world)
    contradicts by more than `tolerance`, as (index, deviation), worst first: for an
    optimised graph whose refined edges ICP may have slid along a plain wall or floor. An
    edge is listed only while the other remaining edges still hold both its nodes in loops
    (no edge at either node becomes a bridge): an edge that a node would otherwise hang on
    alone stays, and the line process weighs it."""
    off = sorted(((deviation(motion, np.linalg.inv(poses[t]) @ poses[s], centres[s]), k)
                  for k, (s, t, motion) in enumerate(edges)), reverse=True)
    remaining = {k: (s, t) for k, (s, t, _) in enumerate(edges)}
    found = []
    for error, k in off:
        if error <= tolerance:
            break
        s, t = remaining[k]
        rest = {pair for j, pair in remaining.items() if j != k}
        components = _Components(len(poses))
        for a, b in rest:
            components.join(a, b)
        at_ends = sorted(pair for pair in rest if s in pair or t in pair)
        if components.find(s) == components.find(t) and not bridges(len(poses), rest, at_ends):
            del remaining[k]
            found.append((k, round(error, 4)))
    return found
