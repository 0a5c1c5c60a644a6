"""Depth and colour images of a scene through Open3D's RaycastingScene (Embree).

Rays go through the pixel centres of a pinhole camera with Open3D's conventions (pixel
(u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1) in the camera frame: x right, y down,
z forward), with that unnormalised direction, so `t_hit` is the z-depth directly.
Colour is each triangle's colour with Lambert shading from one directional light plus
ambient (computed once per triangle), times a procedural texture of its material and a
little view-dependent term.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .primitives import FABRIC, PLAIN, STRIPES, TILES, WOOD, TriangleSoup

WINDOW_COLOR = np.array([0.86, 0.91, 1.0], dtype=np.float32)  # the bright outside


@dataclass(frozen=True)
class RenderedFrame:
    """z-depth in metres (inf where no surface), colour in [0, 1], |cos| of incidence angle."""

    depth: np.ndarray
    color: np.ndarray
    incidence: np.ndarray


def pixel_rays(intrinsic: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions (H*W, 3) with unit z, row-major like the images."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.stack([(u - intrinsic[0, 2]) / intrinsic[0, 0],
                     (v - intrinsic[1, 2]) / intrinsic[1, 1], np.ones_like(u)], -1)
    return rays.reshape(-1, 3)


def _texture(points: np.ndarray, materials: np.ndarray) -> np.ndarray:
    """Brightness factor of the procedural textures at world points (N,)."""
    x, y, z = points.T
    factor = np.ones(len(points), dtype=np.float32)
    tiles = materials == TILES
    if tiles.any():
        s = 0.4
        tx, ty = x[tiles] / s, y[tiles] / s
        checker = (np.floor(tx) + np.floor(ty)) % 2
        grout = np.minimum(tx - np.floor(tx), ty - np.floor(ty)) < 0.04
        factor[tiles] = np.where(grout, 0.7, 1.0 - 0.12 * checker)
    wood = materials == WOOD
    if wood.any():
        along = x[wood] + 0.6 * y[wood] + 0.3 * z[wood]
        board = np.floor((y[wood] - 0.6 * x[wood]) / 0.14)
        shade = 0.9 + 0.1 * np.sin(board * 12.9898) ** 2
        grain = 0.05 * np.sin(2 * np.pi * (along * 4.0 + board * 0.37))
        factor[wood] = shade + grain
    stripes = materials == STRIPES
    if stripes.any():
        phase = (x[stripes] + y[stripes]) / 0.18
        factor[stripes] = np.where(phase - np.floor(phase) < 0.5, 0.9, 1.0)
    fabric = materials == FABRIC
    if fabric.any():
        p = points[fabric] * 60.0
        factor[fabric] = 1.0 + 0.06 * np.sin(p[:, 0]) * np.sin(p[:, 1]) * np.sin(p[:, 2] + 1.0)
    return factor


class Renderer:
    """Casts one ray per pixel into the scene mesh for a camera-to-world pose."""

    def __init__(self, mesh: TriangleSoup, light: np.ndarray, intrinsic: np.ndarray,
                 width: int, height: int) -> None:
        self.mesh, self.width, self.height = mesh, width, height
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        self.inverse_length = (1 / np.linalg.norm(pixel_rays(intrinsic, width, height), axis=1)
                               ).astype(np.float32)
        # Open3D's ray generator samples pixel u at u + 0.5; its depth back-projection (and
        # TSDF fusion) put pixel u at u. Shift the principal point to match the latter.
        shifted = np.array(intrinsic, dtype=np.float64)
        shifted[:2, 2] += 0.5
        self.ray_intrinsic = o3d.core.Tensor(shifted)
        # The directional light does not depend on the view: shade each triangle once.
        a, b, c = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
        normals = np.cross(b - a, c - a)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        lambert = np.abs(normals @ np.asarray(light, float))
        self.lit = (mesh.colors * (0.45 + 0.55 * lambert)[:, None]).astype(np.float32)
        self.textured = mesh.materials != PLAIN

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter of the first surface along each ray (inf if none)."""
        rays = np.concatenate([origins, directions], 1).astype(np.float32)
        return self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()

    def render(self, pose: np.ndarray) -> RenderedFrame:
        center = pose[:3, 3].astype(np.float32)
        rays = self.scene.create_rays_pinhole(self.ray_intrinsic,
                                              o3d.core.Tensor(np.linalg.inv(pose)),
                                              self.width, self.height)
        hit = self.scene.cast_rays(rays)
        directions = rays.numpy().reshape(-1, 6)[:, 3:]
        depth = hit["t_hit"].numpy().ravel()
        valid = np.isfinite(depth)
        triangle = np.where(valid, hit["primitive_ids"].numpy().ravel(), 0)
        normals = hit["primitive_normals"].numpy().reshape(-1, 3)
        incidence = np.abs(np.einsum("ij,ij->i", normals, directions)) * self.inverse_length
        factor = 0.8 + 0.2 * incidence  # a little brighter where seen head-on
        textured = np.flatnonzero(valid & self.textured[triangle])
        points = center + directions[textured] * depth[textured, None]
        factor[textured] *= _texture(points, self.mesh.materials[triangle[textured]])
        color = self.lit[triangle] * factor[:, None]
        color[~valid] = WINDOW_COLOR
        shape = (self.height, self.width)
        return RenderedFrame(depth.reshape(shape), np.clip(color, 0, 1).reshape(shape + (3,)),
                             incidence.reshape(shape))
