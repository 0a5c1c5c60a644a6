"""Readers and writers for the text formats of RGB-D reconstruction and 3DMatch benchmarks.

- Redwood / Open3D trajectory `.log`: per entry a line of integers (the "meta" line,
  `i i i+1` for camera trajectories, `i j n` for pair files) followed by a 4x4 matrix.
  Camera trajectories store camera-to-world poses (what `o3d.io.read_pinhole_camera_trajectory`
  inverts into extrinsics).
- 3DMatch `gt.log`: the same format; entry `i j n` holds the 4x4 that maps fragment j into
  fragment i, n is the number of fragments of the scene.
- 3DMatch `gt.info`: entry `i j n` followed by a 6x6 information matrix, translation first.
- 3DMatch `gt_overlap.log`: one `i,j,overlap` line per fragment pair.

Readers accept any whitespace (the official files mix tabs and spaces) and raise ValueError
naming the file and line on malformed input. Writers are atomic: they write a temporary file
in the same folder and `os.replace` it, so a crash never leaves a truncated file behind.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .atomic import atomic_write_text

TrajectoryEntry = tuple[tuple[int, ...], np.ndarray]
PairKey = tuple[int, int]


def _numeric_lines(path: str | os.PathLike) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of every non-empty line; missing files get a clear error."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    lines = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        tokens = line.replace(",", " ").split()
        if tokens:
            lines.append((number, tokens))
    return lines


def _read_blocks(path: str | os.PathLike, rows: int, cols: int) -> list[TrajectoryEntry]:
    """Parse `meta line + rows x cols matrix` blocks."""
    lines = _numeric_lines(path)
    if len(lines) % (rows + 1):
        raise ValueError(f"{path}: {len(lines)} non-empty lines is not a multiple of "
                         f"{rows + 1} (a meta line and {rows} matrix rows per entry)")
    entries = []
    for start in range(0, len(lines), rows + 1):
        number, meta_tokens = lines[start]
        try:
            meta = tuple(int(t) for t in meta_tokens)
        except ValueError:
            raise ValueError(f"{path}:{number}: expected a meta line of integers, "
                             f"got {' '.join(meta_tokens)!r}") from None
        matrix = np.empty((rows, cols))
        for r in range(rows):
            number, tokens = lines[start + 1 + r]
            if len(tokens) != cols:
                raise ValueError(f"{path}:{number}: expected {cols} numbers, got {len(tokens)}")
            try:
                matrix[r] = [float(t) for t in tokens]
            except ValueError:
                raise ValueError(f"{path}:{number}: not a number in {' '.join(tokens)!r}") from None
        entries.append((meta, matrix))
    return entries


def _format_blocks(entries: Sequence[TrajectoryEntry]) -> str:
    out = []
    for meta, matrix in entries:
        out.append("\t".join(str(int(m)) for m in meta) + "\n")
        for row in np.asarray(matrix, dtype=np.float64):
            out.append("\t".join(f"{v: .12e}" for v in row) + "\n")
    return "".join(out)


def read_trajectory_log(path: str | os.PathLike) -> list[TrajectoryEntry]:
    """Read a Redwood `.log` file: a list of (meta tuple, 4x4 float64 matrix)."""
    return _read_blocks(path, 4, 4)


def write_trajectory_log(path: str | os.PathLike, entries: Sequence[TrajectoryEntry]) -> None:
    """Write (meta tuple, 4x4) entries as a Redwood `.log` file (atomically)."""
    for meta, matrix in entries:
        if np.shape(matrix) != (4, 4):
            raise ValueError(f"trajectory entry {meta}: matrix shape {np.shape(matrix)}, "
                             "expected (4, 4)")
    atomic_write_text(path, _format_blocks(entries))


def read_camera_poses_log(path: str | os.PathLike) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) of a Redwood camera trajectory `.log`, in file order."""
    return np.stack([matrix for _, matrix in read_trajectory_log(path)])


