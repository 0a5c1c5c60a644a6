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

A fragment edge is one rigid fit of two fragments that may be bent, so it holds only near its
anchors. So a second pass checks it frame by frame: from the first pass's poses, up to
`FRAME_PAIRS_PER_EDGE` frames of the source fragment that see the overlap (at least
`FRAME_PAIR_SPACING` frames apart) are each registered, by point-to-plane ICP of their own
depth (2 cm, then 1 cm), to the target fragment's frame that sees most of what they see. A
pair of frames fewer than `FRAME_PAIR_SPACING` apart in time (across a fragment boundary) is
left to the odometry: ICP of two near-identical views is no better than odometry, yet it would
enter with full information, which session 18 measured to hurt for the odometry link itself
(on the demo, BENCHMARKS.md session 22, such pairs were off by up to 9 mm at 1 m). Such a
pair is passed over while the frames are chosen, so the next frame that sees the overlap
takes its place: the edges between consecutive fragments, whose best-seeing frames lie at
the boundary, get pairs further from it. A
frame pair is kept when ICP overlaps (`FRAME_PAIR_MIN_FITNESS`), leaves no motion direction
weak (`degeneracy.py`) and moved less than `FRAME_PAIR_MAX_DEVIATION` from the first pass;
its point-to-plane information is converted like every edge's. A fragment edge with a kept
frame pair is replaced by its frame pairs, and the graph is optimised again. On the 9
held-out runs (BENCHMARKS.md, sessions 21-23) that lowered the mean ATE from 2.79 to 2.52 mm
(2.63 mm before near-in-time pairs were passed over), and the demo's from 1.34 to 1.26 mm
(1.21 mm before); the kept pairs' median error was 1.6-2.5 mm (session 21).
"""
from __future__ import annotations

from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .degeneracy import point_to_plane_information, weak_directions
from .fragments import boundary_odometry
from .information import point_to_plane_hessian, pose_graph_information
from .inputs import RGBDSequence
from .odometry import (CHECK_VOXEL, ICP_DISTANCE_VOXELS, CheckedOdometry, depth_cloud,
                       transform_deviation)
from .registration import verification_clouds
from .sparse_optimization import optimize_pose_graph_sparse

reg = o3d.pipelines.registration
# Share of its information the odometry between consecutive fragments keeps (module
# docstring); the held-out mean ATE was flat within 1 % from 0.001 to 0.003.
BOUNDARY_ODOMETRY_SHARE = 0.003
# Frame pairs that check a fragment edge (module docstring): how many, how far apart in the
# source fragment, the ICP scales (voxel, correspondence distance; metres), and the rules a
# kept one passes. As measured on the held-out runs; not tuned further.
FRAME_PAIRS_PER_EDGE = 6
FRAME_PAIR_SPACING = 10
FRAME_PAIR_SCALES = ((0.02, 0.05), (0.01, 0.02))
FRAME_PAIR_ICP_ITERATIONS = 50
FRAME_PAIR_MIN_FITNESS = 0.3
FRAME_PAIR_MAX_DEVIATION = 0.01   # metres at 1 m, see `transform_deviation`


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


def edge_overlaps(clouds: Sequence[np.ndarray], fragment_graph: reg.PoseGraph, distance: float
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """For every edge of `fragment_graph`, the points of its source and of its target
    fragment (`clouds`, fragment coordinates) that the edge's transformation brings within
    `distance` of the other fragment."""
    overlaps = []
    for edge in fragment_graph.edges:
        s, t = edge.source_node_id, edge.target_node_id
        transformation = np.asarray(edge.transformation)
        overlaps.append((overlap_points(clouds[s], clouds[t], transformation, distance),
                         overlap_points(clouds[t], clouds[s], np.linalg.inv(transformation),
                                        distance)))
    return overlaps


def edge_anchors(overlaps: Sequence[tuple[np.ndarray, np.ndarray]],
                 fragment_graphs: Sequence[reg.PoseGraph], fragment_graph: reg.PoseGraph,
                 intrinsic: o3d.camera.PinholeCameraIntrinsic, depth_min: float,
                 depth_max: float) -> list[tuple[int, int]]:
    """Anchor frames of every edge of `fragment_graph`: in each of its two fragments (frames
    `fragment_graphs`), the frame that sees most of the edge's overlap (`edge_overlaps`)."""
    cameras = [[np.asarray(n.pose) for n in graph.nodes] for graph in fragment_graphs]
    return [(anchor_frame(in_s, cameras[edge.source_node_id], intrinsic, depth_min, depth_max),
             anchor_frame(in_t, cameras[edge.target_node_id], intrinsic, depth_min, depth_max))
            for edge, (in_s, in_t) in zip(fragment_graph.edges, overlaps)]


