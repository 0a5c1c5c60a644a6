"""Quantisation of transformations and information matrices to make runs reproducible.

Open3D's parallel reductions (RGB-D odometry, ICP, pose-graph optimisation) sum in thread
order, so repeated runs differ by ~1e-16. Rounding every such result to a fixed grid --
1e-9 (metres / rotation entries) for transformations, 8 significant digits for information
matrices -- removes that noise far below any accuracy that matters, so identical inputs give
identical downstream inputs and identical output bytes.
"""
from __future__ import annotations

import numpy as np

TRANSFORM_DECIMALS = 9
INFORMATION_DIGITS = 8


def quantize_transform(transformation: np.ndarray) -> np.ndarray:
    """`transformation` rounded to 1e-9, with an exact [0, 0, 0, 1] last row."""
    result = np.round(np.asarray(transformation, dtype=float), TRANSFORM_DECIMALS) + 0.0
    result[3] = [0.0, 0.0, 0.0, 1.0]
    return result


def quantize_information(information: np.ndarray) -> np.ndarray:
    """`information` rounded to INFORMATION_DIGITS significant digits per entry."""
    values = np.asarray(information, dtype=float)
    magnitude = np.floor(np.log10(np.where(values == 0, 1.0, np.abs(values))))
    scale = 10.0 ** (magnitude - (INFORMATION_DIGITS - 1))
    return np.round(values / scale) * scale + 0.0
