"""Triangle primitives (boxes, cylinders, frusta, meshes) collected into one coloured mesh.

Every face gets its own vertices, so per-triangle colours are also exact vertex colours
(the ground-truth mesh can be written as a plain PLY). Each triangle also carries a
material id that the renderer turns into a procedural texture (see `render.py`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Material ids of the procedural textures.
PLAIN, TILES, WOOD, STRIPES, FABRIC = range(5)


@dataclass(frozen=True)
class TriangleSoup:
    """The scene geometry: vertices (V,3), triangles (T,3), colour (T,3) in [0,1], material (T,)."""

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray
    materials: np.ndarray


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about the world z axis (up)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class MeshBuilder:
    """Accumulates primitives placed by (yaw, translation) into one TriangleSoup."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._colors: list[np.ndarray] = []
        self._materials: list[np.ndarray] = []
        self._count = 0

    def _add(self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray,
             materials: np.ndarray, outward_from: np.ndarray | None) -> None:
        triangles = np.asarray(triangles, dtype=np.int64)
        if outward_from is not None:  # orient every triangle away from the solid's centre
            a, b, c = (vertices[triangles[:, k]] for k in range(3))
            normal = np.cross(b - a, c - a)
            flip = np.einsum("ij,ij->i", normal, (a + b + c) / 3 - outward_from) < 0
            triangles[flip] = triangles[flip][:, ::-1]
        self._vertices.append(vertices)
        self._triangles.append(triangles + self._count)
        self._colors.append(np.broadcast_to(colors, (len(triangles), 3)))
        self._materials.append(np.broadcast_to(materials, (len(triangles),)))
        self._count += len(vertices)

    def box(self, center, size, color, material: int = PLAIN, yaw: float = 0.0,
            face_colors: dict[str, np.ndarray] | None = None) -> None:
        """Box of `size` (x, y, z) centred at `center`, rotated by `yaw` about its centre.

        `face_colors` overrides the colour of faces named '-x', '+x', '-y', '+y', '-z', '+z'
        (in the box's own axes): walls use it to show each room its own paint.
        """
        center, half = np.asarray(center, float), np.asarray(size, float) / 2
        rotation = yaw_matrix(yaw)
        vertices, triangles, colors = [], [], []
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            for sign, name in ((-1, f"-{'xyz'[axis]}"), (1, f"+{'xyz'[axis]}")):
                quad = np.zeros((4, 3))
                quad[:, axis] = sign
                quad[:, u] = [-1, 1, 1, -1]
                quad[:, v] = [-1, -1, 1, 1]
                base = len(vertices) * 4
                vertices.append(quad)
                triangles += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
                face = (face_colors or {}).get(name, color)
                colors += [face, face]
        local = np.concatenate(vertices) * half
        world = local @ rotation.T + center
        self._add(world, np.array(triangles), np.asarray(colors, float), material, center)

    def frustum(self, base_center, radius_bottom: float, radius_top: float, height: float,
                color, material: int = PLAIN, segments: int = 16) -> None:
        """Closed cylinder / truncated cone standing on `base_center` (radius_top 0: cone)."""
        base_center = np.asarray(base_center, float)
        angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(segments)], 1)
        bottom = base_center + ring * radius_bottom
        top = base_center + ring * radius_top + [0, 0, height]
        vertices = [bottom, top, base_center[None], (base_center + [0, 0, height])[None]]
        i = np.arange(segments)
        j = (i + 1) % segments
        s = segments
        side = np.concatenate([np.stack([i, j, s + j], 1), np.stack([i, s + j, s + i], 1)])
        caps = np.concatenate([np.stack([np.full(s, 2 * s), j, i], 1),
                               np.stack([np.full(s, 2 * s + 1), s + i, s + j], 1)])
        vertices = np.concatenate(vertices)
        centroid = base_center + [0, 0, height / 2]
        self._add(vertices, np.concatenate([side, caps]), np.asarray(color, float), material,
                  centroid)

    def mesh(self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray,
             material: int = PLAIN) -> None:
        """A triangle mesh in world coordinates, winding as it is; `colors`: (T,3) or (3,)."""
        corners = np.asarray(vertices, float)[triangles].reshape(-1, 3)
        self._add(corners, np.arange(len(corners)).reshape(-1, 3), np.asarray(colors, float),
                  material, None)

    def build(self) -> TriangleSoup:
        return TriangleSoup(np.concatenate(self._vertices),
                            np.concatenate(self._triangles).astype(np.int32),
                            np.concatenate(self._colors).astype(np.float32),
                            np.concatenate(self._materials).astype(np.uint8))
