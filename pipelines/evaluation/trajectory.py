"""Absolute trajectory error: camera positions after a rigid (Umeyama/Horn) alignment.

Poses are associated by timestamp (a Redwood .log's frame i has timestamp i / frame_rate).
When the timestamps do not meet (a .log estimate of a sequence whose true poses carry clock
times, as TUM keyframe sets do) but both files hold the same number of poses, they are
associated by order, and the summary says so. The rigid motion minimising the squared
position error is found in closed form (Umeyama 1991 without scale) and the ATE is the RMSE
of the remaining position errors.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from pipelines.reconstruction.trajectory_files import read_trajectory

MAX_TIME_DIFFERENCE = 0.02  # seconds, as the TUM benchmark's associate.py


def rigid_alignment(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 rigid transform T minimising sum |T source_i - target_i|^2 (Umeyama, no scale)."""
    source, target = np.asarray(source, float), np.asarray(target, float)
    if len(source) != len(target) or len(source) < 3:
        raise ValueError(f"rigid alignment needs at least 3 matched positions, got "
                         f"{min(len(source), len(target))}")
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    covariance = (target - target_mean).T @ (source - source_mean) / len(source)
    u, _, vt = np.linalg.svd(covariance)
    reflection = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    rotation = u @ reflection @ vt
    transform = np.identity(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = target_mean - rotation @ source_mean
    return transform


def associate(estimated: np.ndarray, ground_truth: np.ndarray,
              max_difference: float = MAX_TIME_DIFFERENCE) -> list[tuple[int, int]]:
    """Index pairs (estimated, ground truth) of nearest timestamps within `max_difference`."""
    pairs = []
    for i, stamp in enumerate(estimated):
        j = int(np.argmin(np.abs(ground_truth - stamp)))
        if abs(ground_truth[j] - stamp) <= max_difference:
            pairs.append((i, j))
    return pairs


@dataclass
class TrajectoryError:
    """ATE result: RMSE, per-frame errors (metres), the matched timestamps, the alignment,
    and the matched positions (estimated after the alignment, and the true ones)."""

    ate_rmse: float
    errors: np.ndarray
    timestamps: np.ndarray
    alignment: np.ndarray
    summary: dict = field(default_factory=dict)
    aligned_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ground_truth_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


def absolute_trajectory_error(estimated: Sequence[np.ndarray],
                              ground_truth: Sequence[np.ndarray],
                              timestamps: np.ndarray | None = None) -> TrajectoryError:
    """ATE of matched pose lists (same length, same order)."""
    est = np.array([np.asarray(p)[:3, 3] for p in estimated])
    gt = np.array([np.asarray(p)[:3, 3] for p in ground_truth])
    alignment = rigid_alignment(est, gt)
    aligned = est @ alignment[:3, :3].T + alignment[:3, 3]
    errors = np.linalg.norm(aligned - gt, axis=1)
    rmse = float(np.sqrt(np.mean(errors ** 2)))
    summary = {"ate_rmse": rmse, "mean": float(errors.mean()),
               "median": float(np.median(errors)), "max": float(errors.max()),
               "frames": int(len(errors))}
    stamps = np.arange(len(errors), dtype=float) if timestamps is None else timestamps
    return TrajectoryError(rmse, errors, np.asarray(stamps), alignment, summary, aligned, gt)


def evaluate_trajectory_files(estimated: str | Path, ground_truth: str | Path,
                              frame_rate: float = 30.0) -> TrajectoryError:
    """ATE of two trajectory files (Redwood .log or TUM), associated by timestamp, or by
    order when no timestamps meet and both hold the same number of poses."""
    est_stamps, est_poses = read_trajectory(estimated, frame_rate)
    gt_stamps, gt_poses = read_trajectory(ground_truth, frame_rate)
    pairs, association = associate(est_stamps, gt_stamps), "timestamp"
    if len(pairs) < 3 and len(est_poses) == len(gt_poses) >= 3:
        pairs, association = [(i, i) for i in range(len(est_poses))], "order"
    if min(len(est_poses), len(gt_poses)) < 3:
        raise ValueError(f"{estimated} holds {len(est_poses)} poses and {ground_truth} "
                         f"{len(gt_poses)}; the ATE's rigid alignment needs at least 3 in each")
    if len(pairs) < 3:
        raise ValueError(f"only {len(pairs)} poses of {estimated} match {ground_truth} in time "
                         f"(within {MAX_TIME_DIFFERENCE} s) and the files hold different numbers "
                         f"of poses ({len(est_poses)}, {len(gt_poses)}); are they the same "
                         "sequence? For .log files, --frame-rate sets the timestamps")
    stamps = (est_stamps if association == "timestamp" else gt_stamps - gt_stamps[0])
    result = absolute_trajectory_error([est_poses[i] for i, _ in pairs],
                                       [gt_poses[j] for _, j in pairs],
                                       stamps[[i for i, _ in pairs]])
    result.summary.update({"estimated_poses": len(est_poses), "ground_truth_poses": len(gt_poses),
                           "association": association})
    return result
