"""Stage "registration": fragment registration into a global pose graph.

Edges: consecutive fragments of an RGB-D sequence get an *odometry edge* (RGB-D odometry
across the fragment boundary, refined by ICP); every other pair is a *loop-closure
candidate* registered by the chosen back-end. Fragment folders (no frames) register every
pair with the back-end and treat accepted consecutive pairs as odometry edges.

Weak-edge rule (Open3D's, with the threshold exposed): a back-end result is rejected if its
transformation is the identity (the back-end found nothing) or if its overlap ratio -- the
share of the smaller cloud, voxelised at `voxel_size`, with a correspondence within 1.4
voxels -- is below `min_overlap_ratio`. A back-end that reports its own doubt is also
rejected where that doubt exceeds `max_ambiguity`: GeoTransformer's verification knows when a
distinct alignment puts nearly as much of the source onto the target (a corridor alike at both
ends), and such an answer passes the overlap rule as easily as a right one while nothing but
luck chose it. It is not evidence against other edges either: where it contradicts an edge
that nothing else confirms, the guess is the likelier of the two to be wrong. In a fragment
folder such a guess is kept after all where it agrees with the placement the kept edges agree
on (`consistency.confirmed_guesses`): the placement has told which of the two it was, or where
another back-end, asked too (`second_opinion`), gives the same answer
(`second_opinion_verdict`). So is
an answer whose aligned overlap pins some motion direction less than `min_weakest_direction`
(`pair_verdict`'s weakest direction): fragments that meet only on a floor or a wall match
anywhere along it, and the back-end's answer there is a guess along that direction.
Kept loop closures are `uncertain` edges, which global optimisation may still prune. Every
edge carries point-to-plane information (`information.py`).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import open3d as o3d

from o3d_geotr.baselines import downsample_with_normals

from .backends import GEOTRANSFORMER_CONFIDENCE, backend_settings, register_global_with_confidence
from .config import ReconstructionConfig
from .consistency import (CYCLE_TOLERANCE, LoopPlacement, confirmed_guesses,
                          contradicted_edges, loop_placed_fragments)
from .icp import ICP_RULES, multiscale_icp
from .information import point_to_plane_terms, with_prior
from .motions import deviation
from .numerics import quantize_information, quantize_transform
from .pair_cache import PairCache

reg = o3d.pipelines.registration
ODOMETRY_ICP_ITERATIONS = 50
# How far a second opinion may lie from the answer it confirms (metres at the source's
# centroid, plus the angle at 1 m): two answers before ICP, each a few centimetres off, as two
# edges agree in the consensus (`consistency.CYCLE_TOLERANCE` over a two-edge path). Right
# answers of GeoTransformer and KISS-Matcher lie up to half a metre apart so measured, more
# than half the distance to a rival (`consistency.GUESS_CONFIRMATION`), so an agreeing second
# opinion can still favour a rival: the option is off by default (BENCHMARKS.md).
SECOND_OPINION_TOLERANCE = CYCLE_TOLERANCE * np.sqrt(2)


def verification_clouds(clouds: Sequence[o3d.geometry.PointCloud],
                        voxel: float) -> list[o3d.geometry.PointCloud]:
    """The clouds the weak-edge rule measures overlap on: voxelised at `voxel`, with normals."""
    return [downsample_with_normals(cloud, voxel) for cloud in clouds]


def pair_verdict(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                 transformation: np.ndarray, voxel: float) -> tuple[np.ndarray, float, dict]:
    """What the geometry says of verification clouds `source` -> `target` aligned by
    `transformation`, from their correspondences within 1.4 voxels: the edge information,
    the overlap ratio (matched share of the smaller cloud), and their RMS residual (metres)
    and how well the weakest motion direction is pinned (the smallest eigenvalue of the
    point-to-plane information per correspondence: near 0 for two parallel planes that may
    slide)."""
    jacobian, distances = point_to_plane_terms(source, target, transformation, 1.4 * voxel)
    hessian, matched = jacobian.T @ jacobian, len(jacobian)
    smaller = min(len(source.points), len(target.points))
    weakest = float(np.linalg.eigvalsh(hessian)[0]) / max(matched, 1)
    rmse = float(np.sqrt(np.mean(distances ** 2))) if matched else 0.0
    return (quantize_information(with_prior(hessian)), matched / max(smaller, 1),
            {"inlier_rmse": round(rmse, 6), "weakest_direction": round(max(weakest, 0.0), 6)})


def register_odometry_pair(paths: Sequence[Path], clouds: Sequence[o3d.geometry.PointCloud],
                           s: int, t: int, init: np.ndarray, config: ReconstructionConfig,
                           cache: PairCache) -> dict[str, Any]:
    """ICP-verified odometry edge between consecutive fragments s and t = s + 1."""
    settings = {"voxel_size": config.registration.voxel_size,
                "icp_method": config.refinement.icp_method,
                **ICP_RULES}
    key = cache.key("odometry-icp", paths[s], paths[t], settings, init)
    record = cache.get(key)
    if record is None:
        transformation, information, kept_initial = multiscale_icp(
            clouds[s], clouds[t], [config.registration.voxel_size], [ODOMETRY_ICP_ITERATIONS], init,
            config.refinement.icp_method)
        record = cache.put(key, transformation, information, icp_kept_initial=kept_initial)
    return {**record, "source": s, "target": t, "kind": "odometry", "kept": True,
            "reason": "odometry"}


class WeakEdgeVerdict(NamedTuple):
    """The weak-edge rule's verdict on one answer: kept as an edge or not, why, and whether
    the answer is a guess, and which kind: "ambiguous" (the back-end saw a rival alignment)
    or "sliding" (the overlap cannot pin one motion direction); right or wrong, the rule
    cannot say, and the consensus may still confirm it (`consistency.confirmed_guesses`,
    `consistency.loop_placed_fragments`); "" for no guess."""
    kept: bool
    reason: str
    guess: str = ""


def weak_edge_verdict(record: dict[str, Any], config: ReconstructionConfig) -> WeakEdgeVerdict:
    """Whether a back-end answer (its transformation, `overlap`, `weakest_direction` and
    `ambiguity` where it reports one) is kept as an edge, and why (the module's weak-edge
    rule)."""
    rules = config.registration
    doubt = record.get("ambiguity")
    if np.allclose(record["transformation"], np.identity(4)):
        return WeakEdgeVerdict(False, "back-end returned the identity (no registration found)")
    if record["overlap"] < rules.min_overlap_ratio:
        return WeakEdgeVerdict(False, f"overlap {record['overlap']:.3f} < min_overlap_ratio "
                                      f"{rules.min_overlap_ratio}")
    if doubt is not None and doubt > rules.max_ambiguity:
        return WeakEdgeVerdict(False, f"ambiguous: another alignment puts {doubt:.2f} as much of "
                                      f"the source onto the target (ambiguity > max_ambiguity "
                                      f"{rules.max_ambiguity})", guess="ambiguous")
    if record["weakest_direction"] < rules.min_weakest_direction:
        return WeakEdgeVerdict(False, f"sliding: the overlap pins one motion direction at "
                                      f"{record['weakest_direction']:.6f} (< min_weakest_direction "
                                      f"{rules.min_weakest_direction}), as a plane alone does",
                               guess="sliding")
    return WeakEdgeVerdict(True, f"overlap {record['overlap']:.3f}")


def backend_answer(paths: Sequence[Path], clouds: Sequence[o3d.geometry.PointCloud], s: int,
                   t: int, backend: str, config: ReconstructionConfig,
                   cache: PairCache) -> dict[str, Any]:
    """`backend`'s answer for fragments s -> t (transformation, fitness, seconds and its own
    confidence), from the pair cache where it was asked before."""
    key = cache.key(f"global-{backend}", paths[s], paths[t], backend_settings(backend, config))
    record = cache.get(key)
    if record is None:
        start = time.perf_counter()
        result, confidence = register_global_with_confidence(backend, clouds[s], clouds[t], config)
        record = cache.put(key, quantize_transform(result.transformation),
                           fitness=float(result.fitness),
                           seconds=round(time.perf_counter() - start, 3), **confidence)
    return record


def register_loop_closure_pair(paths: Sequence[Path],
                               clouds: Sequence[o3d.geometry.PointCloud],
                               verification: Sequence[o3d.geometry.PointCloud], s: int, t: int,
                               config: ReconstructionConfig, cache: PairCache) -> dict[str, Any]:
    """Back-end registration of fragments s and t, judged by the weak-edge rule on the
    `verification` clouds (`verification_clouds` at `voxel_size`). Only the back-end's
    answer is cached: the information and overlap follow from it."""
    record = backend_answer(paths, clouds, s, t, config.registration.global_registration,
                            config, cache)
    information, overlap, verdict = pair_verdict(verification[s], verification[t],
                                                 record["transformation"],
                                                 config.registration.voxel_size)
    confidence = {name: record[name] for name in GEOTRANSFORMER_CONFIDENCE if name in record}
    record = {"transformation": record["transformation"], "fitness": record["fitness"],
              "information": information, "overlap": overlap, "seconds": record.get("seconds"),
              **verdict, **confidence}
    rule = weak_edge_verdict(record, config)
    kind = "loop_closure" if t > s + 1 else "consecutive"
    return {**record, "source": s, "target": t, "kind": kind, **rule._asdict()}


def second_opinion_verdict(edge: dict[str, Any], answer: np.ndarray, backend: str,
                           centre: np.ndarray) -> dict[str, Any]:
    """`edge`, an ambiguous guess, once `backend` (another method) has answered the same pair
    with `answer`: an edge after all where the two agree within `SECOND_OPINION_TOLERANCE` at
    the source's centroid `centre`, else still a guess; either way with the second opinion
    (`second_opinion`: the back-end and how far apart the answers are). Methods that match on
    different features are rarely wrong alike, where one method's rival alignments often are."""
    off = deviation(np.asarray(edge["transformation"], dtype=float), answer, centre)
    opinion = {"backend": backend, "deviation": round(off, 4)}
    if off <= SECOND_OPINION_TOLERANCE:
        return {**edge, "kept": True, "guess": "", "second_opinion": opinion,
                "reason": f"{edge['reason']}; but {backend}'s own answer agrees (off by "
                          f"{off:.2f} m): a second opinion confirms it"}
    return {**edge, "second_opinion": opinion,
            "reason": f"{edge['reason']}; {backend}'s own answer differs by {off:.2f} m"}


