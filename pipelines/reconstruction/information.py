"""Information of an aligned pair: the point-to-plane Hessian, for pose-graph edges.

Open3D's `get_information_matrix_from_point_clouds` is point-to-point information: every
correspondence pins all three translations, so an ICP edge between two views of a plain wall
claims to know the slide along the wall as well as the distance to it, and the pose graph
trusts that slide. ICP aligns by the point-to-plane residual n . (R p + t - q); its Hessian
sum J^T J, J = [q x n, n] per correspondence (target point q, normal n; rotation first, as
Open3D), is small exactly along such slides, so with it the other edges decide them
(docs/design.md, "Point-to-plane information").

That Hessian is of a motion applied in the target's coordinates. Open3D's pose graph
measures an edge's residual in the source's coordinates instead (the linearised
T^-1 X_t^-1 X_s, checked in tests/test_information.py), so the Hessian re-expressed there,
Ad(T)^T H Ad(T) (`pose_graph_information`), is what its optimiser should weigh. Open3D's
reconstruction system passes H itself: harmless between nearby frames, not between
fragments metres apart. Stored pose graphs hold H. An RGB-D sequence's fragment-level pose
graphs are optimised with H, as Open3D does; the "fragments" stage's fragment optimisation,
the frame-level graph (`frame_level/graph.py`) and a fragment folder's pose graphs, whose
fragments lie in arbitrary frames, weigh the re-expressed Hessian (docs/design.md,
"Information in the pose graph's convention").
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

# Part of the cache key of every cached result that holds an information matrix (cached:
# the target-side Hessian; `pose_graph_information` is applied where an edge is made).
INFORMATION_RULE = "point-to-plane"


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x: the cross-product matrix, skew(a) @ b == np.cross(a, b)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def adjoint(pose: np.ndarray) -> np.ndarray:
    """Adjoint of a rigid transform for twists ordered (rotation, translation), as Open3D:
    pose @ exp(xi) @ pose^-1 == exp(adjoint(pose) @ xi)."""
    rotation, translation = pose[:3, :3], pose[:3, 3]
    result = np.zeros((6, 6))
    result[:3, :3] = result[3:, 3:] = rotation
    result[3:, :3] = skew(translation) @ rotation
    return result


def pose_graph_information(hessian: np.ndarray, transformation: np.ndarray) -> np.ndarray:
    """The information of an Open3D pose-graph edge source -> target (`transformation`)
    from the Hessian of a motion in the target's coordinates (module docstring)."""
    ad = adjoint(np.asarray(transformation))
    return ad.T @ np.asarray(hessian) @ ad


def point_to_plane_terms(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                         transformation: np.ndarray, max_distance: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The point-to-plane Jacobians J = [q x n, n] (M, 6) of the source points, moved by
    `transformation`, that have a target point (with normal) within `max_distance`, and
    those points' distances (M,) to it."""
    moved = np.asarray(source.points) @ transformation[:3, :3].T + transformation[:3, 3]
    target_points = np.asarray(target.points)
    if len(moved) == 0 or len(target_points) == 0:
        return np.zeros((0, 6)), np.zeros(0)
    distance, index = cKDTree(target_points).query(moved, distance_upper_bound=max_distance)
    matched = np.isfinite(distance)
    normals = np.asarray(target.normals)[index[matched]]
    return np.hstack([np.cross(target_points[index[matched]], normals), normals]), distance[matched]


def point_to_plane_hessian(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                           transformation: np.ndarray, max_distance: float
                           ) -> tuple[np.ndarray, int]:
    """Sum of J^T J (6x6) over the source points, moved by `transformation`, that have a
    target point (with normal) within `max_distance`; and how many such points there are."""
    jacobian, _ = point_to_plane_terms(source, target, transformation, max_distance)
    return jacobian.T @ jacobian, len(jacobian)


def with_prior(hessian: np.ndarray) -> np.ndarray:
    """An edge's information from its point-to-plane Hessian: plus the identity, a weak prior
    so that directions no correspondence constrains are not singular."""
    return hessian + np.identity(6)


def edge_information(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                     transformation: np.ndarray, max_distance: float) -> tuple[np.ndarray, int]:
    """Pose-graph information of the edge source -> target (`with_prior` of the point-to-plane
    Hessian) and the number of correspondences."""
    hessian, matched = point_to_plane_hessian(source, target, transformation, max_distance)
    return with_prior(hessian), matched