def frame_pair_candidates(in_s: np.ndarray, transformation: np.ndarray,
                          source_cameras: Sequence[np.ndarray],
                          target_cameras: Sequence[np.ndarray],
                          intrinsic: o3d.camera.PinholeCameraIntrinsic, depth_min: float,
                          depth_max: float, source_times: Sequence[int],
                          target_times: Sequence[int]) -> list[tuple[int, int]]:
    """Frame pairs (a in the source fragment, b in the target) to check a fragment edge
    (source -> target `transformation`, overlap points `in_s` of the source): the frames
    a that see most of the overlap, best first, at least `FRAME_PAIR_SPACING` apart, up to
    `FRAME_PAIRS_PER_EDGE`; each with the target frame b that sees most of what a sees.
    `source_times`, `target_times`: the fragments' frame indices in the sequence; a pair
    fewer than `FRAME_PAIR_SPACING` apart in time is passed over (left to the odometry), so
    it does not take the place of a frame further away."""
    counts = visible_counts(in_s, source_cameras, intrinsic, depth_min, depth_max)
    pairs: list[tuple[int, int]] = []
    for a in np.argsort(-counts, kind="stable"):
        if counts[a] == 0 or len(pairs) == FRAME_PAIRS_PER_EDGE:
            break
        if any(abs(int(a) - c) < FRAME_PAIR_SPACING for c, _ in pairs):
            continue
        pose = source_cameras[a]
        depth = (in_s - pose[:3, 3]) @ pose[:3, 2]
        seen = in_s[(depth > depth_min) & (depth < depth_max)]
        seen = seen @ transformation[:3, :3].T + transformation[:3, 3]
        b = int(np.argmax(visible_counts(seen, target_cameras, intrinsic, depth_min,
                                         depth_max)))
        if abs(source_times[a] - target_times[b]) >= FRAME_PAIR_SPACING:
            pairs.append((int(a), b))
    return pairs


class FramePairICP:
    """Point-to-plane ICP between two frames' depth clouds (FRAME_PAIR_SCALES), the clouds
    kept per frame and scale."""

    def __init__(self, sequence: RGBDSequence, min_eigenvalue: float):
        self.sequence, self.min_eigenvalue = sequence, min_eigenvalue
        self._clouds: dict[tuple[int, float], o3d.geometry.PointCloud] = {}

    def cloud(self, frame: int, voxel: float) -> o3d.geometry.PointCloud:
        if (frame, voxel) not in self._clouds:
            self._clouds[(frame, voxel)] = depth_cloud(self.sequence, frame, voxel)
        return self._clouds[(frame, voxel)]

    def __call__(self, source: int, target: int, init: np.ndarray
                 ) -> tuple[str, np.ndarray, np.ndarray]:
        """(verdict, source -> target, Hessian): verdict "kept", or why not ("no depth": a
        frame without depth within depth_max, "overlap", "weak", "moved")."""
        transformation = np.asarray(init)
        if not (self.cloud(source, CHECK_VOXEL).has_points()
                and self.cloud(target, CHECK_VOXEL).has_points()):
            return "no depth", transformation, np.zeros((6, 6))
        for voxel, distance in FRAME_PAIR_SCALES:
            result = reg.registration_icp(
                self.cloud(source, voxel), self.cloud(target, voxel), distance, transformation,
                reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(max_iteration=FRAME_PAIR_ICP_ITERATIONS))
            transformation = np.asarray(result.transformation)
        if result.fitness < FRAME_PAIR_MIN_FITNESS:
            return "overlap", transformation, np.zeros((6, 6))
        check = (self.cloud(source, CHECK_VOXEL), self.cloud(target, CHECK_VOXEL),
                 transformation, ICP_DISTANCE_VOXELS * CHECK_VOXEL)
        if self.min_eigenvalue and weak_directions(point_to_plane_information(*check),
                                                   self.min_eigenvalue).shape[1]:
            return "weak", transformation, np.zeros((6, 6))
        if transform_deviation(transformation, init) > FRAME_PAIR_MAX_DEVIATION:
            return "moved", transformation, np.zeros((6, 6))
        return "kept", transformation, point_to_plane_hessian(*check)[0]


