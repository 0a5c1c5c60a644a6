"""Shared command line of the benches that measure finished reconstruction folders against a
ground-truth trajectory: `SCRIPT RUN_FOLDER [RUN_FOLDER ...] --gt SEQUENCE/trajectory.log`,
one Markdown table row per run."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable

import numpy as np
import open3d as o3d

from pipelines.io_formats import read_camera_poses_log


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
