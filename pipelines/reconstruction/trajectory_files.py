"""Camera trajectories on disk: Redwood .log (`pipelines.io_formats`) and TUM text files.

Poses are camera-to-world 4x4 matrices. A Redwood .log stores them per frame index (its
entries' first number); a TUM file stores `timestamp tx ty tz qx qy qz qw` lines.
Timestamps of a .log are frame index / frame rate, so both formats associate by time.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.atomic import atomic_write_text
from pipelines.io_formats import read_trajectory_log


def write_tum(path: str | Path, timestamps: Sequence[float],
              poses: Sequence[np.ndarray]) -> None:
    """Write a TUM RGB-D benchmark trajectory (timestamp tx ty tz qx qy qz qw), atomically."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for stamp, pose in zip(timestamps, poses):
        quaternion = Rotation.from_matrix(np.asarray(pose)[:3, :3]).as_quat()
        values = [*np.asarray(pose)[:3, 3], *quaternion]
        lines.append(f"{stamp:.6f} " + " ".join(f"{v:.9f}" for v in values))
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Timestamps and camera-to-world poses of a TUM trajectory; ValueError naming bad lines."""
    stamps, poses = [], []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            values = []
        if len(values) != 8:
            raise ValueError(f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw', "
                             f"got {line.strip()!r}")
        pose = np.identity(4)
        pose[:3, :3] = Rotation.from_quat(values[4:8]).as_matrix()
        pose[:3, 3] = values[1:4]
        stamps.append(values[0])
        poses.append(pose)
    if not poses:
        raise ValueError(f"{path} holds no poses")
    return np.array(stamps), poses


def read_trajectory(path: str | Path, frame_rate: float = 30.0) -> tuple[np.ndarray,
                                                                         list[np.ndarray]]:
    """Timestamps and poses of a .log or TUM (.txt, .tum) trajectory.

    A .log entry `i j n` is frame i, timestamp i / frame_rate (Open3D writes `i i i+1`).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"trajectory file {path} does not exist")
    if path.suffix.lower() == ".log":
        entries = read_trajectory_log(path)
        if not entries:
            raise ValueError(f"{path} holds no poses")
        return (np.array([meta[0] for meta, _ in entries], dtype=float) / frame_rate,
                [np.asarray(matrix) for _, matrix in entries])
    return read_tum(path)
