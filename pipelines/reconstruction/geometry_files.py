"""Canonical, atomic writing of Open3D geometry and pose graphs.

Open3D's VoxelBlockGrid extracts points in hash-map order, which changes from run to run;
sorting vertices makes the written files byte-identical for identical inputs.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from ..atomic import write_with_open3d


def _lexicographic_order(points: np.ndarray) -> np.ndarray:
    return np.lexsort((points[:, 2], points[:, 1], points[:, 0]))


def canonical_point_cloud(cloud: o3d.geometry.PointCloud) -> o3d.geometry.PointCloud:
    """The same points (with colours and normals) sorted by x, then y, then z."""
    points = np.asarray(cloud.points)
    order = _lexicographic_order(points)
    result = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[order]))
    if cloud.has_colors():
        result.colors = o3d.utility.Vector3dVector(np.asarray(cloud.colors)[order])
    if cloud.has_normals():
        result.normals = o3d.utility.Vector3dVector(np.asarray(cloud.normals)[order])
    return result


def canonical_mesh(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """The same mesh with vertices sorted by x, y, z and triangles sorted by their vertices."""
    vertices = np.asarray(mesh.vertices)
    order = _lexicographic_order(vertices)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    triangles = rank[np.asarray(mesh.triangles)]
    triangles = triangles[np.lexsort((triangles[:, 2], triangles[:, 1], triangles[:, 0]))]
    result = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices[order]),
                                       o3d.utility.Vector3iVector(triangles))
    if mesh.has_vertex_colors():
        result.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[order])
    if mesh.has_vertex_normals():
        result.vertex_normals = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_normals)[order])
    return result


def write_point_cloud(path: str | Path, cloud: o3d.geometry.PointCloud) -> None:
    """Write a point cloud (binary PLY) atomically."""
    write_with_open3d(path, lambda name: o3d.io.write_point_cloud(name, cloud))


def write_mesh(path: str | Path, mesh: o3d.geometry.TriangleMesh) -> None:
    """Write a triangle mesh (binary PLY) atomically."""
    write_with_open3d(path, lambda name: o3d.io.write_triangle_mesh(name, mesh))


def write_pose_graph(path: str | Path, pose_graph: o3d.pipelines.registration.PoseGraph) -> None:
    """Write a pose graph as Open3D JSON atomically."""
    write_with_open3d(path, lambda name: o3d.io.write_pose_graph(name, pose_graph))


def read_pose_graph(path: str | Path) -> o3d.pipelines.registration.PoseGraph:
    """Read an Open3D JSON pose graph; raise ValueError if it has no nodes."""
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pose_graph = o3d.io.read_pose_graph(str(path))  # warns on graphs without edges
    if len(pose_graph.nodes) == 0:
        raise ValueError(f"{path} holds no pose graph nodes; delete it so that the run redoes it")
    return pose_graph
