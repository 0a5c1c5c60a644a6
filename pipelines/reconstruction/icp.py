"""Multi-scale ICP (coloured where both clouds have colour) and its information matrix
(point-to-plane, `information.py`).

Divergence guard: ICP's result replaces `init` unless it fits worse by the truncated
quadratic cost ICP minimises -- mean over source points of min(d, tau)^2, tau the finest
correspondence distance -- and lies farther from `init` than CONVERGED_VOXELS finest voxels.
That one number weighs inlier share and residual together, so a result that gives up a little
fitness for a much lower residual counts as converged; and ICP that ends within a voxel of
its start has converged there, whatever the last digits of its cost say, so its
result does not depend on which nearby start it was given (docs/design.md, "ICP divergence
guard").
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from o3d_geotr.baselines import downsample_with_normals

from .information import INFORMATION_RULE, edge_information
from .motions import deviation
from .numerics import quantize_information, quantize_transform

reg = o3d.pipelines.registration
LAMBDA_GEOMETRIC = 0.968  # Open3D reconstruction system's coloured-ICP weight
# A result within this many finest voxels of its start (`motions.deviation` at the source's
# centroid) has converged, not diverged: its cost may end a hair above the start's, as the
# correspondences are found anew at each iteration.
CONVERGED_VOXELS = 1.0
# The rules behind every `multiscale_icp` result (its information matrix, its divergence
# guard): part of the cache key of each cached one.
ICP_RULES = {"information": INFORMATION_RULE,
             "guard": f"truncated-quadratic-cost, converged within {CONVERGED_VOXELS} voxels"}


def truncated_cost(evaluation: reg.RegistrationResult, distance: float) -> float:
    """Mean over source points of min(d, distance)^2, from an `evaluate_registration` at
    `distance`: inliers contribute their squared residual, the rest distance^2."""
    fitness = evaluation.fitness
    return fitness * evaluation.inlier_rmse ** 2 + (1.0 - fitness) * distance ** 2


def icp_diverged(before: float, after: float, moved: float, finest_voxel: float) -> bool:
    """Whether ICP diverged: its result has a higher `truncated_cost` (`after`) than its
    start (`before`) and lies farther than CONVERGED_VOXELS finest voxels (`moved`, metres
    by `motions.deviation`) from it."""
    return after > before and moved > CONVERGED_VOXELS * finest_voxel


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
    Guard: if ICP loses all correspondences, or the result has a higher `truncated_cost`
    than `init` at the finest scale and lies more than CONVERGED_VOXELS finest voxels from it,
    ICP has diverged and `init` is kept.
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
    moved = deviation(transformation, init, np.asarray(source.get_center()))
    kept_initial = lost or icp_diverged(truncated_cost(before, distance),
                                        truncated_cost(after, distance), moved, voxel_sizes[-1])
    if kept_initial:
        transformation = init
    information, _ = edge_information(src, tgt, transformation, distance)
    return quantize_transform(transformation), quantize_information(information), kept_initial
