"""Which frames of a fragment see a given part of the scene: the overlap of a fragment
edge, the camera that sees most of it (the edge's anchor frame)."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

reg = o3d.pipelines.registration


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

