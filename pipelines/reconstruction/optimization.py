"""Pose-graph optimisation: Open3D's Levenberg-Marquardt with line processes.

Loop-closure edges are `uncertain`; the line process down-weights the inconsistent ones and
Open3D removes those whose confidence ends below `edge_prune_threshold`.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from .numerics import quantize_transform

reg = o3d.pipelines.registration


def optimize_pose_graph(pose_graph: reg.PoseGraph, max_correspondence_distance: float,
                        preference_loop_closure: float,
                        edge_prune_threshold: float = 0.25) -> reg.PoseGraph:
    """Return an optimised copy of `pose_graph`, node 0 fixed (the input is not changed)."""
    optimized = reg.PoseGraph(pose_graph)
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=max_correspondence_distance,
        edge_prune_threshold=edge_prune_threshold,
        preference_loop_closure=preference_loop_closure, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(optimized, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    for node in optimized.nodes:
        node.pose = quantize_transform(np.asarray(node.pose))
    return optimized


def relative_pose(pose_graph: reg.PoseGraph, s: int, t: int) -> np.ndarray:
    """Node s -> node t transformation implied by the graph's node poses."""
    return np.linalg.inv(pose_graph.nodes[t].pose) @ pose_graph.nodes[s].pose


def count_loop_closures(pose_graph: reg.PoseGraph) -> int:
    """Number of uncertain (loop-closure) edges."""
    return sum(1 for edge in pose_graph.edges if edge.uncertain)
