"""Real object meshes (ModelNet furniture, chairs, Stanford scans) as furniture and clutter.

A mesh folder (`../shared/assets/object_meshes`) holds groups of meshes, MESH_LAYOUT. Each
mesh is read once per folder: levelled (its group's up axis turned to z), simplified to at
most MAX_TRIANGLES triangles so that ray casting stays fast, and normalised to the unit box
[-0.5, 0.5] x [-0.5, 0.5] x [0, 1] (footprint centred, bottom at z = 0) with its proportions
kept beside it. Its category, from the file name, says how large it is drawn and where it
goes: furniture on the floor, small objects on table tops and shelf boards.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from .palette import FABRICS, FURNITURE, OBJECTS, Style

MESH_SUFFIXES = (".off", ".obj", ".ply")
MESH_LAYOUT = ("<folder>/<group>/**/<name>.off|.obj|.ply, e.g. modelnet_subset/sofa_0001.off, "
               "misc_furniture/kaolin_armchair.obj, stanford_scans/ppf_matching_reduced/"
               "bun_zipper_0.ply")
MAX_TRIANGLES = 3000
#: Vertex clustering to 1/CLUSTER_CELLS of the longest side comes before the quadric
#: decimation: it makes that ten times faster on the 100k-triangle scans, and its cells are
#: finer than the 2.5 cm fragment voxels on furniture up to 1.6 m.
CLUSTER_CELLS = 64

#: Up axis of each group, read off their side views: ModelNet and the RGB-D Scenes v2 models
#: are z-up, the Stanford scans and the OBJ chairs y-up; other groups are taken as z-up.
UP_AXIS = {"modelnet_subset": "z", "rgbd_scenes_v2_real": "z", "stanford_scans": "y",
           "misc_furniture": "y"}
#: Scans left in their camera's axes (tilted, no level floor): left out. `sofa_3_0_scaled`
#: is the same scanned sofa, levelled.
UNLEVELLED = frozenset({"sofa_small"})


@dataclass(frozen=True)
class SizeRule:
    """Drawn height range and cap on the longest side (m), floor or support, palette styles."""

    height: tuple[float, float]
    longest: float
    floor: bool
    styles: tuple[Style, ...]


#: Category of a mesh: the first of these keywords in its file name.
CATEGORIES: dict[str, SizeRule] = {
    "armchair": SizeRule((0.8, 1.0), 1.0, True, FABRICS),
    "chair": SizeRule((0.8, 1.0), 0.9, True, FABRICS),
    "sofa": SizeRule((0.75, 0.95), 2.0, True, FABRICS),
    "bathtub": SizeRule((0.5, 0.62), 1.8, True, FURNITURE),
    "desk": SizeRule((0.72, 0.78), 1.8, True, FURNITURE),
    "table": SizeRule((0.4, 0.78), 1.8, True, FURNITURE),
    "monitor": SizeRule((0.3, 0.4), 0.4, False, OBJECTS),
}
#: Any other mesh (the Stanford scans: figurines) is a small object, 10-40 cm.
SMALL_OBJECT = SizeRule((0.1, 0.3), 0.4, False, OBJECTS)


@dataclass(frozen=True, eq=False)
class MeshAsset:
    """A levelled mesh in the unit box, its proportions (longest side 1) and size rule.

    `colors`: one RGB per triangle (from the file's vertex colours), or None for a palette
    colour.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray | None
    proportions: np.ndarray
    rule: SizeRule

    def draw_size(self, rng: np.random.Generator, max_height: float = np.inf) -> np.ndarray:
        """Size (w, d, h) of one uniform scaling inside the rule's height range and cap."""
        height = min(rng.uniform(*self.rule.height), max_height)
        return self.proportions * min(height / self.proportions[2], self.rule.longest)


@dataclass(frozen=True)
class MeshLibrary:
    """The usable meshes of a folder, split into floor furniture and small objects."""

    floor: tuple[MeshAsset, ...]
    small: tuple[MeshAsset, ...]

    def pick(self, rng: np.random.Generator, floor: bool) -> MeshAsset:
        """A uniformly drawn floor asset (`floor`) or small one; that kind must not be empty."""
        assets = self.floor if floor else self.small
        return assets[rng.integers(len(assets))]


def mesh_files(folder: str | Path) -> list[Path]:
    """The mesh files below `folder`, sorted; a clear ValueError if there are none."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in MESH_SUFFIXES
                   and p.is_file()) if folder.is_dir() else []
    if not files:
        state = "has no .off/.obj/.ply meshes" if folder.is_dir() else "is not a folder"
        raise ValueError(f"object meshes folder {folder} {state}; expected {MESH_LAYOUT}")
    return files


def category_rule(name: str) -> SizeRule:
    """The size rule of the first category keyword in the file name (else a small object)."""
    stem = name.lower()
    return next((rule for key, rule in CATEGORIES.items() if key in stem), SMALL_OBJECT)


def _read_obj(path: Path) -> o3d.geometry.TriangleMesh:
    """Vertices and fan-triangulated faces of an OBJ file: Open3D's reader skips every
    face with more than three corners (the armchair is all quads)."""
    vertices, triangles = [], []
    for line in path.read_text().splitlines():
        fields = line.split()
        if fields and fields[0] == "v":
            vertices.append([float(v) for v in fields[1:4]])
        elif fields and fields[0] == "f":
            corners = [int(f.split("/")[0]) for f in fields[1:]]
            corners = [c - 1 if c > 0 else len(vertices) + c for c in corners]
            triangles += [[corners[0], b, c] for b, c in zip(corners[1:-1], corners[2:])]
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array(vertices, float).reshape(-1, 3)),
        o3d.utility.Vector3iVector(np.array(triangles, np.int32).reshape(-1, 3)))


def _read_mesh(path: Path) -> o3d.geometry.TriangleMesh:
    """An OBJ through `_read_obj`, an OFF or PLY through Open3D's reader (quietly: a point
    cloud PLY reads as a mesh without triangles)."""
    if path.suffix.lower() == ".obj":
        return _read_obj(path)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return o3d.io.read_triangle_mesh(str(path))


def _level(vertices: np.ndarray, up: str) -> np.ndarray:
    """Turn a y-up mesh z-up by a rotation about x (y -> z, z -> -y); z-up stays."""
    if up == "y":
        return np.stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]], 1)
    return vertices


def _simplify(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """A few thousand triangles at most, none degenerate: vertex clustering above
    MAX_TRIANGLES, then quadric decimation to MAX_TRIANGLES where more than twice as many
    are left (the scans). Decimating less than that would eat thin parts such as chair legs.
    """
    mesh.remove_duplicated_vertices()
    if len(mesh.triangles) > MAX_TRIANGLES:
        voxel = np.ptp(np.asarray(mesh.vertices), 0).max() / CLUSTER_CELLS
        mesh = mesh.simplify_vertex_clustering(voxel)
    if len(mesh.triangles) > 2 * MAX_TRIANGLES:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=MAX_TRIANGLES)
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_unreferenced_vertices()
    return mesh


def _unit_box(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices moved and scaled into the unit box (footprint centred, bottom at z = 0), and
    the proportions of the bounding box (longest side 1)."""
    low, high = vertices.min(0), vertices.max(0)
    base = np.array([(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, low[2]])
    return (vertices - base) / (high - low), (high - low) / (high - low).max()


def load_asset(path: Path, root: Path) -> MeshAsset | None:
    """One mesh file as a MeshAsset; None for one without triangles, flat or unlevelled."""
    relative = path.relative_to(root)
    mesh = _read_mesh(path)
    if path.stem in UNLEVELLED or not mesh.has_triangles():
        return None
    up = UP_AXIS.get(relative.parts[0] if len(relative.parts) > 1 else "", "z")
    mesh.vertices = o3d.utility.Vector3dVector(_level(np.asarray(mesh.vertices), up))
    mesh = _simplify(mesh)
    vertices = np.asarray(mesh.vertices)
    if not len(mesh.triangles) or not (np.ptp(vertices, 0) > 0).all():
        return None
    triangles = np.asarray(mesh.triangles).astype(np.int64)
    colors = np.asarray(mesh.vertex_colors)[triangles].mean(1) if mesh.has_vertex_colors() \
        else None
    unit, proportions = _unit_box(vertices)
    return MeshAsset(relative.with_suffix("").as_posix(), unit, triangles, colors, proportions,
                     category_rule(path.stem))


@functools.lru_cache(maxsize=4)
def load_library(folder: str) -> MeshLibrary:
    """Every usable mesh below `folder`, read once per process (ValueError if none is)."""
    root = Path(folder)
    assets = [a for a in (load_asset(p, root) for p in mesh_files(root)) if a is not None]
    if not assets:
        raise ValueError(f"object meshes folder {folder} has no mesh with triangles; expected "
                         f"{MESH_LAYOUT}")
    return MeshLibrary(tuple(a for a in assets if a.rule.floor),
                       tuple(a for a in assets if not a.rule.floor))
