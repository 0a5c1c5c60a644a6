"""Rigid motions: from twists (the one construction the solvers, the degeneracy rule and the
synthetic pose graphs share), and how far apart two of them move a fragment."""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from o3d_geotr.registration.verification import motion_distance


def twist_motion(twists: np.ndarray) -> np.ndarray:
    """4x4 rigid motions (..., 4, 4) of twists (..., 6) ordered as Open3D's: rotation vector
    (radians), then translation (metres)."""
    twists = np.asarray(twists, dtype=float)
    flat = twists.reshape(-1, 6)
    motions = np.tile(np.identity(4), (len(flat), 1, 1))
    motions[:, :3, :3] = Rotation.from_rotvec(flat[:, :3]).as_matrix()
    motions[:, :3, 3] = flat[:, 3:]
    return motions.reshape(twists.shape[:-1] + (4, 4))


def deviations(a: np.ndarray, b: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """How far motions `a` and `b` ((m, 4, 4) each) move the points `centres` ((m, 3)) apart,
    plus their rotation angles (radians) times 1 m: metres, independent of where the
    fragments' frame origins lie. The verification's `motion_distance`, so that
    GeoTransformer's ambiguity and the multiway consensus call two alignments distinct by
    the same measure. The arrays are copied: torch warns on a read-only buffer (Open3D's and
    the pair cache's arrays are)."""
    return motion_distance(*(torch.from_numpy(np.array(x, dtype=np.float64))
                             for x in (a, b, centres))).numpy()


def deviation(a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> float:
    """`deviations` of one pair of motions at one point."""
    return float(deviations(a, b, centre))
