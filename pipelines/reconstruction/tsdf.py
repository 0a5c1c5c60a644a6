"""TSDF fusion of RGB-D frames with `o3d.t.geometry.VoxelBlockGrid`.

(open3d-cpu 0.20's legacy ScalableTSDFVolume fuses nothing, hence the tensor API.)
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from .config import ReconstructionConfig
from .geometry_files import canonical_mesh, canonical_point_cloud
from .inputs import RGBDSequence

TSDF_RESOLUTION = 512  # voxels along tsdf_cubic_size, as Open3D's reconstruction system
# A surface voxel must be seen by this many frames (fewer if fewer were fused) to be kept.
MIN_OBSERVATIONS = 3


class TSDFVolume:
    """A coloured TSDF volume; integrate frames with camera-to-world poses, extract geometry."""

    def __init__(self, config: ReconstructionConfig, sequence: RGBDSequence):
        self.voxel_size = config.fragments.tsdf_cubic_size / TSDF_RESOLUTION
        self.depth_scale = sequence.depth_scale
        self.depth_max = sequence.depth_max
        self.intrinsic = o3c.Tensor(sequence.intrinsic.intrinsic_matrix, o3c.float64)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=self.voxel_size, block_resolution=16,
            block_count=int(config.fragments.block_count))
        self.trunc_multiplier = max(float(config.fragments.sdf_trunc) / self.voxel_size, 1.0)
        self.frames = 0

    def integrate(self, color: o3d.geometry.Image, depth: o3d.geometry.Image,
                  pose: np.ndarray) -> bool:
        """Fuse one frame; `pose` maps camera coordinates into the volume's coordinates.
        A frame with no depth in (0, depth_max] is skipped (returns False): Open3D aborts on
        a frame that touches no voxel block, and real scans hold such frames (sensor
        dropouts, a view of a far-away window)."""
        values = np.asarray(depth)
        if not np.any((values > 0) & (values <= self.depth_max * self.depth_scale)):
            return False
        depth_t = o3d.t.geometry.Image.from_legacy(depth)
        color_t = o3d.t.geometry.Image.from_legacy(color)
        extrinsic = o3c.Tensor(np.linalg.inv(pose), o3c.float64)
        blocks = self.grid.compute_unique_block_coordinates(
            depth_t, self.intrinsic, extrinsic, self.depth_scale, self.depth_max,
            self.trunc_multiplier)
        self.grid.integrate(blocks, depth_t, color_t, self.intrinsic, self.intrinsic, extrinsic,
                            self.depth_scale, self.depth_max, self.trunc_multiplier)
        self.frames += 1
        return True

    @property
    def weight_threshold(self) -> float:
        """Open3D keeps voxels with weight > threshold; weights count observations."""
        return min(MIN_OBSERVATIONS, max(self.frames, 1)) - 0.5

    def extract_point_cloud(self) -> o3d.geometry.PointCloud:
        """Zero-crossing points with colours and normals, in canonical (sorted) order (none
        if no frame was fused: Open3D raises on an empty volume)."""
        if self.frames == 0:
            return o3d.geometry.PointCloud()
        return canonical_point_cloud(
            self.grid.extract_point_cloud(self.weight_threshold).to_legacy())

    def extract_triangle_mesh(self) -> o3d.geometry.TriangleMesh:
        """Marching-cubes mesh with vertex colours, in canonical (sorted) order (empty if no
        frame was fused)."""
        if self.frames == 0:
            return o3d.geometry.TriangleMesh()
        return canonical_mesh(
            self.grid.extract_triangle_mesh(self.weight_threshold).to_legacy())
