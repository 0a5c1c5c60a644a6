"""Rotation and translation errors of an estimated rigid motion against the truth (numpy
only, so that the reconstruction stages that check motions need nothing else of the
evaluation)."""
from __future__ import annotations

import numpy as np


def rotation_error_degrees(estimate: np.ndarray, ground_truth: np.ndarray) -> float:
    """Angle of M = R_gt^T R_est in degrees: atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2), the
    arccos of the cosine alone without its loss near 0 (float32-rounded rotations, not
    orthonormal to ~1e-7, measured up to 0.045 degrees against themselves)."""
    relative = ground_truth[:3, :3].T @ estimate[:3, :3]
    skew = relative - relative.T
    sine = np.linalg.norm([skew[2, 1], skew[0, 2], skew[1, 0]]) / 2
    return float(np.degrees(np.arctan2(sine, (np.trace(relative) - 1) / 2)))


def translation_error(estimate: np.ndarray, ground_truth: np.ndarray) -> float:
    """Distance between the translations, metres."""
    return float(np.linalg.norm(estimate[:3, 3] - ground_truth[:3, 3]))
