"""Rotated copies of a registration pair: more trials from one real pair.

The KPConv backbone is not rotation invariant, so whether a pair registers in the one
orientation it was scanned in says little; rotating the source about its centroid (and
composing the ground truth with the same motion) gives more trials on the same geometry."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from .pairs import transformation_rmse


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


def rotated_pair_errors(register: Callable[[np.ndarray, np.ndarray], np.ndarray],
                        source: np.ndarray, target: np.ndarray, ground_truth: np.ndarray,
                        information: np.ndarray, motions: list[np.ndarray]) -> np.ndarray:
    """RMSE (3DMatch gt.info) of `register(moved_source, target)` -> 4x4 for each motion
    applied to the source; the estimate is composed with the motion before comparing."""
    errors = []
    for motion in motions:
        moved = source @ motion[:3, :3].T + motion[:3, 3]
        errors.append(transformation_rmse(register(moved, target) @ motion, ground_truth,
                                          information))
    return np.array(errors)
