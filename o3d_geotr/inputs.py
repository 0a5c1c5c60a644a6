"""Turning what users pass (Open3D clouds, tensor clouds, arrays) into clean float arrays.

Every problem is a `ValueError` that names the argument, what is wrong and how to fix it.
"""
from __future__ import annotations

import warnings

import numpy as np
import open3d as o3d

# Extent (bounding-box diagonal) beyond which a cloud is taken to be in the wrong units,
# in multiples of the model's voxel size (3DMatch: 0.025 m -> 50 m).
UNIT_WARNING_EXTENT_VOXELS = 2000


def as_points(cloud, name: str) -> np.ndarray:
    """(N, 3) float64 coordinates of an Open3D legacy / tensor point cloud or an array."""
    if isinstance(cloud, o3d.geometry.PointCloud):
        points = np.asarray(cloud.points)
    elif isinstance(cloud, o3d.t.geometry.PointCloud):
        if "positions" not in cloud.point:
            raise ValueError(f"{name}: the tensor point cloud has no 'positions' attribute")
        points = cloud.point.positions.cpu().numpy()
    elif isinstance(cloud, (np.ndarray, list, tuple)):
        try:
            points = np.asarray(cloud)
        except ValueError as err:
            raise ValueError(f"{name}: cannot read as an (N, 3) array ({err})") from None
    else:
        raise ValueError(f"{name}: expected open3d.geometry.PointCloud, open3d.t.geometry.PointCloud "
                         f"or an (N, 3) numpy array, got {type(cloud).__name__}")
    if points.dtype.kind not in "fiu":
        raise ValueError(f"{name}: coordinates must be numbers, got dtype {points.dtype}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of xyz coordinates, got shape "
                         f"{points.shape}")
    return points.astype(np.float64, copy=False)


def drop_non_finite(points: np.ndarray, name: str, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Remove rows with NaN/inf (warning); returns (points, kept row indices)."""
    finite = np.isfinite(points).all(axis=1)
    kept = np.nonzero(finite)[0]
    if len(kept) < len(points):
        if len(kept) < min_points:
            raise ValueError(f"{name}: only {len(kept)} of {len(points)} points have finite "
                             f"coordinates (NaN/inf elsewhere); at least {min_points} are needed")
        warnings.warn(f"{name}: dropped {len(points) - len(kept)} points with NaN/inf coordinates",
                      stacklevel=3)
    return points[kept], kept


def check_not_empty(points: np.ndarray, name: str, min_points: int) -> None:
    if len(points) < min_points:
        what = "is empty" if len(points) == 0 else f"has only {len(points)} points"
        raise ValueError(f"{name} {what}; registration needs at least {min_points} points")


def warn_if_wrong_units(points: np.ndarray, name: str, voxel_size: float) -> None:
    """Warn when a cloud is far larger than what a model at this voxel size was trained on."""
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0
    if extent > UNIT_WARNING_EXTENT_VOXELS * voxel_size:
        warnings.warn(
            f"{name} spans {extent:.4g} units, over {UNIT_WARNING_EXTENT_VOXELS} x the model's "
            f"{voxel_size} voxel: it looks like millimetres or another unit than the model's "
            f"metres; pass scale=0.001 (millimetres) or the factor to metres", stacklevel=3)


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Open3D voxel-mean downsampling (the 3DMatch / PREDATOR pre-processing)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pcd.voxel_down_sample(voxel_size).points)


def limit_points(points: np.ndarray, max_points: int | None, seed: int) -> np.ndarray:
    """A seeded random subset of at most `max_points` rows (row order kept)."""
    if max_points is None or len(points) <= max_points:
        return points
    rng = np.random.default_rng(seed)
    return points[np.sort(rng.choice(len(points), max_points, replace=False))]
