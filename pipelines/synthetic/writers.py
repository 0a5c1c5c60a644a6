"""Files of a synthetic scene in the layouts Open3D's reconstruction system and 3DMatch use.

Images go through Open3D's PNG writer (deterministic bytes); point clouds and meshes through
Open3D's PLY writers via a temporary name (atomic); text formats through
`pipelines.io_formats`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from ..atomic import atomic_path
from ..io_formats import FragmentPairs, write_gt_info, write_gt_log, write_overlap_log
from .fragments import Fragment
from .primitives import TriangleSoup

FRAME_NAME = "{:06d}.png"
EMPTY_PLY = ("ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
             "property float y\nproperty float z\nend_header\n")
PNG_COMPRESSION = 1  # zlib level: noisy colour barely compresses, level 1 is 3x faster than 6


def depth_to_millimetres(depth: np.ndarray) -> np.ndarray:
    """Metres (0 or inf where missing) to uint16 millimetres (0 = missing, as Open3D reads)."""
    mm = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0.0)
    return np.where(mm <= np.iinfo(np.uint16).max, mm, 0).astype(np.uint16)


def color_to_uint8(color: np.ndarray) -> np.ndarray:
    return np.clip(np.round(color * 255.0), 0, 255).astype(np.uint8)


def write_frame(scene_dir: Path, index: int, color: np.ndarray, depth_mm: np.ndarray) -> None:
    """color/<index>.png (8-bit RGB) and depth/<index>.png (16-bit millimetres)."""
    for folder, image in (("color", color), ("depth", depth_mm)):
        with atomic_path(scene_dir / folder / FRAME_NAME.format(index)) as tmp:
            if not o3d.io.write_image(str(tmp), o3d.geometry.Image(np.ascontiguousarray(image)),
                                      PNG_COMPRESSION):
                raise OSError(f"could not write {tmp}")


def write_fragment(path: Path, fragment: Fragment) -> None:
    """cloud_bin_<i>.ply: binary PLY with float positions and normals, uchar colours.

    A fragment that saw nothing (all frames through a window) is a valid PLY with no points
    (Open3D's writer refuses empty clouds).
    """
    with atomic_path(path) as tmp:
        if not len(fragment.points):
            tmp.write_text(EMPTY_PLY)
        elif not o3d.t.io.write_point_cloud(str(tmp), fragment.to_tensor_point_cloud()):
            raise OSError(f"could not write {tmp}")


def write_mesh(path: Path, soup: TriangleSoup) -> None:
    """The ground-truth scene mesh; every face has its own vertices, so colours are exact."""
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(soup.vertices),
                                     o3d.utility.Vector3iVector(soup.triangles))
    vertex_colors = np.zeros((len(soup.vertices), 3))
    vertex_colors[soup.triangles.ravel()] = np.repeat(soup.colors, 3, axis=0)
    mesh.vertex_colors = o3d.utility.Vector3dVector(vertex_colors)
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          write_vertex_normals=False):
            raise OSError(f"could not write {tmp}")


def write_pair_files(folder: Path, transforms: FragmentPairs, infos: FragmentPairs,
                     overlaps: dict[tuple[int, int], float], low: float,
                     high: float = 1.0) -> None:
    """gt.log and gt.info of the pairs with low < overlap <= high, gt_overlap.log of all pairs."""
    chosen = [pair for pair in transforms.matrices if low < overlaps[pair] <= high]
    count = transforms.num_fragments
    write_gt_log(folder / "gt.log", FragmentPairs(
        count, {pair: transforms.matrices[pair] for pair in chosen}))
    write_gt_info(folder / "gt.info", FragmentPairs(
        count, {pair: infos.matrices[pair] for pair in chosen}))
    write_overlap_log(folder / "gt_overlap.log", overlaps)
