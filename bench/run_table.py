"""Shared by the benches that measure finished reconstruction folders against a ground-truth
trajectory: their command line (`SCRIPT RUN_FOLDER [RUN_FOLDER ...] --gt
SEQUENCE/trajectory.log`, one Markdown table row per run) and the frame-level stage rebuilt
from a run's stored files."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable

import numpy as np
import open3d as o3d

from pipelines.io_formats import read_camera_poses_log
from pipelines.reconstruction.config import validate_config
from pipelines.reconstruction.inputs import discover_rgbd_sequence
from pipelines.reconstruction.pipeline import run_frame_pose_graph


def print_run_table(description: str, header: str,
                    evaluate: Callable[[Path, list[np.ndarray]], dict[str, Any]],
                    row: Callable[[dict[str, Any]], str]) -> None:
    """Parse the command line, print `header`, then `| RUN | row(evaluate(RUN, truth)) |`
    per run folder as it finishes."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("runs", nargs="+", type=Path, help="finished reconstruction folders")
    parser.add_argument("--gt", type=Path, required=True, help="ground-truth Redwood .log")
    args = parser.parse_args()
    camera_to_world = list(read_camera_poses_log(args.gt))
    print(header)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for out in args.runs:
            print(f"| {out} | {row(evaluate(out, camera_to_world))} |", flush=True)


def frame_level_poses(out: Path, report: dict[str, Any],
                      fragment_graph: o3d.pipelines.registration.PoseGraph,
                      clouds: list[o3d.geometry.PointCloud]
                      ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Stage 4c on finished run `out` (its `report`), from `fragment_graph` (final
    fragment-level graph) and the fragments' `clouds` in node order: the frame poses before
    and after the frame-level optimisation. Runs older than a config key get its default."""
    config = validate_config(report["config"])
    solution, _ = run_frame_pose_graph(
        out, discover_rgbd_sequence(report["input"], config), config,
        report["stages"]["registration"]["fragments_in_graph"], fragment_graph, clouds)
    return ([np.asarray(n.pose) for n in solution.graph.nodes],
            [np.asarray(n.pose) for n in solution.optimized.nodes])