def not_placed_reasons(n_nodes: int, nodes: Sequence[int], edges: Sequence[dict[str, Any]]
                       ) -> dict[int, str]:
    """Why each fragment outside `nodes` (the largest connected set) is not placed: no pair
    of it passed the weak-edge rule, or those that did were contradicted (`consistency.py`;
    with its best pair's verdict), or its kept edges link it only to other fragments outside
    the set."""
    reasons = {}
    for i in sorted(set(range(n_nodes)) - set(nodes)):
        own = [e for e in edges if i in (e["source"], e["target"])]
        linked = sorted({e["source"] + e["target"] - i for e in own if e["kept"]})
        if linked:
            reasons[i] = (f"its kept edges link it only to fragment(s) {linked}, outside the "
                          f"largest connected set of {len(nodes)} fragments")
            continue
        contradicted = [e for e in own if e.get("contradicted")]
        scored = contradicted or [e for e in own if e.get("overlap") is not None]
        best = max(scored, key=lambda e: e["overlap"]) if scored else None
        reasons[i] = ("its registrations that passed the weak-edge rule contradict the others"
                      if contradicted else "no pair of it passed the weak-edge rule") + (
            f" (best: with fragment {best['source'] + best['target'] - i}, {best['reason']})"
            if best else "")
    return reasons


