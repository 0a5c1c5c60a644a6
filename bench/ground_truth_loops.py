"""How low could any back-end take the multiway ATE? Ground-truth loop closures on a finished run.

For a finished reconstruction of an RGB-D sequence with a ground-truth trajectory, each
fragment's true placement is the rigid fit of its own camera trajectory to the ground truth
(what the stage-1 floor of `multiway.py` measures). Every non-consecutive fragment pair that
overlaps by `min_overlap_ratio` at those placements gets a loop closure with the true relative
pose (the weak-edge rule's information); the run's odometry edges stay. Then the pipeline's
own first optimisation, refinement, second optimisation and frame-level graph (stage 4c).
Prints, per run folder, the ATE (mm) of the run itself, of the true placements (the floor),
and of the ground-truth loop closures after the first optimisation, after the second and
after the frame-level graph: a back-end that returned the truth for every overlapping pair
would get the last figure.

    python bench/ground_truth_loops.py RUN_FOLDER [RUN_FOLDER ...] --gt SEQUENCE/trajectory.log
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.evaluation.trajectory import absolute_trajectory_error  # noqa: E402
from pipelines.io_formats import read_camera_poses_log  # noqa: E402
from pipelines.reconstruction.fragments import FRAGMENT_POINT_CLOUD, fragment_poses  # noqa: E402
from pipelines.reconstruction.geometry_files import read_pose_graph  # noqa: E402
from pipelines.reconstruction.inputs import read_fragment  # noqa: E402
from pipelines.reconstruction.pair_cache import PairCache  # noqa: E402
from pipelines.reconstruction.pipeline import (  # noqa: E402
    GLOBAL_POSE_GRAPH, REPORT, optimize_global_pose_graph)
from pipelines.reconstruction.refinement import refine_pose_graph  # noqa: E402
from pipelines.reconstruction.registration import verification_clouds, verify_pair  # noqa: E402
from pipelines.reconstruction.scene import TRAJECTORY_LOG, compose_frame_poses  # noqa: E402
from run_table import frame_level_poses, print_run_table  # noqa: E402

reg = o3d.pipelines.registration


def true_placements(inner: list[list[np.ndarray]], starts: list[int],
                    camera_to_world: list[np.ndarray]) -> list[np.ndarray]:
    """Fragment-to-world pose of each fragment: its cameras' positions rigidly fitted to the
    ground truth of the same frames."""
    return [absolute_trajectory_error(poses, camera_to_world[start:start + len(poses)]).alignment
            for poses, start in zip(inner, starts)]


def ground_truth_loop_graph(run_graph: reg.PoseGraph, clouds: list[o3d.geometry.PointCloud],
                            placements: list[np.ndarray], config: dict) -> reg.PoseGraph:
    """`run_graph`'s odometry edges plus a true loop closure for every non-consecutive pair
    that overlaps by `min_overlap_ratio` at the true placements."""
    graph = reg.PoseGraph()
    for node in run_graph.nodes:
        graph.nodes.append(reg.PoseGraphNode(np.asarray(node.pose)))
    for edge in run_graph.edges:
        if not edge.uncertain:
            graph.edges.append(edge)
    verification = verification_clouds(clouds, config["voxel_size"])
    for s in range(len(clouds)):
        for t in range(s + 2, len(clouds)):
            truth = np.linalg.inv(placements[t]) @ placements[s]
            information, overlap = verify_pair(verification[s], verification[t], truth,
                                               config["voxel_size"])
            if overlap >= config["min_overlap_ratio"]:
                graph.edges.append(reg.PoseGraphEdge(s, t, truth, information, uncertain=True))
    return graph


def evaluate_run(out: Path, camera_to_world: list[np.ndarray]) -> dict[str, float]:
    """ATE (mm) of the run, of the true placements, and of ground-truth loop closures after
    the first optimisation, after refinement and after the frame-level graph."""
    report = json.loads((out / REPORT).read_text())
    config, nodes = report["config"], report["stages"]["registration"]["fragments_in_graph"]
    frames_per_fragment = config["n_frames_per_fragment"]
    inner = [fragment_poses(out, fragment) for fragment in nodes]
    frames = [frame for fragment, poses in zip(nodes, inner)
              for frame in range(fragment * frames_per_fragment,
                                 fragment * frames_per_fragment + len(poses))]
    truth = [camera_to_world[frame] for frame in frames]

    def ate(fragment_world: list[np.ndarray]) -> float:
        poses = compose_frame_poses(fragment_world, inner)
        return 1000 * absolute_trajectory_error(poses, truth).ate_rmse

    placements = true_placements(inner, [f * frames_per_fragment for f in nodes], camera_to_world)
    paths = [out / FRAGMENT_POINT_CLOUD.format(fragment) for fragment in nodes]
    clouds = [read_fragment(path) for path in paths]
    graph = ground_truth_loop_graph(read_pose_graph(out / GLOBAL_POSE_GRAPH), clouds,
                                    placements, config)
    first = optimize_global_pose_graph(graph, config)
    with tempfile.TemporaryDirectory() as cache:
        refined, _ = refine_pose_graph(paths, clouds, first, config, PairCache(Path(cache)))
    final = optimize_global_pose_graph(refined, config)
    _, bent = frame_level_poses(out, report, final, clouds)
    run_poses = list(read_camera_poses_log(out / TRAJECTORY_LOG))
    return {"run": 1000 * absolute_trajectory_error(run_poses, truth).ate_rmse,
            "true_placements": ate(placements),
            "loop_closures": sum(edge.uncertain for edge in graph.edges),
            "ground_truth_loops_first_optimization": ate([np.asarray(n.pose) for n in first.nodes]),
            "ground_truth_loops_final": ate([np.asarray(n.pose) for n in final.nodes]),
            "ground_truth_loops_frame_level": 1000 * absolute_trajectory_error(
                bent, truth).ate_rmse}


def _row(r: dict[str, float]) -> str:
    return (f"{r['run']:.2f} | {r['true_placements']:.2f} | {r['loop_closures']} | "
            f"{r['ground_truth_loops_first_optimization']:.2f} | "
            f"{r['ground_truth_loops_final']:.2f} | {r['ground_truth_loops_frame_level']:.2f}")


def main() -> None:
    print_run_table(__doc__.split("\n\n")[0],
                    "| run | ATE run (mm) | true placements (mm) | gt loops | "
                    "gt loops, 1st opt. (mm) | gt loops, 2nd opt. (mm) | "
                    "gt loops, frame level (mm) |\n|---|---|---|---|---|---|---|",
                    evaluate_run, _row)


if __name__ == "__main__":
    main()
