"""Rotated copies of a registration pair: more trials from one real pair.

The KPConv backbone is not rotation invariant, so whether a pair registers in the one
orientation it was scanned in says little; rotating the source about its centroid (and
composing the ground truth with the same motion) gives more trials on the same geometry."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from o3d_geotr.registration.orientations import apply_motion, motions_about_centroid

from .pairs import transformation_rmse

__all__ = ["motions_about_centroid", "rotated_pair_errors"]


def rotated_pair_errors(register: Callable[[np.ndarray, np.ndarray], np.ndarray],
                        source: np.ndarray, target: np.ndarray, ground_truth: np.ndarray,
                        information: np.ndarray, motions: list[np.ndarray]) -> np.ndarray:
    """RMSE (3DMatch gt.info) of `register(moved_source, target)` -> 4x4 for each motion
    applied to the source; the estimate is composed with the motion before comparing."""
    errors = []
    for motion in motions:
        moved = apply_motion(source, motion)
        errors.append(transformation_rmse(register(moved, target) @ motion, ground_truth,
                                          information))
    return np.array(errors)
