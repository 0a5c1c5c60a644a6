"""Frame-level pose graph (stage "frames"): fragments may bend where loop closures say so.

The fragment-level graph treats each fragment as rigid, and a fragment-to-fragment ICP edge
between two fragments bent by odometry drift is a compromise between them; it holds best
where the fragments overlap, and only some frames of each see that overlap. So every frame
becomes a node (`graph.py`), the fragment edges are re-expressed between their anchor frames
(`visibility.py`), each fragment edge is then checked frame by frame (`pair_check.py`) and
the graph solved again (`solve.py`). With infinitely stiff fragments and no odometry between
them the problem is the fragment-level one; with their own information, a fragment bends
where its odometry is weakest and the fragment edges disagree with it. Measured effects:
docs/design.md, "Frame-level pose graph".
"""
from .graph import BOUNDARY_ODOMETRY_SHARE, FramePair, frame_pose_graph, reexpress_edge
from .pair_check import (FRAME_PAIR_SPACING, FRAME_PAIRS_PER_EDGE, FramePairICP,
                         check_fragment_edges, frame_pair_candidates)
from .solve import FrameLevelSolution, optimize_frame_pose_graph, solve_frame_pose_graph
from .visibility import anchor_frame, edge_anchors, edge_overlaps, visible_counts

__all__ = ["BOUNDARY_ODOMETRY_SHARE", "FRAME_PAIR_SPACING", "FRAME_PAIRS_PER_EDGE", "FramePair",
           "FramePairICP", "FrameLevelSolution", "anchor_frame", "check_fragment_edges",
           "edge_anchors", "edge_overlaps", "frame_pair_candidates", "frame_pose_graph",
           "optimize_frame_pose_graph", "reexpress_edge", "solve_frame_pose_graph",
           "visible_counts"]
