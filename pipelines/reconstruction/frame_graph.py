"""Stage 4c: a frame-level pose graph, so that fragments may bend where loop closures say so.

The fragment-level graph treats each fragment as rigid, and a fragment-to-fragment ICP edge
between two fragments bent by odometry drift is a compromise between them. But it holds
best where the fragments overlap, and only some frames of each see that overlap. Here every
frame is a node (initial pose: final fragment pose x frame-in-fragment pose), linked by

- the edges of its fragment's optimised pose graph (RGB-D odometry and the kept keyframe
  loop closures), their information converted to Open3D's residual convention like the
  fragment edges' (`pose_graph_information`);
- every edge of the final fragment-level graph (odometry and loop closures between
  fragments), re-expressed between its two *anchor frames*: in each fragment, the frame
  that sees most of the pair's overlap;
- the RGB-D odometry from each fragment's last frame to the next fragment's first frame,
  with only `BOUNDARY_ODOMETRY_SHARE` of its information: a weak link that decides what
  the fragment edges leave open.

All edges are certain (the line processes of stages 1 and 4 have already pruned), so this is
a plain Levenberg-Marquardt fit, solved sparsely so that scans of thousands of frames fit.
With infinitely stiff fragments and no odometry between them it is the fragment-level
problem (with the fragment edges' information in Open3D's residual convention, see
`information.py`); with their own information, a fragment bends where its odometry is
weakest and the fragment edges disagree with it. Held-out sequences
(BENCHMARKS.md, session 18): with the odometry between fragments at its full information,
room's and the L-shaped room's ATE fell by about 30 % against none, but multi_room's rose by
65-75 %; without it, the L-shaped room kept most of its error; at a 0.003 share every
held-out run improved on the fragment-level result.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .fragments import boundary_odometry
from .information import pose_graph_information
from .inputs import RGBDSequence
from .odometry import CheckedOdometry
from .registration import verification_clouds
from .sparse_optimization import optimize_pose_graph_sparse

reg = o3d.pipelines.registration
# Share of its information the odometry between consecutive fragments keeps (module
# docstring); the held-out mean ATE was flat within 1 % from 0.001 to 0.003.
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


def overlap_points(source: np.ndarray, target: np.ndarray, transformation: np.ndarray,
                   distance: float) -> np.ndarray:
    """The `source` points (N x 3) that, moved by `transformation`, have a `target` point
    within `distance`."""
    moved = source @ transformation[:3, :3].T + transformation[:3, 3]
    found, _ = cKDTree(target).query(moved, distance_upper_bound=distance)
    return source[np.isfinite(found)]


def visible_counts(points: np.ndarray, camera_poses: Sequence[np.ndarray],
                   intrinsic: o3d.camera.PinholeCameraIntrinsic, depth_min: float,
                   depth_max: float) -> np.ndarray:
    """For each camera (camera-to-fragment pose), how many `points` fall in its image
    between `depth_min` and `depth_max`."""
    k = np.asarray(intrinsic.intrinsic_matrix)
    counts = np.zeros(len(camera_poses), dtype=int)
    for i, pose in enumerate(camera_poses):
        camera = (points - pose[:3, 3]) @ pose[:3, :3]
        z = camera[:, 2]
        in_range = (z > depth_min) & (z < depth_max)
        u = k[0, 0] * camera[in_range, 0] / z[in_range] + k[0, 2]
        v = k[1, 1] * camera[in_range, 1] / z[in_range] + k[1, 2]
        counts[i] = np.count_nonzero((u >= 0) & (u < intrinsic.width)
                                     & (v >= 0) & (v < intrinsic.height))
    return counts


def anchor_frame(points: np.ndarray, camera_poses: Sequence[np.ndarray],
                 intrinsic: o3d.camera.PinholeCameraIntrinsic, depth_min: float,
                 depth_max: float) -> int:
    """Index of the camera that sees most of `points` (the first of equals; the middle
    camera if none sees any)."""
    counts = visible_counts(points, camera_poses, intrinsic, depth_min, depth_max)
    return int(np.argmax(counts)) if counts.any() else len(camera_poses) // 2


def frame_pose_graph(fragment_graphs: Sequence[reg.PoseGraph], fragment_graph: reg.PoseGraph,
                     anchors: Sequence[tuple[int, int]],
                     boundary_odometry: Sequence[tuple[int, np.ndarray, np.ndarray]] = (),
                     stiffness: float = 1.0) -> reg.PoseGraph:
    """The frame-level pose graph (module docstring).

    `fragment_graphs[i]`: fragment node i's optimised frame graph (camera-to-fragment
    poses); `fragment_graph`: the final fragment-level graph (its edges in order, its node
    poses the fragments' placements); `anchors[k]`: the anchor frames (in the source and
    target fragment) of its edge k; `boundary_odometry`: (fragment node s, transformation,
    information) of the odometry from node s's last frame to node s+1's first frame, added
    with `BOUNDARY_ODOMETRY_SHARE` of that information. `stiffness` scales the (converted)
    information of the fragments' own edges: the larger, the less the fragments bend (in
    the limit, the fragment-level problem). All edges certain.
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
    for edge, (a, b) in zip(fragment_graph.edges, anchors):
        s, t = edge.source_node_id, edge.target_node_id
        transformation, information = reexpress_edge(
            np.asarray(edge.transformation), np.asarray(edge.information),
            np.asarray(fragment_graphs[s].nodes[a].pose),
            np.asarray(fragment_graphs[t].nodes[b].pose))
        graph.edges.append(reg.PoseGraphEdge(offsets[s] + a, offsets[t] + b, transformation,
                                             information, uncertain=False))
    return graph


