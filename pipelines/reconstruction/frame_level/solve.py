"""The frame-level solve: the first pass's graph optimised, its fragment edges checked by
frame pairs, the second pass optimised (sparse Levenberg-Marquardt, all edges certain)."""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import open3d as o3d

from ..config import ReconstructionConfig
from ..inputs import RGBDSequence
from ..registration import verification_clouds
from ..sparse_optimization import optimize_pose_graph_sparse
from .graph import FramePair, frame_pose_graph, odometry_between_fragments
from .pair_check import check_fragment_edges
from .visibility import edge_anchors, edge_overlaps

reg = o3d.pipelines.registration


class FrameLevelSolution(NamedTuple):
    """The "frames" stage's result: the final frame graph (second pass) and its optimum, the anchors
    of the fragment edges, the kept frame pairs and the frame-pair verdict counts."""
    graph: reg.PoseGraph
    optimized: reg.PoseGraph
    anchors: list[tuple[int, int]]
    frame_pairs: list[FramePair]
    verdicts: dict[str, int]


def solve_frame_pose_graph(fragment_graphs: Sequence[reg.PoseGraph],
                           fragment_graph: reg.PoseGraph,
                           clouds: Sequence[o3d.geometry.PointCloud], sequence: RGBDSequence,
                           frame_ranges: Sequence[range], config: ReconstructionConfig
                           ) -> FrameLevelSolution:
    """The "frames" stage from the fragments' optimised graphs, clouds and frame ranges (in
    fragment-node order) and the final fragment-level graph: the first pass's graph
    optimised, its fragment edges checked by frame pairs, the second pass optimised. Overlap
    as the weak-edge rule measures it (`voxel_size` clouds, 1.4-voxel correspondences)."""
    voxel = config.registration.voxel_size
    points = [np.asarray(cloud.points) for cloud in verification_clouds(clouds, voxel)]
    overlaps = edge_overlaps(points, fragment_graph, 1.4 * voxel)
    anchors = edge_anchors(overlaps, fragment_graphs, fragment_graph, sequence.intrinsic,
                           config.input.depth_min, sequence.depth_max)
    boundary = odometry_between_fragments(sequence, config, fragment_graphs, frame_ranges)
    first = optimize_frame_pose_graph(frame_pose_graph(fragment_graphs, fragment_graph,
                                                       anchors, boundary))
    pairs, verdicts = check_fragment_edges(sequence, config, fragment_graphs, fragment_graph,
                                           overlaps, frame_ranges,
                                           [np.asarray(n.pose) for n in first.nodes])
    graph = frame_pose_graph(fragment_graphs, fragment_graph, anchors, boundary,
                             frame_pairs=pairs)
    return FrameLevelSolution(graph, optimize_frame_pose_graph(graph), anchors, pairs, verdicts)


def optimize_frame_pose_graph(graph: reg.PoseGraph) -> reg.PoseGraph:
    """Sparse Levenberg-Marquardt on the all-certain frame graph, frame 0 fixed: Open3D's
    objective without its dense 6N x 6N matrix (`sparse_optimization.py`)."""
    return optimize_pose_graph_sparse(graph, reference_node=0)

