"""Binary glTF (.glb) export of a coloured mesh or point cloud with pygltflib.

Vertices, normals and COLOR_0 are float32; triangles uint32 (a point cloud becomes a POINTS
primitive). Open3D's camera-style world (x right, y down, z forward) is turned into glTF's
y-up convention by the node matrix, so vertex data stay exactly as reconstructed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pygltflib

from ..atomic import write_bytes_atomic

# Rotation by 180 degrees about x: camera y-down / z-forward -> glTF y-up / z-backward.
CAMERA_TO_GLTF = [1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, 1.0]


class _BinaryBuilder:
    """Accumulates aligned binary views and accessors for a single-buffer glTF."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[pygltflib.BufferView] = []
        self.accessors: list[pygltflib.Accessor] = []

    def add(self, array: np.ndarray, accessor_type: str, component: int, target: int,
            with_bounds: bool = False) -> int:
        data = np.ascontiguousarray(array).tobytes()
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.views.append(pygltflib.BufferView(buffer=0, byteOffset=len(self.blob),
                                               byteLength=len(data), target=target))
        self.blob += data
        bounds = {"min": array.min(axis=0).tolist(), "max": array.max(axis=0).tolist()} \
            if with_bounds else {}
        count = len(array) if array.ndim > 1 else array.size
        self.accessors.append(pygltflib.Accessor(bufferView=len(self.views) - 1,
                                                 componentType=component, count=count,
                                                 type=accessor_type, **bounds))
        return len(self.accessors) - 1


def geometry_to_glb(geometry: o3d.geometry.TriangleMesh | o3d.geometry.PointCloud) -> bytes:
    """Serialise a legacy mesh or point cloud (with vertex colours if present) to .glb bytes."""
    is_mesh = isinstance(geometry, o3d.geometry.TriangleMesh)
    vertices = np.asarray(geometry.vertices if is_mesh else geometry.points, dtype=np.float32)
    if len(vertices) == 0:
        raise ValueError("cannot export an empty geometry to glTF")
    builder = _BinaryBuilder()
    attributes = pygltflib.Attributes(POSITION=builder.add(
        vertices, pygltflib.VEC3, pygltflib.FLOAT, pygltflib.ARRAY_BUFFER, with_bounds=True))
    has_normals = geometry.has_vertex_normals() if is_mesh else geometry.has_normals()
    has_colors = geometry.has_vertex_colors() if is_mesh else geometry.has_colors()
    if has_normals:
        normals = np.asarray(geometry.vertex_normals if is_mesh else geometry.normals,
                             dtype=np.float32)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        attributes.NORMAL = builder.add(normals, pygltflib.VEC3, pygltflib.FLOAT,
                                        pygltflib.ARRAY_BUFFER)
    if has_colors:
        colors = np.clip(np.asarray(geometry.vertex_colors if is_mesh else geometry.colors,
                                    dtype=np.float32), 0, 1)
        attributes.COLOR_0 = builder.add(colors, pygltflib.VEC3, pygltflib.FLOAT,
                                         pygltflib.ARRAY_BUFFER)
    primitive = pygltflib.Primitive(attributes=attributes, mode=pygltflib.POINTS)
    if is_mesh:
        primitive.mode = pygltflib.TRIANGLES
        primitive.indices = builder.add(
            np.asarray(geometry.triangles, dtype=np.uint32).reshape(-1), pygltflib.SCALAR,
            pygltflib.UNSIGNED_INT, pygltflib.ELEMENT_ARRAY_BUFFER)
    gltf = pygltflib.GLTF2(
        asset=pygltflib.Asset(generator="o3d_geotr reconstruct", version="2.0"),
        scene=0, scenes=[pygltflib.Scene(nodes=[0])],
        nodes=[pygltflib.Node(mesh=0, matrix=CAMERA_TO_GLTF)],
        meshes=[pygltflib.Mesh(primitives=[primitive])],
        accessors=builder.accessors, bufferViews=builder.views,
        buffers=[pygltflib.Buffer(byteLength=len(builder.blob))])
    gltf.set_binary_blob(bytes(builder.blob))
    return b"".join(gltf.save_to_bytes())


def write_glb(path: str | Path,
              geometry: o3d.geometry.TriangleMesh | o3d.geometry.PointCloud) -> None:
    """Write `geometry` as a binary glTF file, atomically."""
    write_bytes_atomic(path, geometry_to_glb(geometry))
