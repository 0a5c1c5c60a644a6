"""Input discovery and validation: RGB-D sequence folders and fragment folders.

RGB-D layouts (Redwood, Open3D reconstruction system, the synthetic generator): a folder with
`color/` (or `image/`, `rgb/`) and `depth/` of JPEG/PNG images paired by file stem (or by
order when the two folders use different names), and optionally `camera_intrinsic.json`
(Open3D PinholeCameraIntrinsic JSON; PrimeSense default otherwise). Fragment layout (3DMatch):
a folder of `*.ply` point clouds, e.g. `cloud_bin_0.ply ...`, in natural-number order.
Every problem is a ValueError that names the file and the fix.
"""
from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from o3d_geotr.api import MIN_INPUT_POINTS
from o3d_geotr.inputs import finite_cloud
from pipelines.ply_files import check_ply_complete

from .config import ReconstructionConfig
from .depth_range import auto_depth_max, sample_frame_indices

COLOR_FOLDERS = ("color", "image", "rgb")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
IMAGE_SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")
# Median depth of the first frame must fall here (metres) for the depth scale to be plausible.
PLAUSIBLE_MEDIAN_DEPTH = (0.2, 15.0)
# Warn when more of the first view than this lies beyond depth_max (set, or chosen by "auto"
# for the whole sequence); the warning suggests a value for this view.
FAR_DEPTH_SHARE = 0.5
# A fragment wider than this many voxels is in another unit than metres (a 4 m room in
# millimetres is 80 000 voxels of 5 cm across); 1 km at the default voxel.
MAX_VOXELS_ACROSS = 20_000
LAYOUT_HELP = ("expected an RGB-D folder (color/ or image/ with depth/, JPEG/PNG, optional "
               "camera_intrinsic.json) or a folder of fragment point clouds (*.ply)")


@dataclass(frozen=True, eq=False)
class RGBDSequence:
    """A validated RGB-D sequence: paired colour/depth files and camera intrinsics."""

    root: Path
    color_files: tuple[Path, ...]
    depth_files: tuple[Path, ...]
    intrinsic: o3d.camera.PinholeCameraIntrinsic
    intrinsic_source: str
    depth_scale: float
    depth_max: float       # metres: the config's, or the one "auto" chose (depth_range.py)

    def __len__(self) -> int:
        return len(self.color_files)

    def __reduce__(self):
        """Picklable (Open3D's intrinsic is not), so fragments can be made in worker
        processes."""
        k = self.intrinsic
        return _rebuild_sequence, (self.root, self.color_files, self.depth_files,
                                   (k.width, k.height, k.intrinsic_matrix.tolist()),
                                   self.intrinsic_source, self.depth_scale, self.depth_max)


def _rebuild_sequence(root: Path, color_files: tuple[Path, ...], depth_files: tuple[Path, ...],
                      intrinsic: tuple[int, int, list], intrinsic_source: str,
                      depth_scale: float, depth_max: float) -> RGBDSequence:
    width, height, matrix = intrinsic
    camera = o3d.camera.PinholeCameraIntrinsic(width, height, np.asarray(matrix))
    return RGBDSequence(root, color_files, depth_files, camera, intrinsic_source, depth_scale,
                        depth_max)


@dataclass(frozen=True, eq=False)
class FragmentSet:
    """A validated folder of fragment point clouds (3DMatch layout), with the clouds as read
    (their NaN/inf points dropped)."""

    root: Path
    files: tuple[Path, ...]
    clouds: tuple[o3d.geometry.PointCloud, ...]

    def __len__(self) -> int:
        return len(self.files)


