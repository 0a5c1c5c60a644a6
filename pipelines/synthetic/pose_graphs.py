"""Random pose graphs with known structure, for checking and timing pose-graph solvers."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import open3d as o3d

from ..reconstruction.motions import twist_motion

reg = o3d.pipelines.registration


def random_motion(rng: np.random.Generator, scale: float) -> np.ndarray:
    """A 4x4 rigid motion: rotation vector and translation each N(0, scale) per axis."""
    return twist_motion(rng.normal(0, scale, 6))


def random_trajectory(rng: np.random.Generator, nodes: int, step: float) -> list[np.ndarray]:
    """Poses of a random walk from the identity, each step `random_motion(step)`."""
    poses = [np.identity(4)]
    for _ in range(nodes - 1):
        poses.append(poses[-1] @ random_motion(rng, step))
    return poses


def noisy_pose_graph(rng: np.random.Generator, truth: Sequence[np.ndarray],
                     pairs: Sequence[tuple[int, int]], edge_noise: float, node_noise: float,
                     min_information: float) -> reg.PoseGraph:
    """Certain edges between `pairs` of the `truth` poses, each `random_motion(edge_noise)`
    off, with random positive-definite information (at least `min_information` x identity);
    nodes started `random_motion(node_noise)` off, node 0 at its true pose."""
    graph = reg.PoseGraph()
    for i, pose in enumerate(truth):
        graph.nodes.append(reg.PoseGraphNode(random_motion(rng, node_noise) @ pose if i
                                             else pose))
    for s, t in pairs:
        factor = rng.normal(size=(6, 6))
        information = factor @ factor.T + min_information * np.identity(6)
        measured = random_motion(rng, edge_noise) @ np.linalg.inv(truth[t]) @ truth[s]
        graph.edges.append(reg.PoseGraphEdge(s, t, measured, information, uncertain=False))
    return graph
