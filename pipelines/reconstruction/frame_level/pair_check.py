"""The frame-pair check of a fragment edge: frames of the source fragment that see the
overlap, each registered by point-to-plane ICP of its own depth to the target fragment's frame
that sees most of what it sees; a pair is kept when it overlaps, leaves no motion direction
weak and stays near the first pass's poses."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import open3d as o3d

from ..config import ReconstructionConfig
from ..degeneracy import point_to_plane_information, weak_directions
from ..information import point_to_plane_hessian
from ..inputs import RGBDSequence
from ..odometry import CHECK_VOXEL, ICP_DISTANCE_VOXELS, depth_cloud, transform_deviation
from .graph import FramePair
from .visibility import visible_counts

reg = o3d.pipelines.registration
# How many pairs check one fragment edge, how far apart (frames) in the source fragment and
# in time, the ICP scales (voxel, correspondence distance; metres), and the rules a kept one
# passes. Pairs closer in time than FRAME_PAIR_SPACING are left to the odometry: ICP of two
# near-identical views is no better than odometry, yet it would enter with full information.
FRAME_PAIRS_PER_EDGE = 6
FRAME_PAIR_SPACING = 10
FRAME_PAIR_SCALES = ((0.02, 0.05), (0.01, 0.02))
FRAME_PAIR_ICP_ITERATIONS = 50
FRAME_PAIR_MIN_FITNESS = 0.3
FRAME_PAIR_MAX_DEVIATION = 0.01   # metres at 1 m, see `transform_deviation`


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


def check_fragment_edges(sequence: RGBDSequence, config: ReconstructionConfig,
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
    register = FramePairICP(sequence, config.odometry.odometry_degenerate_eigenvalue)
    kept, verdicts = [], {"kept": 0, "no depth": 0, "overlap": 0, "weak": 0, "moved": 0}
    for k, (edge, (in_s, _)) in enumerate(zip(fragment_graph.edges, overlaps)):
        s, t = edge.source_node_id, edge.target_node_id
        for a, b in frame_pair_candidates(in_s, np.asarray(edge.transformation), cameras[s],
                                          cameras[t], sequence.intrinsic, config.input.depth_min,
                                          sequence.depth_max, frame_ranges[s], frame_ranges[t]):
            source, target = offsets[s] + a, offsets[t] + b
            init = np.linalg.inv(poses[target]) @ poses[source]
            verdict, transformation, hessian = register(frame_ranges[s][a],
                                                        frame_ranges[t][b], init)
            verdicts[verdict] += 1
            if verdict == "kept":
                kept.append(FramePair(k, int(source), int(target), transformation, hessian))
    return kept, verdicts