def largest_component(n_nodes: int, edges: Sequence[dict[str, Any]]) -> list[int]:
    """Nodes of the largest connected component of the kept edges (lowest index on ties)."""
    neighbours: dict[int, set[int]] = {i: set() for i in range(n_nodes)}
    for edge in edges:
        if edge["kept"]:
            neighbours[edge["source"]].add(edge["target"])
            neighbours[edge["target"]].add(edge["source"])
    best: list[int] = []
    seen: set[int] = set()
    for start in range(n_nodes):
        if start in seen:
            continue
        component, frontier = {start}, [start]
        while frontier:
            for other in neighbours[frontier.pop()] - component:
                component.add(other)
                frontier.append(other)
        seen |= component
        if len(component) > len(best):
            best = sorted(component)
    return best


def chain_poses(nodes: Sequence[int], edges: Sequence[dict[str, Any]]) -> list[np.ndarray]:
    """Initial fragment-to-world poses of connected `nodes` (nodes[0] at the origin).

    A spanning tree grown one edge at a time, always taking the most trusted kept edge that
    reaches a new node: odometry and consecutive edges first, then loop closures by
    decreasing overlap. So an RGB-D sequence starts from its odometry chain and a wrong loop
    closure cannot set an initial pose (global optimisation can then prune it).
    """
    def trust(edge: dict[str, Any]) -> tuple:
        return (edge["target"] != edge["source"] + 1, -(edge.get("overlap") or 0.0),
                edge["source"], edge["target"])
    kept = sorted((e for e in edges if e["kept"]), key=trust)
    poses: dict[int, np.ndarray] = {nodes[0]: np.identity(4)}
    while len(poses) < len(nodes):
        edge = next(e for e in kept if (e["source"] in poses) != (e["target"] in poses))
        s, t, transformation = edge["source"], edge["target"], edge["transformation"]
        if s in poses:
            poses[t] = poses[s] @ np.linalg.inv(transformation)
        else:
            poses[s] = poses[t] @ transformation
    return [poses[i] for i in nodes]


