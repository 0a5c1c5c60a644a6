"""Degenerate odometry: motion directions that the depth geometry does not constrain.

A view of one plain wall constrains only 3 of the 6 motion directions (the distance to the
wall and the two tilts): sliding along it or turning about its normal leaves every depth
residual unchanged, so odometry there slides. The strength of a direction is an eigenvalue of
the point-to-plane information per correspondence, J = [q x n, n] for target point q with
normal n: the mean squared residual (m^2) a unit motion along it causes (a metre of
translation; a radian of rotation, lever arms in metres). Below a threshold a direction is
weak. In a degenerate view (`is_degenerate`) a result takes the initial motion along its weak
directions (solution remapping: Zhang, Kaess & Singh 2016, "On degeneracy of
optimization-based state estimation problems"). Every odometry edge keeps only a share of its
information along its weak directions, so that in the pose graph the edges that do see the
motion decide it: Open3D's RGB-D odometry information claims to know a slide along a wall as
well as the distance to it. `odometry.py` applies these rules. Figures: docs/design.md,
"Degenerate odometry".
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .information import point_to_plane_hessian
from .motions import twist_motion

# A view counts as degenerate -- a consecutive-frame result takes the initial motion in its
# weak directions -- when at least this many directions are weak: a plain wall leaves 2-3,
# while with a single weak direction colour usually still pins the motion down
# (docs/design.md, "Degenerate odometry").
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
    `min_eigenvalue` (6 x k, k >= 0)."""
    eigenvalues, eigenvectors = np.linalg.eigh(information)
    return eigenvectors[:, eigenvalues < min_eigenvalue]


def is_degenerate(weak: np.ndarray) -> bool:
    """Whether a view with these weak directions (6 x k) leaves its motion unverifiable."""
    return weak.shape[1] >= MIN_WEAK_DIRECTIONS


def down_weight_weak_directions(information: np.ndarray, weak: np.ndarray,
                                share: float) -> np.ndarray:
    """`information` (6x6, the same motion coordinates as `weak`) keeping `share` of itself
    along the `weak` directions: S I S with S = 1 - (1 - sqrt(share)) W W^T, so that
    v^T I' v = share * v^T I v for v in the weak span and I' = I on its complement."""
    scale = np.identity(6) - (1.0 - np.sqrt(share)) * (weak @ weak.T)
    return scale @ information @ scale


def keep_initial_in_weak_directions(transformation: np.ndarray, initial: np.ndarray,
                                    weak: np.ndarray) -> np.ndarray:
    """`transformation` with its motion relative to `initial` (left increment: rotation
    vector, translation) projected off the `weak` directions, so there it equals `initial`."""
    rotation = transformation[:3, :3] @ initial[:3, :3].T
    increment = np.concatenate([Rotation.from_matrix(rotation).as_rotvec(),
                                transformation[:3, 3] - rotation @ initial[:3, 3]])
    increment -= weak @ (weak.T @ increment)
    return twist_motion(increment) @ initial