def check_fragment_edges(sequence: RGBDSequence, config: Mapping[str, Any],
                         fragment_graphs: Sequence[reg.PoseGraph],
                         fragment_graph: reg.PoseGraph,
                         overlaps: Sequence[tuple[np.ndarray, np.ndarray]],
                         frame_ranges: Sequence[range], poses: Sequence[np.ndarray]
                         ) -> tuple[list[FramePair], dict[str, int]]:
    """The second pass's frame pairs (module docstring), registered from the first pass's
    frame `poses` (camera-to-world, frame-graph node order); and how many pairs met each
    verdict."""
    cameras = [[np.asarray(n.pose) for n in graph.nodes] for graph in fragment_graphs]
    offsets = np.concatenate([[0], np.cumsum([len(g.nodes) for g in fragment_graphs])])
    register = FramePairICP(sequence, config["odometry_degenerate_eigenvalue"])
    kept, verdicts = [], {"kept": 0, "no depth": 0, "overlap": 0, "weak": 0, "moved": 0}
    for k, (edge, (in_s, _)) in enumerate(zip(fragment_graph.edges, overlaps)):
        s, t = edge.source_node_id, edge.target_node_id
        for a, b in frame_pair_candidates(in_s, np.asarray(edge.transformation), cameras[s],
                                          cameras[t], sequence.intrinsic, config["depth_min"],
                                          sequence.depth_max, frame_ranges[s], frame_ranges[t]):
            source, target = offsets[s] + a, offsets[t] + b
            init = np.linalg.inv(poses[target]) @ poses[source]
            verdict, transformation, hessian = register(frame_ranges[s][a],
                                                        frame_ranges[t][b], init)
            verdicts[verdict] += 1
            if verdict == "kept":
                kept.append(FramePair(k, int(source), int(target), transformation, hessian))
    return kept, verdicts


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


class FrameLevelSolution(NamedTuple):
    """Stage 4c's result: the final frame graph (second pass) and its optimum, the anchors
    of the fragment edges, the kept frame pairs and the frame-pair verdict counts."""
    graph: reg.PoseGraph
    optimized: reg.PoseGraph
    anchors: list[tuple[int, int]]
    frame_pairs: list[FramePair]
    verdicts: dict[str, int]


def solve_frame_pose_graph(fragment_graphs: Sequence[reg.PoseGraph],
                           fragment_graph: reg.PoseGraph,
                           clouds: Sequence[o3d.geometry.PointCloud], sequence: RGBDSequence,
                           frame_ranges: Sequence[range], config: Mapping[str, Any]
                           ) -> FrameLevelSolution:
    """Stage 4c from the fragments' optimised graphs, clouds and frame ranges (in
    fragment-node order) and the final fragment-level graph: the first pass's graph
    optimised, its fragment edges checked by frame pairs, the second pass optimised. Overlap
    as the weak-edge rule measures it (`voxel_size` clouds, 1.4-voxel correspondences)."""
    voxel = config["voxel_size"]
    points = [np.asarray(cloud.points) for cloud in verification_clouds(clouds, voxel)]
    overlaps = edge_overlaps(points, fragment_graph, 1.4 * voxel)
    anchors = edge_anchors(overlaps, fragment_graphs, fragment_graph, sequence.intrinsic,
                           config["depth_min"], sequence.depth_max)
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
