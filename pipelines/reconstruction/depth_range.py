"""`depth_max: "auto"`: the depth cut-off chosen from the sequence's own depth.

Open3D's reconstruction system cuts depth at 3 m, where a structured-light sensor errs by
about 3 cm. In a larger room that cut drops most of every view facing a far wall: on the
held-out l_shape sequence 35 % of the depth lies beyond 3 m, and its frames 395-420 (a wall
at ~3.1 m) keep a third of their pixels, so odometry there slides. "auto" keeps the nearest
AUTO_DEPTH_SHARE of the valid depth of frames spread over the sequence, never cutting closer
than Open3D's 3 m (rooms that fit in 3 m keep its default exactly) nor further than 4 m, the
range consumer RGB-D sensors are specified for (Kinect v1: 0.8-4 m).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

AUTO_DEPTH_MAX_RANGE = (3.0, 4.0)   # metres
AUTO_DEPTH_SHARE = 0.8
AUTO_DEPTH_SAMPLE_FRAMES = 50       # frames read, evenly spread over the sequence


def sample_frame_indices(n_frames: int) -> list[int]:
    """Up to AUTO_DEPTH_SAMPLE_FRAMES frame indices evenly spread over `n_frames`, first and
    last included."""
    count = min(n_frames, AUTO_DEPTH_SAMPLE_FRAMES)
    return sorted({int(i) for i in np.linspace(0, n_frames - 1, count).round()})


def auto_depth_max(depths_in_metres: Iterable[np.ndarray], depth_min: float) -> float:
    """The cut-off (metres, to the centimetre) that keeps AUTO_DEPTH_SHARE of the depth
    beyond `depth_min` in `depths_in_metres`, clamped to AUTO_DEPTH_MAX_RANGE."""
    valid = np.concatenate([d[d > depth_min] for d in map(np.asarray, depths_in_metres)])
    low, high = AUTO_DEPTH_MAX_RANGE
    if valid.size == 0:
        return low
    return round(float(np.clip(np.percentile(valid, 100 * AUTO_DEPTH_SHARE), low, high)), 2)