def edge_anchors(clouds: Sequence[np.ndarray], fragment_graphs: Sequence[reg.PoseGraph],
                 fragment_graph: reg.PoseGraph, intrinsic: o3d.camera.PinholeCameraIntrinsic,
                 depth_min: float, depth_max: float, distance: float
                 ) -> list[tuple[int, int]]:
    """Anchor frames of every edge of `fragment_graph`: in each of its two fragments (points
    `clouds`, frames `fragment_graphs`), the frame that sees most of the points that the
    edge's transformation brings within `distance` of the other fragment."""
    cameras = [[np.asarray(n.pose) for n in graph.nodes] for graph in fragment_graphs]
    anchors = []
    for edge in fragment_graph.edges:
        s, t = edge.source_node_id, edge.target_node_id
        transformation = np.asarray(edge.transformation)
        in_s = overlap_points(clouds[s], clouds[t], transformation, distance)
        in_t = overlap_points(clouds[t], clouds[s], np.linalg.inv(transformation), distance)
        anchors.append((anchor_frame(in_s, cameras[s], intrinsic, depth_min, depth_max),
                        anchor_frame(in_t, cameras[t], intrinsic, depth_min, depth_max)))
    return anchors


def odometry_between_fragments(sequence: RGBDSequence, config: Mapping[str, Any],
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


def build_frame_pose_graph(fragment_graphs: Sequence[reg.PoseGraph],
                           fragment_graph: reg.PoseGraph,
                           clouds: Sequence[o3d.geometry.PointCloud], sequence: RGBDSequence,
                           frame_ranges: Sequence[range], config: Mapping[str, Any]
                           ) -> tuple[reg.PoseGraph, list[tuple[int, int]]]:
    """The frame-level graph of stage 4c and its anchors, from the fragments' optimised
    graphs, clouds and frame ranges (in fragment-node order) and the final fragment-level
    graph; overlap as the weak-edge rule measures it (`voxel_size` clouds, 1.4-voxel
    correspondences)."""
    voxel = config["voxel_size"]
    points = [np.asarray(cloud.points) for cloud in verification_clouds(clouds, voxel)]
    anchors = edge_anchors(points, fragment_graphs, fragment_graph, sequence.intrinsic,
                           config["depth_min"], sequence.depth_max, 1.4 * voxel)
    boundary = odometry_between_fragments(sequence, config, fragment_graphs, frame_ranges)
    return frame_pose_graph(fragment_graphs, fragment_graph, anchors, boundary), anchors


def optimize_frame_pose_graph(graph: reg.PoseGraph) -> reg.PoseGraph:
    """Sparse Levenberg-Marquardt on the all-certain frame graph, frame 0 fixed: Open3D's
    objective without its dense 6N x 6N matrix (`sparse_optimization.py`)."""
    return optimize_pose_graph_sparse(graph, reference_node=0)
