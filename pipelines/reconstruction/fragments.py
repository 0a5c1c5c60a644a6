"""Stage "fragments": fragments from an RGB-D sequence.

Per fragment of `n_frames_per_fragment` frames: checked RGB-D odometry (`odometry.py`)
between consecutive frames and between keyframes (every `n_keyframes_per_n_frame`-th frame,
started from the odometry chain), a fragment pose graph optimised with line processes, and
TSDF fusion of its frames (VoxelBlockGrid) into a coloured point cloud in the frame of its
first camera. With `odometry_init` "constant_velocity" a consecutive pair starts from the
previous pair's motion (the identity for a fragment's first pair and after a failure): a
hand-held camera's motion changes little in 1/30 s, and in directions the depth leaves
unconstrained that prior beats Open3D's identity (docs/design.md, "Constant-velocity
odometry start").
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import open3d as o3d

from .config import ReconstructionConfig
from .geometry_files import read_pose_graph, write_point_cloud, write_pose_graph
from .inputs import RGBDSequence, read_frame
from .odometry import CheckedOdometry
from .optimization import count_loop_closures, optimize_pose_graph, relative_pose
from .tsdf import TSDFVolume

reg = o3d.pipelines.registration

FRAGMENT_POSE_GRAPH = "fragments/fragment_{:03d}.json"
FRAGMENT_POSE_GRAPH_OPTIMIZED = "fragments/fragment_optimized_{:03d}.json"
FRAGMENT_POINT_CLOUD = "fragments/fragment_{:03d}.ply"


def fragment_frame_ranges(n_frames: int, n_frames_per_fragment: int) -> list[range]:
    """Consecutive, non-overlapping frame ranges, the last one possibly shorter."""
    return [range(start, min(start + n_frames_per_fragment, n_frames))
            for start in range(0, n_frames, n_frames_per_fragment)]


def make_fragment_pose_graph(sequence: RGBDSequence, frames: range,
                             config: ReconstructionConfig) -> tuple[reg.PoseGraph, dict[str, int]]:
    """Odometry chain plus keyframe loop closures; nodes are camera-to-fragment poses."""
    rgbd_odometry = CheckedOdometry(sequence, config)
    pose_graph = reg.PoseGraph()
    pose_graph.nodes.append(reg.PoseGraphNode(np.identity(4)))
    world_to_camera = np.identity(4)
    failures = 0
    motion = np.identity(4)
    for local, frame in enumerate(frames[:-1]):
        init = motion if config.odometry.odometry_init == "constant_velocity" else np.identity(4)
        success, transformation, information = rgbd_odometry(frame, frame + 1, init)
        if not success:
            failures += 1
            transformation = np.identity(4)
        motion = transformation
        world_to_camera = transformation @ world_to_camera
        pose_graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(world_to_camera)))
        pose_graph.edges.append(reg.PoseGraphEdge(local, local + 1, transformation, information,
                                                  uncertain=False))
    step = config.fragments.n_keyframes_per_n_frame
    keyframes = [local for local, frame in enumerate(frames) if frame % step == 0]
    for i, source in enumerate(keyframes):
        for target in keyframes[i + 1:]:
            if target == source + 1:
                continue
            init = relative_pose(pose_graph, source, target)
            success, transformation, information = rgbd_odometry(
                frames[source], frames[target], init, init_is_prior=False)
            if success:
                pose_graph.edges.append(reg.PoseGraphEdge(source, target, transformation,
                                                          information, uncertain=True))
    stats = {"frames": len(frames), "odometry_failures": failures,
             "odometry_replaced_by_icp": rgbd_odometry.replaced,
             "odometry_icp_overruled_by_colour": rgbd_odometry.icp_overruled,
             "odometry_degenerate": rgbd_odometry.degenerate,
             "keyframe_loop_closures_weak": rgbd_odometry.weak_loop_closures,
             "keyframe_loop_closures": count_loop_closures(pose_graph)}
    return pose_graph, stats


def boundary_odometry(rgbd_odometry: CheckedOdometry, fragment_graph: reg.PoseGraph,
                      last: int, first: int, config: ReconstructionConfig
                      ) -> tuple[bool, np.ndarray, np.ndarray]:
    """Checked odometry from a fragment's last frame `last` to the next fragment's first
    frame `first` (success, last -> first camera, information), started as the "fragments"
    stage starts a consecutive pair: from the fragment's last motion (`odometry_init`
    "constant_velocity"; the identity where that pair failed) or the identity. The
    "registration" and "frames" stages both link consecutive fragments by it, so they get the
    same answer."""
    n = len(fragment_graph.nodes)
    motion = [np.asarray(edge.transformation) for edge in fragment_graph.edges
              if (edge.source_node_id, edge.target_node_id) == (n - 2, n - 1)]
    init = (motion[0] if motion and config.odometry.odometry_init == "constant_velocity"
            else np.identity(4))
    return rgbd_odometry(last, first, init)


def integrate_frames(sequence: RGBDSequence, frames: range, poses: list[np.ndarray],
                     config: ReconstructionConfig, volume: TSDFVolume,
                     on_frame: Callable[[], None] = lambda: None) -> list[int]:
    """Fuse `frames` with camera-to-volume `poses` into `volume`; return the frames left
    out for having no depth within depth_max (`warn_frames_without_depth` names them)."""
    skipped = []
    for frame, pose in zip(frames, poses):
        color, depth = read_frame(sequence, frame)
        if not volume.integrate(color, depth, pose):
            skipped.append(frame)
        on_frame()
    return skipped


def warn_frames_without_depth(sequence: RGBDSequence, frames: Sequence[int],
                              shown: int = 5) -> None:
    """One warning naming (the first `shown` of) the frames fusion left out."""
    if not frames:
        return
    names = ", ".join(str(sequence.depth_files[frame]) for frame in frames[:shown])
    more = f" and {len(frames) - shown} more" if len(frames) > shown else ""
    warnings.warn(f"{len(frames)} frame(s) with no depth within depth_max "
                  f"{sequence.depth_max:g} m are not fused (their poses still come from "
                  f"odometry): {names}{more}", stacklevel=2)


def optimize_fragment_pose_graph(pose_graph: reg.PoseGraph,
                                 config: ReconstructionConfig) -> reg.PoseGraph:
    """A fragment pose graph optimised with the "fragments" stage's settings (input unchanged).

    The edges hold target-side Hessians (RGB-D odometry, ICP), as Open3D's reconstruction
    system stores them; the optimiser weighs each edge by its Hessian in Open3D's residual
    convention (`reexpress_information`), as the frame-level graph does, which bends the
    fragments slightly less (docs/design.md, "Information in the pose graph's convention").
    The result keeps the stored Hessians of the edges the line process kept."""
    return optimize_pose_graph(pose_graph, config.odometry.depth_diff_max,
                               config.fragments.preference_loop_closure_odometry,
                               config.optimization.edge_prune_threshold,
                               reexpress_information=True)


def make_fragment(sequence: RGBDSequence, fragment_id: int, frames: range,
                  config: ReconstructionConfig, out: Path,
                  on_frame: Callable[[], None] = lambda: None) -> dict[str, Any]:
    """Write one fragment's raw and optimised pose graphs and its point cloud; return stats."""
    pose_graph, stats = make_fragment_pose_graph(sequence, frames, config)
    write_pose_graph(out / FRAGMENT_POSE_GRAPH.format(fragment_id), pose_graph)
    optimized = optimize_fragment_pose_graph(pose_graph, config)
    write_pose_graph(out / FRAGMENT_POSE_GRAPH_OPTIMIZED.format(fragment_id), optimized)
    volume = TSDFVolume(config, sequence)
    stats["frames_without_depth"] = integrate_frames(
        sequence, frames, [node.pose for node in optimized.nodes], config, volume, on_frame)
    cloud = volume.extract_point_cloud()
    if cloud.is_empty():
        raise ValueError(f"fragment {fragment_id} (frames {frames.start}-{frames.stop - 1}) "
                         "fused to an empty point cloud: check depth_scale and depth_max")
    write_point_cloud(out / FRAGMENT_POINT_CLOUD.format(fragment_id), cloud)
    stats["points"] = len(cloud.points)
    stats["keyframe_loop_closures_kept"] = count_loop_closures(optimized)
    return stats


def fragment_poses(out: Path, fragment_id: int) -> list[np.ndarray]:
    """Camera-to-fragment poses of a fragment's frames from its optimised pose graph."""
    pose_graph = read_pose_graph(out / FRAGMENT_POSE_GRAPH_OPTIMIZED.format(fragment_id))
    return [np.asarray(node.pose) for node in pose_graph.nodes]
