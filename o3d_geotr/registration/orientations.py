"""Orientation ensembles: register rotated copies of the source and keep the best answer.

The KPConv backbone is not rotation invariant: whether a pair registers depends on how the
source happens to be oriented (on held-out synthetic pairs each single orientation registers
~80 %, but different pairs fail in different orientations). Running the network on a few
rotated copies of the source and keeping the estimate that the most correspondences of all
passes agree with recovers most of those failures, at one network pass per orientation."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def motions_about_centroid(points: np.ndarray, count: int, seed: int) -> list[np.ndarray]:
    """The identity, then `count` random rigid motions (4x4) that rotate `points` about
    their centroid, uniform over rotations, seeded."""
    centroid = np.asarray(points, np.float64).mean(0)
    motions = [np.eye(4)]
    for rotation in Rotation.random(count, random_state=seed).as_matrix():
        motion = np.eye(4)
        motion[:3, :3] = rotation
        motion[:3, 3] = centroid - rotation @ centroid
        motions.append(motion)
    return motions


def apply_motion(points: np.ndarray, motion: np.ndarray) -> np.ndarray:
    return points @ motion[:3, :3].T + motion[:3, 3]


def pooled_inlier_counts(transforms: list[np.ndarray], source_points: np.ndarray,
                         target_points: np.ndarray, radius: float) -> np.ndarray:
    """For each source -> target transform, how many of the pooled correspondences
    (source_points[i] <-> target_points[i]) it maps within `radius`."""
    return np.array([int((np.linalg.norm(apply_motion(source_points, t) - target_points, axis=1)
                          < radius).sum()) for t in transforms])
