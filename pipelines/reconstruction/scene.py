"""Stage "scene": all frames fused with their optimised poses, trajectories, glTF.

RGB-D input: frame pose = fragment pose x frame-in-fragment pose; every frame is fused into
one TSDF (VoxelBlockGrid) from which the mesh and the point cloud are extracted. Fragment
input has no frames: the scene is the union of the posed fragments, voxelised, and the
trajectory lists one pose per fragment.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import open3d as o3d

from pipelines.io_formats import write_trajectory_log

from .config import ReconstructionConfig
from .fragments import integrate_frames
from .geometry_files import canonical_point_cloud, write_mesh, write_point_cloud
from .gltf import write_glb
from .inputs import RGBDSequence
from .trajectory_files import write_tum
from .tsdf import TSDF_RESOLUTION, TSDFVolume

SCENE_MESH = "scene/integrated.ply"
SCENE_POINTS = "scene/integrated_points.ply"
SCENE_GLB = "scene/scene.glb"
TRAJECTORY_LOG = "scene/trajectory.log"
TRAJECTORY_TUM = "scene/trajectory_tum.txt"


def compose_frame_poses(fragment_poses: Sequence[np.ndarray],
                        frame_poses_in_fragments: Sequence[Sequence[np.ndarray]]) -> list[
                            np.ndarray]:
    """Camera-to-world pose of every frame: fragment-to-world @ camera-to-fragment."""
    return [np.asarray(fragment) @ np.asarray(frame)
            for fragment, frames in zip(fragment_poses, frame_poses_in_fragments)
            for frame in frames]


def write_trajectories(out: Path, poses: Sequence[np.ndarray], frame_rate: float,
                       indices: Sequence[int] | None = None) -> None:
    """scene/trajectory.log (Redwood, entry `i i i+1` per pose) and scene/trajectory_tum.txt
    (TUM, timestamp i / frame_rate); `indices` are the frame (or fragment) numbers i."""
    indices = list(range(len(poses))) if indices is None else list(indices)
    write_trajectory_log(out / TRAJECTORY_LOG, [((i, i, i + 1), np.asarray(pose))
                                                for i, pose in zip(indices, poses)])
    write_tum(out / TRAJECTORY_TUM, [i / frame_rate for i in indices], poses)


def integrate_scene(sequence: RGBDSequence, poses: Sequence[np.ndarray],
                    config: ReconstructionConfig, out: Path,
                    on_frame: Callable[[], None] = lambda: None) -> dict[str, int]:
    """Fuse all frames, write mesh, point cloud, .glb and trajectories; return counts
    (frames without depth are counted; the "fragments" stage named them)."""
    volume = TSDFVolume(config, sequence)
    skipped = integrate_frames(sequence, range(len(sequence)), poses, config, volume, on_frame)
    mesh = volume.extract_triangle_mesh()
    if mesh.is_empty():
        raise ValueError("the scene fused to an empty mesh: check depth_scale and depth_max")
    cloud = volume.extract_point_cloud()
    write_mesh(out / SCENE_MESH, mesh)
    write_point_cloud(out / SCENE_POINTS, cloud)
    write_glb(out / SCENE_GLB, mesh)
    write_trajectories(out, poses, config.input.frame_rate)
    return {"frames": len(poses), "frames_without_depth": len(skipped),
            "mesh_vertices": len(mesh.vertices),
            "mesh_triangles": len(mesh.triangles), "points": len(cloud.points)}


def merge_fragments(clouds: Sequence[o3d.geometry.PointCloud], poses: Sequence[np.ndarray],
                    indices: Sequence[int], config: ReconstructionConfig,
                    out: Path) -> dict[str, int]:
    """Union of the posed fragments (numbers `indices`) at the TSDF voxel size; write cloud,
    .glb and trajectories (one entry per placed fragment)."""
    merged = o3d.geometry.PointCloud()
    for cloud, pose in zip(clouds, poses):
        merged += o3d.geometry.PointCloud(cloud).transform(pose)
    voxel = config.fragments.tsdf_cubic_size / TSDF_RESOLUTION
    merged = canonical_point_cloud(merged.voxel_down_sample(voxel))
    write_point_cloud(out / SCENE_MESH, merged)
    write_point_cloud(out / SCENE_POINTS, merged)
    write_glb(out / SCENE_GLB, merged)
    write_trajectories(out, poses, config.input.frame_rate, indices)
    return {"fragments": len(poses), "points": len(merged.points)}
