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

Every weak direction, also a single one, is down-weighted in an odometry edge's information
matrix (`down_weight_weak_directions`), and a keyframe loop closure with a weak direction is
dropped (`odometry.py`). Open3D's RGB-D odometry information is point-to-point: it
claims to know a slide along a plain wall as well as the distance to it, so in the fragment
pose graph a keyframe loop closure that slid along such a wall outvotes the odometry chain,
and a degenerate odometry edge holds on to its motion prior against the loop closures that
do see the slide. Held-out synthetic sequences (BENCHMARKS.md, session 16): on multi_room
fragment 3 three loop closures were 45 mm off, 42-44 mm of it along their one weak direction,
and bent the fragment from 1.4 mm (odometry chain alone) to 6.9 mm; down-weighted, 0.8 mm.
The share kept (`odometry_weak_information_share`): per-fragment error of the optimised
fragment pose graph (held-out room 0, l_shape 6, multi_room 3 and 4; mm) for shares 1 (none
taken), 0.01 (default), 0.001, 0.0001: 0.85 / 7.30 / 6.93 / 3.21, 0.86 / 6.11 / 0.84 / 2.97,
0.86 / 6.03 / 1.34 / 3.18, 0.86 / 6.08 / 5.72 / 4.43 (nearly singular graphs). Not a win
everywhere: multi_room fragment 5, whose wrong loop closures err along their second weakest
direction, rose from 3.6 to 7.9 mm. Dropping every keyframe loop closure with a weak
direction (session 17) takes those away too: over all 20 fragments of the held-out
multi_room and l_shape sequences the RMS of the fragments' own errors fell from 2.86 to
1.30 mm and from 3.00 to 2.43 mm; 14 fragments better, 4 equal, 2 worse (multi_room 4 by
0.27 mm, l_shape 4 by 0.01 mm); the demo's 5 fragments stay at 0.76 mm. Not a win on the
third sequence (room, checked after the rule was fixed): 7 fragments better by <= 0.12 mm,
fragment 6 worse, 3.0 -> 5.2 mm, and its multiway ATE rose 22 % for every back-end.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .information import point_to_plane_hessian
from .motions import twist_motion

# A view counts as degenerate -- a consecutive-frame result takes the initial motion in its
# weak directions -- when at least this many directions are weak: a plain wall leaves 2-3. A
# single weak direction is common where colour still pins the motion down (held-out
# synthetic scans: such odometry results were within 1-18 mm), while with 2 or more weak
# directions odometry was off by 2.4-6.6 cm on average.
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
