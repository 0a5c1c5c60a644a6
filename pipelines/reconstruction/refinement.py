"""Stage "refinement": refinement of every kept edge by multi-scale ICP from the optimised poses
(RGB-D sequences) or from its own motion (fragment folders: `refine_pose_graph`).

Scales voxel_size, /2, /4 with 50, 30, 14 iterations (Open3D's reconstruction system);
coloured ICP where both fragments have colour. With `discover_loop_closures`, pairs without
an edge whose fragments overlap by at least `min_overlap_ratio` once placed by the optimised
poses -- loop closures the back-end missed, or got wrong and the line process pruned -- are
registered by the same ICP from the optimised poses, as uncertain edges. That is off by
default: the extra edges are rigid fits to fragments bent inside, and they make most held-out
runs worse (docs/design.md, "Loop-closure discovery"). The refined graph keeps the optimised
node poses as its starting point and is optimised a second time.

Fragment folders end with a pass from the placement (`refine_from_placement`, on by default):
every edge and every pair that overlaps under the refined placement, registered by the same
ICP from that placement (by then not a compromise of pairwise answers), then optimised.
Wherever two back-ends place the same fragments within ICP's reach of each other, they end at
nearly the same poses (ICP's fixed points lie tenths of a millimetre apart): the last
millimetres do not depend on which pairs the back-end answered, or how closely.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import open3d as o3d

from .config import ReconstructionConfig
from .icp import ICP_RULES, multiscale_icp
from .optimization import relative_pose
from .pair_cache import PairCache
from .registration import pair_verdict, verification_clouds

reg = o3d.pipelines.registration
REFINE_ITERATIONS = [50, 30, 14]


def refinement_scales(voxel: float) -> list[float]:
    """The voxel sizes of refinement's multi-scale ICP, coarse to fine."""
    return [voxel, voxel / 2, voxel / 4]


def discover_loop_closures(clouds: Sequence[o3d.geometry.PointCloud], optimized: reg.PoseGraph,
                           config: ReconstructionConfig) -> list[tuple[int, int]]:
    """Node pairs (s < t) without an edge in `optimized` whose clouds, placed by its poses,
    overlap by at least `min_overlap_ratio` (the weak-edge rule's measure)."""
    voxel = config.registration.voxel_size
    verification = verification_clouds(clouds, voxel)
    linked = {(min(e.source_node_id, e.target_node_id), max(e.source_node_id, e.target_node_id))
              for e in optimized.edges}
    found = []
    for s in range(len(clouds)):
        for t in range(s + 1, len(clouds)):
            if (s, t) in linked:
                continue
            _, overlap, _ = pair_verdict(verification[s], verification[t],
                                         relative_pose(optimized, s, t), voxel)
            if overlap >= config.registration.min_overlap_ratio:
                found.append((s, t))
    return found


def refine_pose_graph(paths: Sequence[Path], clouds: Sequence[o3d.geometry.PointCloud],
                      optimized: reg.PoseGraph, config: ReconstructionConfig, cache: PairCache,
                      discovered: Sequence[tuple[int, int]] = (),
                      on_edge: Callable[[], None] = lambda: None,
                      from_edges: bool = False) -> tuple[reg.PoseGraph, int]:
    """Re-register each edge of `optimized`, and each `discovered` pair (added as uncertain
    edges, see `discover_loop_closures`), by ICP from the optimised poses, or with
    `from_edges` each edge from its own motion (discovered pairs still from the poses).

    From the poses is Open3D's reconstruction system: along an odometry chain the placement is
    better than any one loop closure. A fragment folder has no chain; its placement is a
    compromise of edges that agree only within the consensus tolerance, and ICP started there
    inherits that error and can slide along a plain wall, so its edges refine their own
    verified answers.

    Returns the refined graph and the number of edges where ICP diverged and its initial
    motion was kept (see `multiscale_icp`).
    """
    voxel = config.registration.voxel_size
    scales = refinement_scales(voxel)
    settings = {"voxel_sizes": scales, "iterations": REFINE_ITERATIONS,
                "icp_method": config.refinement.icp_method, **ICP_RULES}
    edges = [(e.source_node_id, e.target_node_id, e.uncertain,
              np.asarray(e.transformation) if from_edges else None) for e in optimized.edges]
    edges += [(s, t, True, None) for s, t in discovered]
    refined, diverged = reg.PoseGraph(), 0
    for node in optimized.nodes:
        refined.nodes.append(reg.PoseGraphNode(np.asarray(node.pose)))
    for s, t, uncertain, motion in edges:
        init = relative_pose(optimized, s, t) if motion is None else motion
        key = cache.key("refine-icp", paths[s], paths[t], settings, init)
        record = cache.get(key)
        if record is None:
            transformation, information, kept_initial = multiscale_icp(
                clouds[s], clouds[t], scales, REFINE_ITERATIONS, init, config.refinement.icp_method)
            record = cache.put(key, transformation, information,
                               icp_kept_initial=kept_initial)
        diverged += bool(record["icp_kept_initial"])
        refined.edges.append(reg.PoseGraphEdge(s, t, record["transformation"],
                                               record["information"], uncertain=uncertain))
        on_edge()
    return refined, diverged
