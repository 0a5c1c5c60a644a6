"""Photometric residual of a frame-to-frame motion: the referee between RGB-D odometry and ICP.

Depth ICP (geometry only) and hybrid RGB-D odometry (colour + geometry) can each slide where
their own term is flat: ICP along plain walls that leave one motion weakly held, odometry on
quantised depth of large walls. Where they disagree, the intensity images judge them: each
source pixel with depth is moved by the candidate motion into the target image, and the mean
absolute intensity difference over the pixels that land on target depth within
`depth_diff_max` (Open3D's correspondence rule for odometry) is the candidate's residual.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

# Every STRIDE-th pixel in each direction: ~19k of a 640x480 frame, ~10 ms per residual.
STRIDE = 4


def photometric_residual(source: o3d.geometry.RGBDImage, target: o3d.geometry.RGBDImage,
                         intrinsic: o3d.camera.PinholeCameraIntrinsic,
                         transformation: np.ndarray, depth_diff_max: float) -> float:
    """Mean absolute intensity difference of `source` pixels moved by `transformation`
    (source camera -> target camera) onto `target`; inf if no pixel corresponds.

    Both images as `read_rgbd_image` makes them: intensity in [0, 1], depth in metres with 0
    where invalid or beyond depth_max."""
    source_depth = np.asarray(source.depth)
    target_depth = np.asarray(target.depth)
    height, width = source_depth.shape
    fx, fy = intrinsic.get_focal_length()
    cx, cy = intrinsic.get_principal_point()
    rows, cols = np.mgrid[0:height:STRIDE, 0:width:STRIDE]
    depth = source_depth[rows, cols]
    valid = depth > 0
    rows, cols, depth = rows[valid], cols[valid], depth[valid]
    points = np.stack([(cols - cx) * depth / fx, (rows - cy) * depth / fy, depth], axis=1)
    moved = points @ np.asarray(transformation)[:3, :3].T + np.asarray(transformation)[:3, 3]
    in_front = moved[:, 2] > 0
    z = np.where(in_front, moved[:, 2], 1.0)
    u = np.round(moved[:, 0] * fx / z + cx).astype(np.int64)
    v = np.round(moved[:, 1] * fy / z + cy).astype(np.int64)
    inside = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v = np.where(inside, u, 0), np.where(inside, v, 0)
    target_z = target_depth[v, u]
    matched = inside & (target_z > 0) & (np.abs(target_z - moved[:, 2]) < depth_diff_max)
    if not matched.any():
        return float("inf")
    source_intensity = np.asarray(source.color)[rows[matched], cols[matched]]
    target_intensity = np.asarray(target.color)[v[matched], u[matched]]
    return float(np.abs(target_intensity - source_intensity).mean())
