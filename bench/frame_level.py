"""What the frame-level stage (stage 4c, `frame_graph.py`) does to a finished run's ATE.

For each finished reconstruction of an RGB-D sequence with a ground-truth trajectory: the
ATE (mm) of its final fragment-level poses (fragment pose x frame-in-fragment pose, the
scene before stage 4c) and after the frame-level graph, built and optimised here by the
pipeline's own functions from the run's stored graphs and fragments (so runs made before
the stage existed are measured too), with its wall time.

    python bench/frame_level.py RUN_FOLDER [RUN_FOLDER ...] --gt SEQUENCE/trajectory.log
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.evaluation.trajectory import absolute_trajectory_error  # noqa: E402
from pipelines.reconstruction.fragments import (  # noqa: E402
    FRAGMENT_POINT_CLOUD, fragment_frame_ranges)
from pipelines.reconstruction.geometry_files import read_pose_graph  # noqa: E402
from pipelines.reconstruction.inputs import read_fragment  # noqa: E402
from pipelines.reconstruction.pipeline import REFINED_POSE_GRAPH_OPTIMIZED, REPORT  # noqa: E402
from run_table import frame_level_poses, print_run_table  # noqa: E402


def evaluate_run(out: Path, camera_to_world: list[np.ndarray]) -> dict[str, float]:
    """ATE (mm) before and after the frame-level stage, and the stage's seconds."""
    report = json.loads((out / REPORT).read_text())
    nodes = report["stages"]["registration"]["fragments_in_graph"]
    frames = [frame for i in nodes
              for frame in fragment_frame_ranges(len(camera_to_world),
                                                 report["config"]["n_frames_per_fragment"])[i]]
    truth = [camera_to_world[frame] for frame in frames]
    clouds = [read_fragment(out / FRAGMENT_POINT_CLOUD.format(i)) for i in nodes]
    start = time.perf_counter()
    before, after = frame_level_poses(out, report,
                                      read_pose_graph(out / REFINED_POSE_GRAPH_OPTIMIZED), clouds)
    seconds = time.perf_counter() - start
    return {"fragment_level": 1000 * absolute_trajectory_error(before, truth).ate_rmse,
            "frame_level": 1000 * absolute_trajectory_error(after, truth).ate_rmse,
            "seconds": seconds}


def _row(r: dict[str, float]) -> str:
    change = 100 * (r["frame_level"] / r["fragment_level"] - 1)
    return (f"{r['fragment_level']:.3f} | {r['frame_level']:.3f} | {change:+.1f} % | "
            f"{r['seconds']:.1f}")


def main() -> None:
    print_run_table(__doc__.split("\n\n")[0],
                    "| run | ATE fragment-level (mm) | ATE frame-level (mm) | change | "
                    "stage (s) |\n|---|---|---|---|---|", evaluate_run, _row)


if __name__ == "__main__":
    main()
