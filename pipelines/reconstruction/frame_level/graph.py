"""The frame-level pose graph: every frame a node, linked by its fragment's own edges, by the
fragment-level edges re-expressed between anchor frames (or replaced by the frame pairs
that checked them), and by a weak odometry link across each fragment boundary."""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
import open3d as o3d

from ..config import ReconstructionConfig
from ..fragments import boundary_odometry
from ..information import pose_graph_information
from ..inputs import RGBDSequence
from ..odometry import CheckedOdometry

reg = o3d.pipelines.registration
# Share of its information the odometry between consecutive fragments keeps: a weak link that
# decides only what the fragment edges leave open (docs/design.md, "Frame-level pose graph").
BOUNDARY_ODOMETRY_SHARE = 0.003


def reexpress_edge(transformation: np.ndarray, hessian: np.ndarray,
                   source_frame: np.ndarray, target_frame: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """A fragment edge s -> t as an edge between a frame of s and a frame of t.

    `source_frame`, `target_frame` are the frames' camera-to-fragment poses A, B, and
    `hessian` the fragment edge's information as the fragment-level graph holds it: the
    Hessian of a motion in fragment t's coordinates (`information.py`). The transformation
    becomes T' = B^-1 T A, and the information that of Open3D's residual of the new edge,
    which lies in camera A's coordinates: Ad(T A)^T H Ad(T A), i.e.
    `pose_graph_information` of the Hessian seen from camera B, for T'.
    """
    moved = np.linalg.inv(target_frame) @ transformation @ source_frame
    return moved, pose_graph_information(hessian, transformation @ source_frame)


class FramePair(NamedTuple):
    """A kept frame pair checking fragment edge `edge` (module docstring): frame-graph nodes
    source -> target, the ICP transformation and its point-to-plane Hessian (target side)."""
    edge: int
    source: int
    target: int
    transformation: np.ndarray
    hessian: np.ndarray


def frame_pose_graph(fragment_graphs: Sequence[reg.PoseGraph], fragment_graph: reg.PoseGraph,
                     anchors: Sequence[tuple[int, int]],
                     boundary_odometry: Sequence[tuple[int, np.ndarray, np.ndarray]] = (),
                     stiffness: float = 1.0, frame_pairs: Sequence[FramePair] = ()
                     ) -> reg.PoseGraph:
    """The frame-level pose graph (module docstring).

    `fragment_graphs[i]`: fragment node i's optimised frame graph (camera-to-fragment
    poses); `fragment_graph`: the final fragment-level graph (its edges in order, its node
    poses the fragments' placements); `anchors[k]`: the anchor frames (in the source and
    target fragment) of its edge k; `boundary_odometry`: (fragment node s, transformation,
    information) of the odometry from node s's last frame to node s+1's first frame, added
    with `BOUNDARY_ODOMETRY_SHARE` of that information. `stiffness` scales the (converted)
    information of the fragments' own edges: the larger, the less the fragments bend (in
    the limit, the fragment-level problem). `frame_pairs` replace the anchor edges of the
    fragment edges they check. All edges certain.
    """
    offsets = np.concatenate([[0], np.cumsum([len(g.nodes) for g in fragment_graphs])])
    graph = reg.PoseGraph()
    for fragment, inner in zip(fragment_graph.nodes, fragment_graphs):
        for node in inner.nodes:
            graph.nodes.append(reg.PoseGraphNode(np.asarray(fragment.pose) @ node.pose))
    for offset, inner in zip(offsets, fragment_graphs):
        for edge in inner.edges:
            information = pose_graph_information(np.asarray(edge.information),
                                                 np.asarray(edge.transformation))
            graph.edges.append(reg.PoseGraphEdge(offset + edge.source_node_id,
                                                 offset + edge.target_node_id,
                                                 edge.transformation, stiffness * information,
                                                 uncertain=False))
    for s, transformation, information in boundary_odometry:
        graph.edges.append(reg.PoseGraphEdge(
            offsets[s + 1] - 1, offsets[s + 1], transformation,
            BOUNDARY_ODOMETRY_SHARE * pose_graph_information(information, transformation),
            uncertain=False))
    for pair in frame_pairs:
        graph.edges.append(reg.PoseGraphEdge(
            pair.source, pair.target, pair.transformation,
            pose_graph_information(pair.hessian, pair.transformation), uncertain=False))
    checked = {pair.edge for pair in frame_pairs}
    for k, (edge, (a, b)) in enumerate(zip(fragment_graph.edges, anchors)):
        if k in checked:
            continue
        s, t = edge.source_node_id, edge.target_node_id
        transformation, information = reexpress_edge(
            np.asarray(edge.transformation), np.asarray(edge.information),
            np.asarray(fragment_graphs[s].nodes[a].pose),
            np.asarray(fragment_graphs[t].nodes[b].pose))
        graph.edges.append(reg.PoseGraphEdge(offsets[s] + a, offsets[t] + b, transformation,
                                             information, uncertain=False))
    return graph


def odometry_between_fragments(sequence: RGBDSequence, config: ReconstructionConfig,
                               fragment_graphs: Sequence[reg.PoseGraph],
                               frame_ranges: Sequence[range]
                               ) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """`boundary_odometry` from each fragment node's last frame to the next node's first
    frame (where those frames are consecutive). Failures are left out."""
    rgbd_odometry = CheckedOdometry(sequence, config)
    found = []
    for s in range(len(frame_ranges) - 1):
        last, first = frame_ranges[s][-1], frame_ranges[s + 1][0]
        if first != last + 1:
            continue
        success, transformation, information = boundary_odometry(
            rgbd_odometry, fragment_graphs[s], last, first, config)
        if success:
            found.append((s, transformation, information))
    return found