def natural_key(path: Path) -> list[Any]:
    """Sort key that orders `cloud_bin_2` before `cloud_bin_10`."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def _image_files(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                  key=natural_key)


def _check_signature(path: Path) -> None:
    with open(path, "rb") as handle:
        head = handle.read(8)
    if not head.startswith(IMAGE_SIGNATURES):
        raise ValueError(f"{path} is not a readable PNG or JPEG image (bad or empty file); "
                         "replace it or remove it together with its colour/depth partner")


def _pair_files(colors: list[Path], depths: list[Path]) -> tuple[tuple[Path, ...],
                                                                  tuple[Path, ...]]:
    """Pair colour and depth images by stem, or by order if the folders share no stem."""
    color_by_stem = {p.stem: p for p in colors}
    depth_by_stem = {p.stem: p for p in depths}
    shared = set(color_by_stem) & set(depth_by_stem)
    if not shared and len(colors) == len(depths):
        return tuple(colors), tuple(depths)
    lacking_depth = sorted(set(color_by_stem) - shared)
    if lacking_depth:
        raise ValueError(f"{color_by_stem[lacking_depth[0]]} has no depth image of the same name "
                         f"({len(lacking_depth)} colour image(s) lack one); add the depth "
                         "image or remove the colour image")
    lacking_color = sorted(set(depth_by_stem) - shared)
    if lacking_color:
        raise ValueError(f"{depth_by_stem[lacking_color[0]]} has no colour image of the same "
                         f"name ({len(lacking_color)} depth image(s) lack one); add the colour "
                         "image or remove the depth image")
    stems = [p.stem for p in colors]
    return tuple(colors), tuple(depth_by_stem[s] for s in stems)


def read_color(path: Path) -> o3d.geometry.Image:
    """Read a colour image as 8-bit, 3 channels (grey and RGBA converted)."""
    image = o3d.io.read_image(str(path))
    if image.is_empty():
        raise ValueError(f"{path} could not be decoded as an image; replace the file")
    pixels = np.asarray(image)
    if pixels.dtype != np.uint8:
        raise ValueError(f"{path} is a {pixels.dtype} image; colour images must be 8-bit")
    if pixels.ndim == 2:
        pixels = np.repeat(pixels[:, :, None], 3, axis=2)
    return o3d.geometry.Image(np.ascontiguousarray(pixels[:, :, :3]))


def read_depth(path: Path) -> o3d.geometry.Image:
    """Read a single-channel 16-bit depth image."""
    image = o3d.io.read_image(str(path))
    if image.is_empty():
        raise ValueError(f"{path} could not be decoded as an image; replace the file")
    pixels = np.asarray(image)
    if pixels.ndim != 2 or pixels.dtype != np.uint16:
        channels = 1 if pixels.ndim == 2 else pixels.shape[2]
        raise ValueError(f"{path} is not a single-channel 16-bit depth image ({channels} "
                         f"channel(s) of {pixels.dtype}); save depth as uint16 PNG")
    return image


def _read_intrinsic(root: Path, config: ReconstructionConfig) -> tuple[
        o3d.camera.PinholeCameraIntrinsic, str]:
    path = Path(config.input.path_intrinsic) if config.input.path_intrinsic else (
        root / "camera_intrinsic.json")
    if not path.exists():
        if config.input.path_intrinsic:
            raise ValueError(f"intrinsics file {path} (config path_intrinsic) does not exist")
        default = o3d.camera.PinholeCameraIntrinsicParameters.PrimeSenseDefault
        return o3d.camera.PinholeCameraIntrinsic(default), "PrimeSense default (640x480, f=525)"
    intrinsic = o3d.io.read_pinhole_camera_intrinsic(str(path))
    fx, fy = intrinsic.get_focal_length()
    if intrinsic.width <= 0 or intrinsic.height <= 0 or fx <= 0 or fy <= 0:
        raise ValueError(f"{path} is not an Open3D PinholeCameraIntrinsic JSON with positive "
                         "width, height and focal lengths")
    return intrinsic, str(path)


def read_frame(sequence: RGBDSequence, index: int) -> tuple[o3d.geometry.Image,
                                                            o3d.geometry.Image]:
    """Colour and depth of frame `index`, checked to match each other and the intrinsics."""
    color_path, depth_path = sequence.color_files[index], sequence.depth_files[index]
    color, depth = read_color(color_path), read_depth(depth_path)
    color_size = np.asarray(color).shape[1::-1]
    depth_size = np.asarray(depth).shape[1::-1]
    if color_size != depth_size:
        raise ValueError(f"{color_path} is {color_size[0]}x{color_size[1]} but {depth_path} is "
                         f"{depth_size[0]}x{depth_size[1]}; colour and depth must be registered "
                         "images of the same size")
    intrinsic_size = (sequence.intrinsic.width, sequence.intrinsic.height)
    if intrinsic_size != depth_size:
        raise ValueError(f"intrinsics ({sequence.intrinsic_source}) are for "
                         f"{intrinsic_size[0]}x{intrinsic_size[1]} images but {depth_path} is "
                         f"{depth_size[0]}x{depth_size[1]}; pass the right camera_intrinsic.json")
    return color, depth


def _depth_max(depth_files: tuple[Path, ...], depth_scale: float,
               config: ReconstructionConfig) -> float:
    """The config's depth_max, or for "auto" the one chosen from sampled frames."""
    if config.input.depth_max != "auto":
        return float(config.input.depth_max)
    depths = [np.asarray(read_depth(depth_files[i])) / depth_scale
              for i in sample_frame_indices(len(depth_files))]
    chosen = auto_depth_max(depths, config.input.depth_min)
    if config.input.depth_min >= chosen:
        raise ValueError(f"depth_min {config.input.depth_min} must be below depth_max (auto chose "
                         f"{chosen} m); lower depth_min or set depth_max")
    return chosen


