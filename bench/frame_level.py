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
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.evaluation.trajectory import absolute_trajectory_error  # noqa: E402
from pipelines.reconstruction.config import validate_config  # noqa: E402
from pipelines.reconstruction.fragments import (  # noqa: E402
    FRAGMENT_POINT_CLOUD, FRAGMENT_POSE_GRAPH_OPTIMIZED, fragment_frame_ranges)
from pipelines.reconstruction.frame_graph import (  # noqa: E402
    build_frame_pose_graph, optimize_frame_pose_graph)
from pipelines.reconstruction.geometry_files import read_pose_graph  # noqa: E402
from pipelines.reconstruction.inputs import discover_rgbd_sequence, read_fragment  # noqa: E402
from pipelines.reconstruction.pipeline import REFINED_POSE_GRAPH_OPTIMIZED, REPORT  # noqa: E402
from run_table import print_run_table  # noqa: E402


def evaluate_run(out: Path, camera_to_world: list[np.ndarray]) -> dict[str, float]:
    """ATE (mm) before and after the frame-level stage, and the stage's seconds."""
    report = json.loads((out / REPORT).read_text())
    config = validate_config(report["config"])   # runs older than a key get its default
    nodes = report["stages"]["registration"]["fragments_in_graph"]
    sequence = discover_rgbd_sequence(report["input"], config)
    inner = [read_pose_graph(out / FRAGMENT_POSE_GRAPH_OPTIMIZED.format(i)) for i in nodes]
    per_fragment = config["n_frames_per_fragment"]
    truth = [camera_to_world[i * per_fragment + k] for i, graph in zip(nodes, inner)
             for k in range(len(graph.nodes))]
    clouds = [read_fragment(out / FRAGMENT_POINT_CLOUD.format(i)) for i in nodes]
    start = time.perf_counter()
    ranges = fragment_frame_ranges(len(sequence), per_fragment)
    graph, _ = build_frame_pose_graph(inner, read_pose_graph(out / REFINED_POSE_GRAPH_OPTIMIZED),
                                      clouds, sequence, [ranges[i] for i in nodes], config)
    optimized = optimize_frame_pose_graph(graph)
    seconds = time.perf_counter() - start

    def ate(poses: o3d.pipelines.registration.PoseGraph) -> float:
        return 1000 * absolute_trajectory_error([np.asarray(n.pose) for n in poses.nodes],
                                                truth).ate_rmse
    return {"fragment_level": ate(graph), "frame_level": ate(optimized), "seconds": seconds}


def _row(r: dict[str, float]) -> str:
    change = 100 * (r["frame_level"] / r["fragment_level"] - 1)
    return (f"{r['fragment_level']:.3f} | {r['frame_level']:.3f} | {change:+.1f} % | "
            f"{r['seconds']:.1f}")


def main() -> None:
    print_run_table(__doc__.split("\n\n")[0],
                    "| run | ATE fragment-level (mm) | ATE frame-level (mm) | change | stage (s) |\n"
                    "|---|---|---|---|---|", evaluate_run, _row)


if __name__ == "__main__":
    main()
