"""Rigid motions: from twists (the one construction the solvers, the degeneracy rule and the
synthetic pose graphs share), and how far apart two of them move a fragment."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..evaluation.motion_errors import rotation_error_degrees


def twist_motion(twists: np.ndarray) -> np.ndarray:
    """4x4 rigid motions (..., 4, 4) of twists (..., 6) ordered as Open3D's: rotation vector
    (radians), then translation (metres)."""
    twists = np.asarray(twists, dtype=float)
    flat = twists.reshape(-1, 6)
    motions = np.tile(np.identity(4), (len(flat), 1, 1))
    motions[:, :3, :3] = Rotation.from_rotvec(flat[:, :3]).as_matrix()
    motions[:, :3, 3] = flat[:, 3:]
    return motions.reshape(twists.shape[:-1] + (4, 4))


def deviation(a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> float:
    """How far motions `a` and `b` move the point `centre` apart, plus their rotation angle
    (radians) times 1 m: metres, independent of where the fragment's frame origin lies."""
    return (float(np.linalg.norm((a[:3, :3] - b[:3, :3]) @ centre + a[:3, 3] - b[:3, 3]))
            + float(np.radians(rotation_error_degrees(a, b))))