def _check_depth_scale(sequence: RGBDSequence) -> None:
    depth_path = sequence.depth_files[0]
    _, depth = read_frame(sequence, 0)
    values = np.asarray(depth)
    valid = values[values > 0]
    if valid.size < 0.05 * values.size:
        raise ValueError(f"{depth_path} has almost no valid depth ({valid.size} of "
                         f"{values.size} pixels): a truncated, blank or non-depth image?")
    metres = valid / sequence.depth_scale
    median = float(np.median(metres))
    low, high = PLAUSIBLE_MEDIAN_DEPTH
    if not low <= median <= high:
        raise ValueError(f"{depth_path}: median depth is {median:.3g} m with depth_scale "
                         f"{sequence.depth_scale:g}; expected {low}-{high} m for an indoor RGB-D "
                         "scan. Set depth_scale to the depth units per metre (1000 for "
                         "millimetre PNGs, 5000 for TUM)")
    beyond = float(np.mean(metres > sequence.depth_max))
    if beyond > FAR_DEPTH_SHARE:   # plausible units, far view: odometry and fusion lose it
        warnings.warn(f"{depth_path}: {beyond:.0%} of its depth is beyond depth_max "
                      f"{sequence.depth_max} m and ignored by odometry and fusion; for a large "
                      f"room raise depth_max, e.g. to {np.percentile(metres, 90):.1f} m (90 % "
                      "of this view), within your sensor's reliable range", stacklevel=2)


def discover_rgbd_sequence(root: str | Path, config: ReconstructionConfig) -> RGBDSequence:
    """Find and validate the colour/depth pairs and intrinsics of an RGB-D folder."""
    root = Path(root)
    color_dir = next((root / name for name in COLOR_FOLDERS if (root / name).is_dir()), None)
    if color_dir is None:
        raise ValueError(f"{root} has depth/ but no colour folder ({'/, '.join(COLOR_FOLDERS)}/): "
                         "fragments fuse colour and depth pairs, as in Open3D's reconstruction "
                         "system; put the colour images in one of them (a folder of fragment "
                         ".ply files needs no images)")
    colors, depths = _image_files(color_dir), _image_files(root / "depth")
    if not colors or not depths:
        empty = color_dir if not colors else root / "depth"
        raise ValueError(f"{empty} holds no JPEG/PNG images; {LAYOUT_HELP}")
    color_files, depth_files = _pair_files(colors, depths)
    for path in color_files + depth_files:
        _check_signature(path)
    intrinsic, source = _read_intrinsic(root, config)
    depth_scale = float(config.input.depth_scale)
    sequence = RGBDSequence(root, color_files, depth_files, intrinsic, source, depth_scale,
                            _depth_max(depth_files, depth_scale, config))
    _check_depth_scale(sequence)
    return sequence


def discover_fragments(root: str | Path) -> FragmentSet:
    """Find the fragment point clouds of a 3DMatch-layout folder (at least two)."""
    root = Path(root)
    files = sorted(root.glob("*.ply"), key=natural_key)
    if len(files) < 2:
        found = f"only {files[0]}" if files else "no *.ply file"
        raise ValueError(f"{root} holds {found}; multiway registration needs at least two "
                         "fragment point clouds")
    # Read before anything is written: a cut-short file, one without a finite point or one
    # too small to register stops the run, and the run uses these clouds.
    clouds = tuple(read_fragment(path) for path in files)
    for path, cloud in zip(files, clouds):
        if len(cloud.points) < MIN_INPUT_POINTS:
            raise ValueError(f"{path} has only {len(cloud.points)} points; registering a "
                             f"fragment needs at least {MIN_INPUT_POINTS}: remove it from the "
                             f"folder or merge it into a neighbouring fragment")
    return FragmentSet(root, tuple(files), clouds)


def _check_fragment_units(fragments: FragmentSet, voxel: float) -> None:
    """ValueError naming the first fragment wider than MAX_VOXELS_ACROSS voxels: fragments are
    read in metres, and such a one is in millimetres (or a survey too large for `voxel`)."""
    for path, cloud in zip(fragments.files, fragments.clouds):
        span = float(np.max(cloud.get_max_bound() - cloud.get_min_bound()))
        if span / voxel > MAX_VOXELS_ACROSS:
            raise ValueError(
                f"{path} spans {span:.0f} units, {span / voxel:.0f} voxels of voxel_size "
                f"{voxel} across: fragments are read in metres, and this looks like "
                f"millimetres (a room spans 3-10 m); convert the fragments to metres, or, for a "
                f"survey this large, raise voxel_size")


def discover_input(root: str | Path, config: ReconstructionConfig) -> RGBDSequence | FragmentSet:
    """Classify and validate INPUT as an RGB-D sequence or a fragment folder."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"input {root} is not a folder; {LAYOUT_HELP}")
    if (root / "depth").is_dir():
        return discover_rgbd_sequence(root, config)
    if any(root.glob("*.ply")):
        fragments = discover_fragments(root)
        _check_fragment_units(fragments, config.registration.voxel_size)
        return fragments
    if not any(root.iterdir()):
        raise ValueError(f"input folder {root} is empty; {LAYOUT_HELP}")
    raise ValueError(f"input folder {root} has no depth/ folder and no *.ply files; "
                     f"{LAYOUT_HELP}")


def read_fragment(path: Path) -> o3d.geometry.PointCloud:
    """Read a fragment point cloud without its NaN/inf points (a warning says how many);
    raise ValueError naming the file if it is cut short or has no finite points."""
    check_ply_complete(path)
    cloud = o3d.io.read_point_cloud(str(path))
    if cloud.is_empty():
        raise ValueError(f"{path} could not be read as a point cloud or has no points")
    return finite_cloud(cloud, str(path))[0]
