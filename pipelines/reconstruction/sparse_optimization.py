"""Sparse Levenberg-Marquardt for pose graphs whose edges are all certain.

Open3D's `global_optimization` builds the 6N x 6N normal equations as a dense matrix: on
this 2-core machine 1000 frames take ~7 s and 1.2 GB, 2000 frames 34 s and 4.6 GB, so a
frame-level graph of a real room scan (2000-3000 frames) is out of reach. Each edge touches
two nodes, so the matrix is block-sparse; here it is assembled and factorised as such
(scipy's sparse LU), minimising Open3D's own objective, sum over edges of r^T Omega r with
r the linearised X^-1 T_t^-1 T_s (`edge_residuals`), so the optimum is Open3D's
(`tests/test_sparse_optimization.py` checks both on random graphs). No line processes:
graphs with uncertain edges stay with Open3D's solver (`optimization.py`).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import scipy.sparse
import scipy.sparse.linalg

from .motions import twist_motion
from .numerics import quantize_transform

reg = o3d.pipelines.registration

# The six generators of a left motion, rotation about x, y, z then translation along them
# (Open3D's twist order): d/dxi_k exp(xi) = GENERATORS[k] at xi = 0.
GENERATORS = np.zeros((6, 4, 4))
for _axis, (_row, _col) in enumerate([(1, 2), (2, 0), (0, 1)]):
    GENERATORS[_axis, _row, _col], GENERATORS[_axis, _col, _row] = -1.0, 1.0
    GENERATORS[3 + _axis, _axis, 3] = 1.0
# Smallest diagonal entry the damping scales (see the LM step).
DIAGONAL_FLOOR = 1e-9


def linearized(matrices: np.ndarray) -> np.ndarray:
    """Open3D's 6-vector of near-identity 4x4 matrices (..., 4, 4): the antisymmetric part
    of the rotation block as (x, y, z), then the translation."""
    m = matrices
    rotation = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                         m[..., 1, 0] - m[..., 0, 1]], axis=-1) / 2.0
    return np.concatenate([rotation, m[..., :3, 3]], axis=-1)


def edge_residuals(poses: np.ndarray, sources: np.ndarray, targets: np.ndarray,
                   inverse_transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per edge, the residual linearised(X^-1 T_t^-1 T_s) (E, 6) and its Jacobian (E, 6, 6)
    with respect to a left motion of the source pose; that of the target is its negative."""
    left = inverse_transforms @ np.linalg.inv(poses[targets])
    right = poses[sources]
    residuals = linearized(left @ right)
    moved = (left[:, None] @ GENERATORS[None]) @ right[:, None]
    return residuals, np.swapaxes(linearized(moved), 1, 2)


def _normal_equations(poses: np.ndarray, sources: np.ndarray, targets: np.ndarray,
                      inverse_transforms: np.ndarray, information: np.ndarray
                      ) -> tuple[float, scipy.sparse.csc_matrix, np.ndarray]:
    """Cost, sparse J^T Omega J (6N x 6N) and gradient J^T Omega r."""
    residuals, jacobians = edge_residuals(poses, sources, targets, inverse_transforms)
    weighted = information @ residuals[..., None]
    cost = float(np.sum(residuals[..., None] * weighted))
    blocks = np.swapaxes(jacobians, 1, 2) @ information @ jacobians
    gradient_blocks = (np.swapaxes(jacobians, 1, 2) @ weighted)[..., 0]
    size = 6 * len(poses)
    gradient = np.zeros(size)
    np.add.at(gradient.reshape(-1, 6), sources, gradient_blocks)
    np.add.at(gradient.reshape(-1, 6), targets, -gradient_blocks)
    index = np.arange(6)
    rows, cols, data = [], [], []
    for a, b, sign in ((sources, sources, 1.0), (targets, targets, 1.0),
                       (sources, targets, -1.0), (targets, sources, -1.0)):
        rows.append((6 * a[:, None, None] + index[None, :, None]).repeat(6, 2))
        cols.append((6 * b[:, None, None] + index[None, None, :]).repeat(6, 1))
        data.append(sign * blocks)
    hessian = scipy.sparse.coo_matrix(
        (np.concatenate(data).ravel(), (np.concatenate(rows).ravel(),
                                        np.concatenate(cols).ravel())), shape=(size, size))
    return cost, hessian.tocsc(), gradient


