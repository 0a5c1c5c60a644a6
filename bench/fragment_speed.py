"""The "fragments" stage against Open3D's reconstruction system: same frames, same process.

Open3D's `make_fragments.py` (without OpenCV) runs hybrid RGB-D odometry from the identity
for every consecutive pair and every pair of keyframes, optimises the fragment pose graph
with line processes and fuses the frames. The baseline here is that procedure with Open3D's
own calls (fusion by the same VoxelBlockGrid, as open3d-cpu 0.20's ScalableTSDFVolume fuses
nothing). Ours is `make_fragment`: odometry checked by depth ICP and colour, constant-velocity
starts, weak directions (keyframe pairs weak at their start skip odometry). Each fragment of
`--fragment` frames (fragments `--ids` of the sequence) runs `--repeats` times per
method, alternating, in one process with OMP_NUM_THREADS as given; prints the median seconds,
the ratio, the RGB-D odometry calls and, where the folder has a trajectory.log, each
fragment's own ATE (its poses rigidly aligned to the ground truth).

    OMP_NUM_THREADS=1 python bench/fragment_speed.py --input ~/.cache/o3d_geotr/heldout-1000/synth-001-l_shape \
        --fragment 100 --ids 0 1 --repeats 2
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.evaluation.trajectory import absolute_trajectory_error  # noqa: E402
from pipelines.io_formats import read_camera_poses_log  # noqa: E402
from pipelines.reconstruction.config import ReconstructionConfig, load_config  # noqa: E402
from pipelines.reconstruction.demo import demo_sequence  # noqa: E402
from pipelines.reconstruction.fragments import (fragment_frame_ranges,  # noqa: E402
                                                integrate_frames, make_fragment,
                                                fragment_poses)
from pipelines.reconstruction.inputs import RGBDSequence, discover_rgbd_sequence  # noqa: E402
from pipelines.reconstruction.odometry import (CheckedOdometry,  # noqa: E402
                                               hybrid_rgbd_odometry, read_rgbd_image)
from pipelines.reconstruction.optimization import optimize_pose_graph  # noqa: E402
from pipelines.reconstruction.tsdf import TSDFVolume  # noqa: E402

reg = o3d.pipelines.registration


def open3d_fragment(sequence: RGBDSequence, frames: range, config: ReconstructionConfig) -> tuple[
        list[np.ndarray], int]:
    """Open3D's make_fragments procedure for one fragment: camera-to-fragment poses and the
    number of odometry calls."""
    graph = reg.PoseGraph()
    graph.nodes.append(reg.PoseGraphNode(np.identity(4)))
    world_to_camera = np.identity(4)
    images = {frame: read_rgbd_image(sequence, frame) for frame in frames}
    calls = 0
    step = config.fragments.n_keyframes_per_n_frame
    for s in frames:
        for t in range(s + 1, frames.stop):
            if t != s + 1 and not (s % step == 0 and t % step == 0):
                continue
            calls += 1
            success, transformation, information = hybrid_rgbd_odometry(
                images[s], images[t], sequence, np.identity(4), config)
            local_s, local_t = s - frames.start, t - frames.start
            if t == s + 1:
                world_to_camera = transformation @ world_to_camera
                graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(world_to_camera)))
                graph.edges.append(reg.PoseGraphEdge(local_s, local_t, transformation,
                                                     information, uncertain=False))
            elif success:
                graph.edges.append(reg.PoseGraphEdge(local_s, local_t, transformation,
                                                     information, uncertain=True))
    optimized = optimize_pose_graph(graph, config.odometry.depth_diff_max,
                                    config.fragments.preference_loop_closure_odometry,
                                    config.optimization.edge_prune_threshold)
    poses = [np.asarray(node.pose) for node in optimized.nodes]
    volume = TSDFVolume(config, sequence)
    integrate_frames(sequence, frames, poses, config, volume)
    volume.extract_point_cloud()
    return poses, calls


def ours(sequence: RGBDSequence, fragment_id: int, frames: range, config: ReconstructionConfig,
         out: Path) -> tuple[list[np.ndarray], int]:
    """`make_fragment`: camera-to-fragment poses and the number of RGB-D odometry calls."""
    calls = []
    rgbd = CheckedOdometry.rgbd

    def counted(self, source, target, init):
        calls.append(source)
        return rgbd(self, source, target, init)
    CheckedOdometry.rgbd = counted
    try:
        make_fragment(sequence, fragment_id, frames, config, out)
    finally:
        CheckedOdometry.rgbd = rgbd
    return fragment_poses(out, fragment_id), len(calls)


def fragment_ate_mm(poses: list[np.ndarray], truth: list[np.ndarray] | None) -> str:
    return "-" if truth is None else f"{absolute_trajectory_error(poses, truth).ate_rmse * 1e3:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--input", type=Path, help="RGB-D folder (default: the demo sequence)")
    parser.add_argument("--fragment", type=int, default=30, help="n_frames_per_fragment")
    parser.add_argument("--ids", type=int, nargs="+", default=[0, 1], help="fragments to time")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    folder = args.input or demo_sequence()
    config = load_config(None, {"n_frames_per_fragment": args.fragment})
    sequence = discover_rgbd_sequence(folder, config)
    gt_file = folder / "trajectory.log"
    gt = read_camera_poses_log(gt_file) if gt_file.is_file() else None
    ranges = fragment_frame_ranges(len(sequence), args.fragment)
    print("| fragment | frames | Open3D (s) | ours (s) | ratio ours / Open3D | odometry calls "
          "Open3D / ours | fragment ATE Open3D / ours (mm) |")
    print("|---|---|---|---|---|---|---|")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), \
            tempfile.TemporaryDirectory() as work:
        (Path(work) / "fragments").mkdir()
        for fragment_id in args.ids:
            frames = ranges[fragment_id]
            seconds: dict[str, list[float]] = {"open3d": [], "ours": []}
            for _ in range(args.repeats):
                for name in seconds:
                    start = time.perf_counter()
                    if name == "open3d":
                        baseline, baseline_calls = open3d_fragment(sequence, frames, config)
                    else:
                        mine, my_calls = ours(sequence, fragment_id, frames, config, Path(work))
                    seconds[name].append(time.perf_counter() - start)
            truth = None if gt is None else gt[frames.start:frames.stop]
            theirs, our = (statistics.median(seconds[n]) for n in ("open3d", "ours"))
            print(f"| {fragment_id} | {frames.start}-{frames.stop - 1} | {theirs:.1f} | {our:.1f} "
                  f"| {our / theirs:.2f} | {baseline_calls} / {my_calls} | "
                  f"{fragment_ate_mm(baseline, truth)} / {fragment_ate_mm(mine, truth)} |")


if __name__ == "__main__":
    main()