def write_camera_poses_log(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write camera-to-world poses with the meta lines `i i i+1` that Open3D writes."""
    write_trajectory_log(path, [((i, i, i + 1), pose) for i, pose in enumerate(poses)])


@dataclass(frozen=True)
class FragmentPairs:
    """Per-pair matrices of a 3DMatch benchmark file (gt.log: 4x4, gt.info: 6x6), file order.

    `matrices[(i, j)]` belongs to fragments i and j of a scene with `num_fragments` fragments.
    """

    num_fragments: int
    matrices: dict[PairKey, np.ndarray]


def _read_pairs(path: str | os.PathLike, size: int) -> FragmentPairs:
    entries = _read_blocks(path, size, size)
    counts = {meta[2] for meta, _ in entries if len(meta) == 3}
    if any(len(meta) != 3 for meta, _ in entries) or len(counts) > 1:
        raise ValueError(f"{path}: every entry needs a meta line 'i j n' with the same n")
    matrices = {(meta[0], meta[1]): matrix for meta, matrix in entries}
    return FragmentPairs(counts.pop() if counts else 0, matrices)


def _write_pairs(path: str | os.PathLike, pairs: FragmentPairs, size: int) -> None:
    entries = []
    for (i, j), matrix in pairs.matrices.items():
        if np.shape(matrix) != (size, size):
            raise ValueError(f"pair ({i}, {j}): matrix shape {np.shape(matrix)}, "
                             f"expected ({size}, {size})")
        if not (0 <= i < pairs.num_fragments and 0 <= j < pairs.num_fragments):
            raise ValueError(f"pair ({i}, {j}) outside 0..{pairs.num_fragments - 1}")
        entries.append(((i, j, pairs.num_fragments), matrix))
    atomic_write_text(path, _format_blocks(entries))


def read_gt_log(path: str | os.PathLike) -> FragmentPairs:
    """Read a 3DMatch `gt.log`: 4x4 per pair (i, j), mapping fragment j into fragment i."""
    return _read_pairs(path, 4)


def write_gt_log(path: str | os.PathLike, pairs: FragmentPairs) -> None:
    """Write a 3DMatch `gt.log` (atomically)."""
    _write_pairs(path, pairs, 4)


def read_gt_info(path: str | os.PathLike) -> FragmentPairs:
    """Read a 3DMatch `gt.info`: 6x6 information matrix per pair, translation first."""
    return _read_pairs(path, 6)


def write_gt_info(path: str | os.PathLike, pairs: FragmentPairs) -> None:
    """Write a 3DMatch `gt.info` (atomically)."""
    _write_pairs(path, pairs, 6)


def read_overlap_log(path: str | os.PathLike) -> dict[PairKey, float]:
    """Read a 3DMatch `gt_overlap.log`: overlap ratio per pair (i, j)."""
    overlaps = {}
    for number, tokens in _numeric_lines(path):
        try:
            if len(tokens) != 3:
                raise ValueError
            i, j, ratio = int(tokens[0]), int(tokens[1]), float(tokens[2])
        except ValueError:
            raise ValueError(f"{path}:{number}: expected 'i,j,overlap', "
                             f"got {','.join(tokens)!r}") from None
        overlaps[(i, j)] = ratio
    return overlaps


def write_overlap_log(path: str | os.PathLike, overlaps: Mapping[PairKey, float]) -> None:
    """Write a 3DMatch `gt_overlap.log` with 4 decimals like the official files (atomically)."""
    atomic_write_text(path, "".join(f"{i},{j},{ratio:.4f}\n"
                                    for (i, j), ratio in overlaps.items()))


def write_camera_intrinsic_json(path: str | os.PathLike, width: int, height: int,
                                fx: float, fy: float, cx: float, cy: float) -> None:
    """Write Open3D's PinholeCameraIntrinsic JSON (column-major 3x3), atomically.

    The same layout `o3d.io.write_pinhole_camera_intrinsic` produces and
    `o3d.io.read_pinhole_camera_intrinsic` reads.
    """
    matrix = [fx, 0.0, 0.0, 0.0, fy, 0.0, cx, cy, 1.0]
    atomic_write_text(path, json.dumps({"width": int(width), "height": int(height),
                                        "intrinsic_matrix": [float(v) for v in matrix]},
                                       indent="\t") + "\n")
