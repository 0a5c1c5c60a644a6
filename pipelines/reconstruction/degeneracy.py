"""Degenerate odometry: motion directions that the depth geometry does not constrain.

A view of one plain wall constrains only 3 of the 6 motion directions (the distance to the
wall and the two tilts); sliding along it or turning about its normal leaves every depth
residual unchanged. RGB-D odometry there was off by 2-9 cm per frame (true motion: ~2.5 cm
per frame; measured on the synthetic generator's held-out sequences, where it bent whole
fragments by up to 0.65 m).
The fix (Zhang, Kaess & Singh 2016, "On degeneracy of optimization-based state estimation
problems": solution remapping) keeps the estimate in the well-constrained directions and
takes the initial motion in the others. The constraint strength of each direction is an
eigenvalue of the point-to-plane information matrix per correspondence, J = [q x n, n] for
target point q with normal n: the mean squared residual (m^2) a unit motion along that
direction causes (a metre of translation; a radian of rotation, lever arms in metres).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .information import point_to_plane_hessian

# A view counts as degenerate when at least this many directions are weak: a plain wall
# leaves 2-3. A single weak direction is common where colour still pins the motion down
# (held-out synthetic scans: such odometry results were within 1-18 mm, such keyframe loop
# closures of the demo scan within 2.4 cm on average, and dropping them bent its last
# fragment by 8 cm), while with 2 or more weak directions odometry was off by 2.4-6.6 cm on
# average and loop closures by 0.2-2 m.
MIN_WEAK_DIRECTIONS = 2


def point_to_plane_information(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                               transformation: np.ndarray, max_distance: float) -> np.ndarray:
    """6x6 point-to-plane information (rotation first, then translation) of `source` moved by
    `transformation` against `target` (with normals), averaged over the correspondences
    within `max_distance`; zeros when there are none."""
    hessian, matched = point_to_plane_hessian(source, target, transformation, max_distance)
    return hessian / max(matched, 1)


def weak_directions(information: np.ndarray, min_eigenvalue: float) -> np.ndarray:
    """Orthonormal columns spanning the motion directions with information below
    `min_eigenvalue` (6 x k); k = 0 when fewer than MIN_WEAK_DIRECTIONS are (not degenerate)."""
    eigenvalues, eigenvectors = np.linalg.eigh(information)
    weak = eigenvectors[:, eigenvalues < min_eigenvalue]
    return weak if weak.shape[1] >= MIN_WEAK_DIRECTIONS else weak[:, :0]


def keep_initial_in_weak_directions(transformation: np.ndarray, initial: np.ndarray,
                                    weak: np.ndarray) -> np.ndarray:
    """`transformation` with its motion relative to `initial` (left increment: rotation
    vector, translation) projected off the `weak` directions, so there it equals `initial`."""
    rotation = transformation[:3, :3] @ initial[:3, :3].T
    increment = np.concatenate([Rotation.from_matrix(rotation).as_rotvec(),
                                transformation[:3, 3] - rotation @ initial[:3, 3]])
    increment -= weak @ (weak.T @ increment)
    result = np.identity(4)
    result[:3, :3] = Rotation.from_rotvec(increment[:3]).as_matrix()
    result[:3, 3] = increment[3:]
    return result @ initial
