"""Multi-scale ICP (coloured where both clouds have colour) and its information matrix
(point-to-plane, `information.py`)."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from o3d_geotr.baselines import downsample_with_normals

from .information import edge_information
from .numerics import quantize_information, quantize_transform

reg = o3d.pipelines.registration
LAMBDA_GEOMETRIC = 0.968  # Open3D reconstruction system's coloured-ICP weight


def _icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, distance: float,
         init: np.ndarray, method: str, criteria: reg.ICPConvergenceCriteria) -> np.ndarray:
    """One ICP run of `method` ("color", "point_to_plane", "point_to_point")."""
    if method == "color":
        estimation = reg.TransformationEstimationForColoredICP(lambda_geometric=LAMBDA_GEOMETRIC)
        return reg.registration_colored_icp(source, target, distance, init, estimation,
                                            criteria).transformation
    estimation = (reg.TransformationEstimationPointToPlane() if method == "point_to_plane"
                  else reg.TransformationEstimationPointToPoint())
    return reg.registration_icp(source, target, distance, init, estimation,
                                criteria).transformation


def multiscale_icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                   voxel_sizes: list[float], max_iterations: list[int], init: np.ndarray,
                   method: str = "color") -> tuple[np.ndarray, np.ndarray, bool]:
    """Refine `init` (source -> target) coarse to fine.

    At each scale both clouds are voxel-downsampled, normals estimated (radius 2 voxels) and
    ICP run with a 1.4-voxel correspondence distance, as Open3D's reconstruction system.
    `method` "color" falls back to point-to-plane when a cloud has no colours.
    Guard: if ICP loses all correspondences, or the result fits worse than `init` at the
    finest scale (lower fitness, or equal fitness and higher RMSE), ICP has diverged and
    `init` is kept.
    Returns (transformation, information at the finest scale, kept_initial).
    """
    if method == "color" and not (source.has_colors() and target.has_colors()):
        method = "point_to_plane"
    init = np.asarray(init, dtype=float)
    transformation, lost = init, False
    for voxel, iterations in zip(voxel_sizes, max_iterations):
        distance = 1.4 * voxel
        src, tgt = downsample_with_normals(source, voxel), downsample_with_normals(target, voxel)
        criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                              max_iteration=iterations)
        try:
            transformation = _icp(src, tgt, distance, transformation, method, criteria)
        except RuntimeError:  # Open3D: "No correspondences found" -- ICP has lost the pair
            lost = True
            break
    before = reg.evaluate_registration(src, tgt, distance, init)
    after = reg.evaluate_registration(src, tgt, distance, transformation)
    kept_initial = lost or (after.fitness, -after.inlier_rmse) < (before.fitness,
                                                                   -before.inlier_rmse)
    if kept_initial:
        transformation = init
    information, _ = edge_information(src, tgt, transformation, distance)
    return quantize_transform(transformation), quantize_information(information), kept_initial
