"""3DMatch-style fragments: TSDF fusion of consecutive frames, voxelisation, pair ground truth.

Each fragment is fused with `o3d.t.geometry.VoxelBlockGrid` (the legacy ScalableTSDFVolume
of open3d-cpu 0.20 returns empty meshes) from the depth images as written (millimetres), in
the camera frame of its first frame, like 3DMatch. The extracted surface points are
voxelised at 2.5 cm by averaging per voxel in a canonical (sorted) order, so the output is
byte-identical between runs whatever order the parallel extraction returns.

Pair ground truth follows the benchmark files: the 4x4 mapping fragment j into fragment i,
the overlap ratio (the smaller of the two fractions of points that have a neighbour in the
other fragment within 3.75 cm; this gives 0.345 for the real demo pair whose
gt_overlap.log entry is 0.348), and the 6x6 information matrix of the matched points of
fragment i, translation first, as in 3DMatch's gt.info.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

DEPTH_SCALE = 1000.0
TRUNC_VOXEL_MULTIPLIER = 4.0
WEIGHT_THRESHOLD = 3.0


@dataclass(frozen=True)
class Fragment:
    """Voxelised points (N,3) float32 in the first frame's camera frame, colours, normals."""

    points: np.ndarray
    colors: np.ndarray   # uint8 (N, 3)
    normals: np.ndarray  # float32 (N, 3), unit

    def to_tensor_point_cloud(self) -> o3d.t.geometry.PointCloud:
        cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(self.points))
        cloud.point.colors = o3d.core.Tensor(self.colors)
        cloud.point.normals = o3d.core.Tensor(self.normals)
        return cloud


class FragmentFusion:
    """Fuses RGB-D frames given as camera-to-fragment poses into one TSDF volume."""

    def __init__(self, intrinsic: np.ndarray, voxel_size: float, depth_max: float) -> None:
        self.frames = 0
        self.intrinsic = o3d.core.Tensor(np.asarray(intrinsic, np.float64))
        self.depth_max = depth_max
        self.volume = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
            attr_channels=((1), (1), (3)), voxel_size=voxel_size, block_resolution=8,
            block_count=6000, device=o3d.core.Device("CPU:0"))

    def integrate(self, depth_mm: np.ndarray, color: np.ndarray, pose: np.ndarray) -> None:
        """Fuse one frame (camera-to-fragment `pose`). A frame with no depth within
        depth_max (the camera close to a wall, looking through a doorway) is left out:
        Open3D aborts on a frame that touches no voxel block."""
        if not np.any((depth_mm > 0) & (depth_mm <= self.depth_max * DEPTH_SCALE)):
            return
        depth = o3d.t.geometry.Image(np.ascontiguousarray(depth_mm))
        image = o3d.t.geometry.Image(np.ascontiguousarray(color))
        extrinsic = o3d.core.Tensor(np.linalg.inv(pose))
        blocks = self.volume.compute_unique_block_coordinates(
            depth, self.intrinsic, extrinsic, DEPTH_SCALE, self.depth_max,
            TRUNC_VOXEL_MULTIPLIER)
        self.volume.integrate(blocks, depth, image, self.intrinsic, self.intrinsic, extrinsic,
                              DEPTH_SCALE, self.depth_max, TRUNC_VOXEL_MULTIPLIER)
        self.frames += 1

    def extract(self, voxel_size: float) -> Fragment:
        # Open3D keeps voxels of weight > threshold (weights count frames): surfaces seen in
        # more than 3 frames, or in all of them for fragments of up to 3 frames
        threshold = WEIGHT_THRESHOLD if self.frames > WEIGHT_THRESHOLD else self.frames - 0.5
        cloud = self.volume.extract_point_cloud(float(threshold))
        return voxelise(cloud.point.positions.numpy(), cloud.point.colors.numpy(),
                        cloud.point.normals.numpy(), voxel_size)


def voxelise(points: np.ndarray, colors: np.ndarray, normals: np.ndarray,
             voxel_size: float) -> Fragment:
    """Average points, colours (0..1 floats) and normals per voxel, output sorted by voxel."""
    if not len(points):
        return Fragment(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                        np.zeros((0, 3), np.float32))
    order = np.lexsort(points.T[::-1])
    points, colors, normals = (a[order].astype(np.float64) for a in (points, colors, normals))
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()

    def mean(values: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inverse, values[:, k]) for k in range(3)], 1) / counts[:, None]

    normal = mean(normals)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    color = np.clip(np.round(mean(colors) * 255), 0, 255).astype(np.uint8)
    return Fragment(mean(points).astype(np.float32), color, normal.astype(np.float32))


def information_matrix(points: np.ndarray) -> np.ndarray:
    """6x6 sum of G^T G over points p, G = [I | -[p]x], translation first (3DMatch gt.info).

    This is Open3D's `get_information_matrix_from_point_clouds` with its rotation-first
    rows and columns swapped to the order of the benchmark files.
    """
    p = np.asarray(points, np.float64)
    g = np.zeros((len(p), 3, 6))
    g[:, 0, 0] = g[:, 1, 1] = g[:, 2, 2] = 1.0
    x, y, z = p.T
    g[:, 0, 4], g[:, 0, 5] = z, -y
    g[:, 1, 3], g[:, 1, 5] = -z, x
    g[:, 2, 3], g[:, 2, 4] = y, -x
    return np.einsum("nki,nkj->ij", g, g)


@dataclass(frozen=True)
class PairTruth:
    transformation: np.ndarray  # maps fragment j into fragment i
    overlap: float
    information: np.ndarray


def pair_ground_truth(fragments: list[Fragment], poses: list[np.ndarray],
                      radius: float) -> dict[tuple[int, int], PairTruth]:
    """Ground truth of every pair i < j from the fragments' camera-to-world poses."""
    trees = [cKDTree(f.points) for f in fragments]
    truths = {}
    for i in range(len(fragments)):
        for j in range(i + 1, len(fragments)):
            transform = np.linalg.inv(poses[i]) @ poses[j]
            truths[(i, j)] = _pair(fragments[i], fragments[j], trees[i], transform, radius)
    return truths


def _pair(target: Fragment, source: Fragment, target_tree: cKDTree, transform: np.ndarray,
          radius: float) -> PairTruth:
    moved = source.points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
    empty = PairTruth(transform, 0.0, np.zeros((6, 6)))
    if not len(moved) or not len(target.points):
        return empty
    low = np.maximum(moved.min(0), target.points.min(0)) - radius
    high = np.minimum(moved.max(0), target.points.max(0)) + radius
    if np.any(low > high):
        return empty
    distance, index = target_tree.query(moved, distance_upper_bound=radius)
    matched = distance < radius
    if not matched.any():
        return empty
    back, _ = cKDTree(moved).query(target.points, distance_upper_bound=radius)
    overlap = min(matched.mean(), (back < radius).mean())
    information = information_matrix(target.points[index[matched]])
    return PairTruth(transform, float(overlap), information)
