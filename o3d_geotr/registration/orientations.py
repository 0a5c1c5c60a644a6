"""Orientation ensembles: register rotated copies of the source and keep the best answer.

The KPConv backbone is not rotation invariant: whether a pair registers depends on how the
source happens to be oriented (on held-out synthetic pairs each single orientation registers
~80 %, but different pairs fail in different orientations). Running the network on a few
rotated copies of the source and keeping the estimate that puts most of the source onto the
target (the check LGR's verified choice makes, `verification`) recovers most of those
failures, at one network pass per orientation. Passes can stop at the first answer that
puts enough of the source onto the target, so that pairs the first pass registers cost one.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from .verification import even_sample, near_shares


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


def overlap_shares(transforms: list[np.ndarray], source_points: np.ndarray,
                   target_points: np.ndarray, radius: float, count: int) -> np.ndarray:
    """For each source -> target transform, the share of `count` evenly spread source points
    (`verification.even_sample`) that it moves within `radius` of a target point."""
    sample = even_sample(torch.from_numpy(np.asarray(source_points, np.float32)), count)
    return near_shares(torch.from_numpy(np.asarray(target_points, np.float32)), sample,
                       torch.from_numpy(np.stack(transforms).astype(np.float32)), radius)
