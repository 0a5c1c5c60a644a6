"""Drift of single stage-1 fragments against the ground truth, for odometry settings.

Builds the fragment pose graph of frames [k * N, (k + 1) * N) (checked RGB-D odometry plus
keyframe loop closures), optimises it as `reconstruct` does, and prints the position error of
its worst and last frame with the first frame anchored to the ground truth, the RMSE after
rigid alignment (the fragment's part of the multiway benchmark's stage-1 floor), plus the
fragment's odometry counts. Configs are compared in the same process, e.g. the
degenerate-view fallback on and off, or the weak-direction information share:

    python bench/fragment_drift.py ~/.cache/o3d_geotr/heldout-1000/synth-001-l_shape --fragment 6 \
        --config '{}' --config '{"odometry_degenerate_eigenvalue": 0}'
    python bench/fragment_drift.py ~/.cache/o3d_geotr/heldout-1000/synth-002-multi_room \
        --fragment 3 --config '{}' --config '{"odometry_weak_information_share": 1}'
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.evaluation.trajectory import absolute_trajectory_error  # noqa: E402
from pipelines.io_formats import read_camera_poses_log  # noqa: E402
from pipelines.reconstruction.config import load_config  # noqa: E402
from pipelines.reconstruction.fragments import (  # noqa: E402
    make_fragment_pose_graph, optimize_fragment_pose_graph)
from pipelines.reconstruction.inputs import discover_rgbd_sequence  # noqa: E402


def fragment_drift(sequence_folder: Path, fragment: int, overrides: dict,
                   gt_name: str) -> dict:
    """Worst and last position error (m) of one optimised fragment, and its odometry stats."""
    config = load_config(None, overrides)
    sequence = discover_rgbd_sequence(sequence_folder, config)
    camera_to_world = read_camera_poses_log(sequence_folder / gt_name)
    size = config["n_frames_per_fragment"]
    frames = range(fragment * size, min((fragment + 1) * size, len(sequence)))
    start = time.perf_counter()
    pose_graph, stats = make_fragment_pose_graph(sequence, frames, config)
    optimized = optimize_fragment_pose_graph(pose_graph, config)
    world_to_first = np.linalg.inv(camera_to_world[frames.start])
    errors = np.array([np.linalg.norm(np.asarray(node.pose)[:3, 3]
                                      - (world_to_first @ camera_to_world[frame])[:3, 3])
                       for node, frame in zip(optimized.nodes, frames)])
    aligned = absolute_trajectory_error([node.pose for node in optimized.nodes],
                                        [camera_to_world[frame] for frame in frames])
    return {"config": overrides, "worst_m": float(errors.max()), "last_m": float(errors[-1]),
            "aligned_rmse_m": aligned.ate_rmse, "seconds": time.perf_counter() - start,
            **stats}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequence", type=Path, help="RGB-D folder with a ground-truth .log")
    parser.add_argument("--fragment", type=int, required=True)
    parser.add_argument("--gt", default="trajectory.log")
    parser.add_argument("--config", action="append", default=None,
                        help="JSON of config overrides; repeat to compare (default: '{}')")
    args = parser.parse_args()
    for overrides in args.config or ["{}"]:
        row = fragment_drift(args.sequence, args.fragment, json.loads(overrides), args.gt)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
