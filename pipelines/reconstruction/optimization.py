"""Pose-graph optimisation: Open3D's Levenberg-Marquardt with line processes.

Loop-closure edges are `uncertain`; the line process down-weights the inconsistent ones and
Open3D removes those whose confidence ends below `edge_prune_threshold`.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from .information import pose_graph_information
from .numerics import quantize_transform

reg = o3d.pipelines.registration


def optimize_pose_graph(pose_graph: reg.PoseGraph, max_correspondence_distance: float,
                        preference_loop_closure: float, edge_prune_threshold: float = 0.25,
                        reexpress_information: bool = False) -> reg.PoseGraph:
    """Return an optimised copy of `pose_graph`, node 0 fixed (the input is not changed).

    With `reexpress_information` the optimiser weighs each edge's stored information (a
    Hessian of a motion in the target's coordinates, as Open3D's reconstruction system stores
    it) re-expressed in the source's coordinates, where Open3D measures the residual
    (`information.pose_graph_information`); the result keeps the stored information of the
    edges the line process kept. Only then does the optimum not depend on where each node's
    frame lies (docs/design.md, "Information in the pose graph's convention")."""
    optimized = reg.PoseGraph(pose_graph)
    if reexpress_information:
        for edge in optimized.edges:
            edge.information = pose_graph_information(np.asarray(edge.information),
                                                      np.asarray(edge.transformation))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=max_correspondence_distance,
        edge_prune_threshold=edge_prune_threshold,
        preference_loop_closure=preference_loop_closure, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(optimized, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    for node in optimized.nodes:
        node.pose = quantize_transform(np.asarray(node.pose))
    if reexpress_information:
        originals = iter(pose_graph.edges)    # pruning keeps the order of the kept edges
        for edge in optimized.edges:
            original = next(e for e in originals if (e.source_node_id, e.target_node_id)
                            == (edge.source_node_id, edge.target_node_id))
            edge.information = original.information
    return optimized


def relative_pose(pose_graph: reg.PoseGraph, s: int, t: int) -> np.ndarray:
    """Node s -> node t transformation implied by the graph's node poses."""
    return np.linalg.inv(pose_graph.nodes[t].pose) @ pose_graph.nodes[s].pose


def count_loop_closures(pose_graph: reg.PoseGraph) -> int:
    """Number of uncertain (loop-closure) edges."""
    return sum(1 for edge in pose_graph.edges if edge.uncertain)
