"""scene/preview.png: an offscreen render of the fused scene with Open3D's renderer.

The view looks at the scene's centre from behind and above the first camera (a
reconstruction's world frame is the first camera's: x right, y down, z forward), far enough
back that most of the bounding sphere fills the frame (a room's corners are mostly empty).
Meshes are shaded by a light at the eye, the shading baked into their vertex colours and drawn
with the unlit shader: Open3D's lit shader on a software Vulkan device (Mesa's llvmpipe, a
desktop without a GPU) takes minutes for a room, the unlit one seconds. Point clouds
(fragment input) are drawn unlit in their colours. Rendering runs in a child process, so a
machine without a working EGL / Vulkan stack loses the picture, never the run.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

from ..atomic import atomic_path

SCENE_PREVIEW = "scene/preview.png"
PREVIEW_SIZE = (960, 720)            # pixels
FIELD_OF_VIEW = 60.0                 # vertical, degrees
ELEVATION = np.radians(35.0)         # of the eye above the first camera's forward axis
FRAMING = 0.75                       # eye distance, as a share of the one that fits the sphere
PREVIEW_DETAIL = 300                 # the preview mesh keeps ~this many cells along its extent
RENDER_TIMEOUT = 600.0               # seconds
AMBIENT = 0.35                       # share of a surface's colour that faces away from the light keep
GREY = 0.7                           # the colour of a mesh without vertex colours


def preview_camera(bounds: o3d.geometry.AxisAlignedBoundingBox
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, eye, up) of the preview view for a scene with these bounds."""
    center = bounds.get_center()
    radius = 0.5 * float(np.linalg.norm(bounds.get_extent()))
    distance = FRAMING * radius / np.tan(np.radians(FIELD_OF_VIEW) / 2.0)
    up = np.array([0.0, -1.0, 0.0])
    backward = np.array([0.0, 0.0, -1.0])
    eye = center + distance * (np.cos(ELEVATION) * backward + np.sin(ELEVATION) * up)
    return center, eye, up


def _scene_geometry(path: Path) -> o3d.geometry.Geometry3D:
    """The scene file as a simplified mesh with normals, or as a point cloud when it has no
    faces."""
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles):
        cell = float(max(mesh.get_axis_aligned_bounding_box().get_extent())) / PREVIEW_DETAIL
        mesh = mesh.simplify_vertex_clustering(cell)
        mesh.compute_vertex_normals()
        return mesh
    cloud = o3d.io.read_point_cloud(str(path))
    if cloud.is_empty():
        raise ValueError(f"{path} holds no geometry to render")
    return cloud


def shade(mesh: o3d.geometry.TriangleMesh, light: np.ndarray) -> None:
    """Bake Lambert shading by a light from direction `light` (unit vector towards it) into
    the mesh's vertex colours (grey where it has none); two-sided, as a fused mesh's normals
    may face either way."""
    normals = np.asarray(mesh.vertex_normals)
    base = (np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors()
            else np.full((len(normals), 3), GREY))
    lit = AMBIENT + (1.0 - AMBIENT) * np.abs(normals @ light)
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(base * lit[:, None], 0.0, 1.0))


def render_preview(scene_path: str | Path, image_path: str | Path) -> None:
    """Render the scene file to a PNG (atomically), in this process."""
    geometry = _scene_geometry(Path(scene_path))
    center, eye, up = preview_camera(geometry.get_axis_aligned_bounding_box())
    if isinstance(geometry, o3d.geometry.TriangleMesh):
        shade(geometry, (eye - center) / np.linalg.norm(eye - center))
    renderer = o3d.visualization.rendering.OffscreenRenderer(*PREVIEW_SIZE)
    material = o3d.visualization.rendering.MaterialRecord()
    material.shader, material.point_size = "defaultUnlit", 2.0
    renderer.scene.set_background([1.0, 1.0, 1.0, 1.0])
    renderer.scene.add_geometry("scene", geometry, material)
    renderer.setup_camera(FIELD_OF_VIEW, center, eye, up)
    image = renderer.render_to_image()
    with atomic_path(image_path) as temporary:
        if not o3d.io.write_image(str(temporary), image):
            raise OSError(f"Open3D could not write {image_path}")


def write_preview(scene_path: Path, image_path: Path) -> str | None:
    """Render in a child process; None when the PNG was written, else why it was not."""
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root)] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    try:
        child = subprocess.run([sys.executable, "-m", __name__, str(scene_path), str(image_path)],
                               capture_output=True, text=True, env=env, timeout=RENDER_TIMEOUT)
    except subprocess.TimeoutExpired:
        return f"the offscreen renderer took more than {RENDER_TIMEOUT:.0f} s"
    if child.returncode == 0 and image_path.is_file():
        return None
    lines = [line for line in (child.stderr or "").splitlines() if line.strip()]
    return (f"the offscreen renderer failed (exit code {child.returncode}"
            + (f": {lines[-1].strip()}" if lines else "") + "); Open3D's renderer needs EGL "
            "or Vulkan (Debian: libegl1 libgl1 libvulkan1 mesa-vulkan-drivers)")


if __name__ == "__main__":
    render_preview(sys.argv[1], sys.argv[2])