def build_pose_graph(nodes: Sequence[int], edges: Sequence[dict[str, Any]],
                     poses: Sequence[np.ndarray]) -> reg.PoseGraph:
    """Pose graph of `nodes` (graph node k = fragment nodes[k]) with their kept edges; every
    back-end edge is uncertain (the line process may prune it), odometry edges are certain.
    Consecutive files of a fragment folder are registered like any other pair: their order
    says nothing of how they overlap."""
    index = {fragment: k for k, fragment in enumerate(nodes)}
    pose_graph = reg.PoseGraph()
    for pose in poses:
        pose_graph.nodes.append(reg.PoseGraphNode(np.asarray(pose)))
    for edge in edges:
        if edge["kept"] and edge["source"] in index and edge["target"] in index:
            pose_graph.edges.append(reg.PoseGraphEdge(
                index[edge["source"]], index[edge["target"]], edge["transformation"],
                edge["information"], uncertain=edge["kind"] != "odometry"))
    return pose_graph


def candidate_pairs(n_fragments: int) -> list[tuple[int, int]]:
    """All fragment pairs (s, t), s < t, as Open3D's reconstruction system."""
    return [(s, t) for s in range(n_fragments) for t in range(s + 1, n_fragments)]


def register_fragments(paths: Sequence[Path], clouds: Sequence[o3d.geometry.PointCloud],
                       config: ReconstructionConfig, cache: PairCache,
                       odometry_init: Callable[[int], np.ndarray] | None = None,
                       on_pair: Callable[[], None] = lambda: None) -> tuple[
                           reg.PoseGraph, list[dict[str, Any]], list[int]]:
    """Register all pairs; return the global pose graph, every edge with its verdict, and
    the fragments in the graph.

    `odometry_init(s)` gives the fragment s -> s + 1 initial guess from RGB-D odometry; without
    it (fragment folders) consecutive pairs go to the back-end too. A fragment none of whose
    pairs passes the weak-edge rule cannot be placed: the graph holds the largest connected
    set of fragments (all of them for RGB-D input, which odometry edges connect). Without
    odometry, the edges that the placement most of them agree on contradicts are rejected
    (`consistency.py`). Where no pair is kept, the graph is the first fragment alone (the world
    frame, as in Open3D's reconstruction system) and every other fragment is named with its
    reason (`not_placed_reasons`), so a run of hours still ends with a scene and a report; a
    sequence that makes one fragment has nothing to register and ends the same way.
    """
    verification = verification_clouds(clouds, config.registration.voxel_size)
    centres = [np.asarray(cloud.get_center()) for cloud in clouds]
    second_opinion = config.registration.second_opinion
    if second_opinion == config.registration.global_registration:
        second_opinion = "none"                  # it would only repeat its answer
    edges = []
    for s, t in candidate_pairs(len(paths)):
        if odometry_init is not None and t == s + 1:
            edges.append(register_odometry_pair(paths, clouds, s, t, odometry_init(s), config,
                                                cache))
        else:
            edges.append(register_loop_closure_pair(paths, clouds, verification, s, t,
                                                     config, cache))
            if (odometry_init is None and second_opinion != "none"
                    and edges[-1]["guess"] == "ambiguous"):
                answer = backend_answer(paths, clouds, s, t, second_opinion, config, cache)
                edges[-1] = second_opinion_verdict(edges[-1], answer["transformation"],
                                                   second_opinion, centres[s])
        on_pair()
    if odometry_init is None:        # no odometry chain: the edges must agree with each other
        for n, rejection in contradicted_edges(edges, centres).items():
            edges[n] = {**edges[n], "kept": False, "reason": rejection.reason, "contradicted": True,
                        "undecided": rejection.undecided}
        grown = (loop_placed_fragments(edges, centres) if config.registration.loop_placement
                 else LoopPlacement({}, {}))
        for n, reason in grown.kept.items():
            edges[n] = {**edges[n], "kept": True, "reason": reason, "contradicted": False,
                        "undecided": False}
        for n, reason in grown.opened.items():
            edges[n] = {**edges[n], "kept": False, "reason": reason, "undecided": True}
        for n, reason in confirmed_guesses(edges, centres).items():
            edges[n] = {**edges[n], "kept": True, "reason": reason}
    nodes = largest_component(len(paths), edges)
    return build_pose_graph(nodes, edges, chain_poses(nodes, edges)), edges, nodes