def _edge_arrays(pose_graph: reg.PoseGraph) -> tuple[np.ndarray, ...]:
    edges = list(pose_graph.edges)
    if any(edge.uncertain for edge in edges):
        raise ValueError("optimize_pose_graph_sparse handles certain edges only (no line "
                         "processes); optimise graphs with loop-closure edges with "
                         "optimization.optimize_pose_graph")
    sources = np.array([edge.source_node_id for edge in edges], dtype=np.int64)
    targets = np.array([edge.target_node_id for edge in edges], dtype=np.int64)
    inverse = np.linalg.inv(np.array([np.asarray(edge.transformation) for edge in edges]))
    information = np.array([np.asarray(edge.information) for edge in edges])
    return sources, targets, inverse, information


def optimize_pose_graph_sparse(pose_graph: reg.PoseGraph, reference_node: int = 0,
                               max_iterations: int = 100, step_tolerance: float = 1e-10
                               ) -> reg.PoseGraph:
    """An optimised copy of `pose_graph` (all edges certain), `reference_node` fixed: sparse
    Levenberg-Marquardt on Open3D's objective, stopped when no node moves by more than
    `step_tolerance` (radians / metres) or after `max_iterations` steps."""
    if not 0 <= reference_node < len(pose_graph.nodes):
        raise ValueError(f"reference_node {reference_node} is not a node of the "
                         f"{len(pose_graph.nodes)}-node pose graph")
    if len(pose_graph.edges) == 0 or len(pose_graph.nodes) < 2:
        return reg.PoseGraph(pose_graph)
    sources, targets, inverse, information = _edge_arrays(pose_graph)
    poses = np.array([np.asarray(node.pose) for node in pose_graph.nodes])
    free = np.ones(6 * len(poses), dtype=bool)
    free[6 * reference_node:6 * reference_node + 6] = False
    def linearised_at(at: np.ndarray) -> tuple[float, scipy.sparse.csc_matrix, np.ndarray]:
        """Cost, and the normal equations without the reference node's rows and columns."""
        cost, hessian, gradient = _normal_equations(at, sources, targets, inverse, information)
        return cost, hessian[free][:, free], gradient[free]
    cost, hessian, gradient = linearised_at(poses)
    damping, growth = 1e-4, 2.0
    for _ in range(max_iterations):
        # The floor keeps nodes without edges (a zero block) solvable: their step is 0.
        damped = hessian + damping * scipy.sparse.diags(np.maximum(hessian.diagonal(),
                                                                   DIAGONAL_FLOOR))
        step = np.zeros(len(free))
        step[free] = scipy.sparse.linalg.spsolve(damped.tocsc(), -gradient)
        twists = step.reshape(-1, 6)
        candidate = twist_motion(twists) @ poses
        new_cost, new_hessian, new_gradient = linearised_at(candidate)
        predicted = -(step[free] @ gradient) - 0.5 * step[free] @ (hessian @ step[free])
        if new_cost < cost:
            gain = (cost - new_cost) / max(predicted, np.finfo(float).tiny)
            damping *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
            growth = 2.0
            poses, cost, hessian, gradient = candidate, new_cost, new_hessian, new_gradient
        else:
            damping *= growth
            growth *= 2.0
        if np.abs(twists).max() < step_tolerance:
            break
    optimized = reg.PoseGraph(pose_graph)
    for node, pose in zip(optimized.nodes, poses):
        node.pose = quantize_transform(pose)
    return optimized
