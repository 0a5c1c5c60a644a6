"""Real training pairs from the real RGB-D sequences and scans in ../shared/assets.

The synthetic scenes teach geometry that real scans do not have (flat boxes, clean noise);
these pairs carry real sensor noise and real clutter, none of it from the 3DMatch test scenes:

- **TUM RGB-D sequences** (Kinect v1, motion-capture poses): disjoint windows of consecutive
  depth frames are fused by TSDF into fragments, as 3DMatch made its fragments. Motion
  capture is off by 1-5 cm and a few degrees against the depth, so each frame is first
  aligned to the frame before it by point-to-plane ICP started from the motion-capture motion
  (kept only when ICP converges close to it), and each fragment pair's ground truth is the
  motion-capture motion refined by ICP of the two fragments (again kept only when close).
- **Single real scans** (PCL's Kinect frames and laser scans of a hall, UW RGB-D Scenes v2's
  fused scene 03): two overlapping slabs cut from one scan (from a room-sized window of the
  hall), each voxelised on its own grid and moved into a frame of its own: exact ground
  truth, real noise and clutter.

Output: the 3DMatch fragment layout the trainer reads (`<scene>/cloud_bin_<i>.ply`, gt.log
of the pairs above the overlap floor, gt_overlap.log, gt.info), one scene per sequence or
scan, deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ..io_formats import FragmentPairs, read_gt_log
from .fragments import Fragment, FragmentFusion, pair_ground_truth, voxelise
from .writers import write_fragment, write_pair_files

TSDF_VOXEL = 0.01            # metres, as the synthetic fragments
FRAGMENT_VOXEL = 0.025       # 3DMatch / PREDATOR fragments
OVERLAP_RADIUS = 0.0375
MIN_OVERLAP = 0.1
FUSION_DEPTH_MAX = 3.0       # Open3D's reconstruction system
#: An ICP refinement is kept only when it stays this close to the motion-capture start.
MAX_REFINE_SHIFT, MAX_REFINE_DEGREES = 0.08, 5.0
ICP_FRAME_VOXEL = 0.02


@dataclass(frozen=True)
class TumSequence:
    """A TUM RGB-D depth sequence: the frames' files, camera-to-world poses, intrinsics."""
    name: str
    depth_files: list[Path]
    poses: list[np.ndarray]
    intrinsic: np.ndarray      # 3x3
    depth_scale: float         # raw units per metre (TUM: 5000)
    frames_per_fragment: int


def _tum_pose(values: np.ndarray) -> np.ndarray:
    """tx ty tz qx qy qz qw -> 4x4 camera-to-world."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(values[3:7]).as_matrix()
    pose[:3, 3] = values[:3]
    return pose


def _intrinsic(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def tum_fr1_rpy(folder: Path, frames_per_fragment: int = 25) -> TumSequence:
    """fr1/rpy as in ../shared/assets/tum_fr1_rpy (every 2nd frame, so 25 frames span the
    50 frames of a 3DMatch fragment); poses: the nearest motion-capture sample."""
    stamps = np.loadtxt(folder / "groundtruth.txt", comments="#")
    files = sorted((folder / "depth").glob("*.png"))
    times = np.array([float(f.stem) for f in files])
    nearest = np.abs(stamps[:, :1] - times[None, :]).argmin(0)
    poses = [_tum_pose(stamps[row, 1:]) for row in nearest]
    return TumSequence("tum-fr1-rpy", files, poses, _intrinsic(517.3, 516.5, 318.6, 255.3),
                       5000.0, frames_per_fragment)


def tum_fr3_cabinet(folder: Path, frames_per_fragment: int = 8) -> TumSequence:
    """fr3/cabinet keyframes (0.67 s apart) with their own pose rows."""
    rows = np.loadtxt(folder / "truth_cam_poses.txt")
    files = sorted((folder / "depth_imgs").glob("*_depth_raw.png"))
    if len(files) != len(rows):
        raise ValueError(f"{folder}: {len(files)} depth images but {len(rows)} pose rows")
    return TumSequence("tum-fr3-cabinet", files, [_tum_pose(r[1:]) for r in rows],
                       _intrinsic(535.4, 539.2, 320.1, 247.6), 5000.0, frames_per_fragment)


def _depth_cloud(depth: np.ndarray, intrinsic: np.ndarray, depth_scale: float,
                 voxel: float) -> o3d.geometry.PointCloud:
    image = o3d.geometry.Image(np.ascontiguousarray(depth))
    camera = o3d.camera.PinholeCameraIntrinsic(depth.shape[1], depth.shape[0], intrinsic)
    cloud = o3d.geometry.PointCloud.create_from_depth_image(image, camera, depth_scale=depth_scale,
                                                            depth_trunc=FUSION_DEPTH_MAX)
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return cloud


def _close(motion: np.ndarray, start: np.ndarray) -> bool:
    delta = np.linalg.inv(start) @ motion
    degrees = np.degrees(Rotation.from_matrix(delta[:3, :3]).magnitude())
    return bool(np.linalg.norm(delta[:3, 3]) < MAX_REFINE_SHIFT and degrees < MAX_REFINE_DEGREES)


def refine(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, start: np.ndarray,
           distances: tuple[float, ...], min_fitness: float) -> np.ndarray:
    """Point-to-plane ICP (coarse to fine) from `start`; `start` itself when ICP ends far
    from it or matches too little (the motion-capture motion is then the better guess)."""
    reg = o3d.pipelines.registration
    motion = start
    for distance in distances:
        result = reg.registration_icp(source, target, distance, motion,
                                      reg.TransformationEstimationPointToPlane(),
                                      reg.ICPConvergenceCriteria(max_iteration=30))
        motion = result.transformation
    return motion if result.fitness >= min_fitness and _close(motion, start) else start


def fuse_fragment(sequence: TumSequence, frames: range) -> tuple[Fragment, np.ndarray]:
    """One fragment in the camera frame of its first frame, and that frame's world pose."""
    intrinsic = sequence.intrinsic
    fusion = FragmentFusion(intrinsic, TSDF_VOXEL, FUSION_DEPTH_MAX)
    to_mm = 1000.0 / sequence.depth_scale
    local = np.eye(4)
    previous = None
    first = sequence.poses[frames[0]]
    for index in frames:
        raw = np.asarray(o3d.io.read_image(str(sequence.depth_files[index])))
        cloud = _depth_cloud(raw, intrinsic, sequence.depth_scale, ICP_FRAME_VOXEL)
        if previous is not None:
            prev_index, prev_cloud, prev_local = previous
            start = np.linalg.inv(sequence.poses[prev_index]) @ sequence.poses[index]
            local = prev_local @ refine(cloud, prev_cloud, start, (0.05, 0.02), 0.5)
        else:
            local = np.linalg.inv(first) @ sequence.poses[index]
        fusion.integrate(np.round(raw * to_mm).astype(np.uint16),
                         np.zeros(raw.shape + (3,), np.uint8), local)
        previous = (index, cloud, local)
    return fusion.extract(FRAGMENT_VOXEL), first


def _legacy(fragment: Fragment) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fragment.points.astype(np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(fragment.normals.astype(np.float64))
    return cloud


def write_scene(folder: Path, fragments: list[Fragment], poses: list[np.ndarray],
                refine_pairs: bool) -> int:
    """The 3DMatch layout of one scene from fragments and their fragment-to-world poses;
    with `refine_pairs` each overlapping pair's motion is refined by fragment ICP. Returns
    the number of training pairs (overlap above MIN_OVERLAP)."""
    folder.mkdir(parents=True, exist_ok=True)
    for index, fragment in enumerate(fragments):
        write_fragment(folder / f"cloud_bin_{index}.ply", fragment)
    clouds = [_legacy(f) for f in fragments] if refine_pairs else []
    transforms, infos, overlaps = {}, {}, {}
    for (i, j), truth in pair_ground_truth(fragments, poses, OVERLAP_RADIUS).items():
        if refine_pairs and truth.overlap > MIN_OVERLAP:
            motion = refine(clouds[j], clouds[i], truth.transformation, (0.05, 0.025), 0.2)
            truth = pair_ground_truth([fragments[i], fragments[j]], [np.eye(4), motion],
                                      OVERLAP_RADIUS)[(0, 1)]
        transforms[(i, j)], infos[(i, j)], overlaps[(i, j)] = (truth.transformation,
                                                               truth.information, truth.overlap)
    write_pair_files(folder, FragmentPairs(len(fragments), transforms),
                     FragmentPairs(len(fragments), infos), overlaps, MIN_OVERLAP)
    return sum(o > MIN_OVERLAP for o in overlaps.values())


def build_tum_scene(sequence: TumSequence, out: Path) -> int:
    """Fuse a TUM sequence into fragments and write its scene; returns its pair count."""
    step = sequence.frames_per_fragment
    fused = [fuse_fragment(sequence, range(start, start + step))
             for start in range(0, len(sequence.depth_files) - step + 1, step)]
    return write_scene(out / sequence.name, [f for f, _ in fused], [p for _, p in fused],
                       refine_pairs=True)


def scan_slabs(points: np.ndarray, rng: np.random.Generator, pairs: int, vertical: int = 1,
               window: float | None = None) -> tuple[list[Fragment], list[np.ndarray]]:
    """`pairs` overlapping slab pairs of one scan and each slab's slab-to-scan pose. Along a
    random horizontal direction (`vertical`: the scan's up axis, y in camera frames) the
    first slab keeps the lower share (55-80 %), the second the upper; each is voxelised on a
    grid of its own (random offset) and moved into a frame of its own by a random rigid
    motion. With `window` (metres) each pair is cut from the points within that horizontal
    distance of a random scan point, so a scan of a whole hall gives fragments of room size.
    Scans carry no normals, so the slabs' normals are a placeholder (+z); training reads the
    points only."""
    across, along = (axis for axis in range(3) if axis != vertical)
    fragments, poses = [], []
    for _ in range(pairs):
        part = points if window is None else _window(points, rng, (across, along), window)
        angle, keep = rng.uniform(0, 2 * np.pi), rng.uniform(0.55, 0.8)
        heights = part[:, across] * np.cos(angle) + part[:, along] * np.sin(angle)
        low, high = np.quantile(heights, [keep, 1 - keep])
        for mask in (heights <= low, heights >= high):
            offset = rng.uniform(0, FRAGMENT_VOXEL, 3)
            chosen = part[mask] + offset
            normals = np.tile([0.0, 0.0, 1.0], (len(chosen), 1))
            slab = voxelise(chosen, np.zeros_like(chosen), normals, FRAGMENT_VOXEL)
            motion = np.eye(4)     # scan -> slab frame
            motion[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
            motion[:3, 3] = rng.normal(size=3) * 0.3
            moved = (slab.points - offset) @ motion[:3, :3].T + motion[:3, 3]
            fragments.append(Fragment(moved.astype(np.float32), slab.colors, slab.normals))
            poses.append(np.linalg.inv(motion))
    return fragments, poses


def _window(points: np.ndarray, rng: np.random.Generator, horizontal: tuple[int, int],
            radius: float) -> np.ndarray:
    """The points within `radius` (horizontally) of a random one of them."""
    offsets = points[:, horizontal] - points[rng.integers(len(points)), horizontal]
    return points[np.einsum("ij,ij->i", offsets, offsets) < radius ** 2]


@dataclass(frozen=True)
class RealScan:
    """A real single scan of ../shared/assets cut into slab pairs (`scan_slabs`): its path in
    the assets folder, its up axis, the window radius for scans larger than a room."""
    path: str
    vertical: int = 1
    window: float | None = None


def build_scan_scene(name: str, cloud_path: Path, out: Path, pairs: int, seed: int,
                     vertical: int = 1, window: float | None = None) -> int:
    """Slab pairs of one real scan as a scene (exact ground truth); returns its pair count."""
    points = np.asarray(o3d.io.read_point_cloud(str(cloud_path)).points)
    points = points[np.isfinite(points).all(1)]
    if len(points) < 1000:
        raise ValueError(f"{cloud_path}: {len(points)} finite points; not a usable scan")
    fragments, poses = scan_slabs(points, np.random.default_rng(seed), pairs, vertical, window)
    return write_scene(out / name, fragments, poses, refine_pairs=False)


#: The real single scans of ../shared/assets cut into slab pairs: PCL's Kinect frames (camera
#: frames, y vertical), its two laser scans of one hall (z up, 29 x 14 m: cut into windows of
#: 2.5 m radius) and UW RGB-D Scenes v2's fused cloud of scene 03 (y vertical).
REAL_SCANS = {"pcl-office1": RealScan("pcl_real_scans/office1.pcd"),
              "pcl-table-mug": RealScan("pcl_real_scans/table_scene_mug_stereo_textured.pcd"),
              **{f"pcl-capture{k}": RealScan(f"pcl_real_scans/pairwise/capture000{k}.pcd")
                 for k in range(1, 6)},
              **{f"pcl-room-scan{k}": RealScan(f"pcl_real_scans/room_scan{k}.pcd", 2, 2.5)
                 for k in (1, 2)},
              "uw-scene03": RealScan("object_meshes/rgbd_scenes_v2_real/03_ascii.ply")}
SLAB_PAIRS_PER_SCAN = 6


def asset_sequences(assets: Path) -> list[TumSequence]:
    """The TUM scenes: fr1/rpy in 25-frame fragments, the same from frame 12 on and in
    15-frame fragments (different fragment boundaries, no pair shares a frame), and the fr3
    cabinet keyframes (sorted last by name: the scene a training run holds out)."""
    rpy = tum_fr1_rpy(assets / "tum_fr1_rpy")
    return [rpy,
            replace(rpy, name="tum-fr1-rpy-o12", depth_files=rpy.depth_files[12:], poses=rpy.poses[12:]),
            replace(rpy, name="tum-fr1-rpy-w15", frames_per_fragment=15),
            tum_fr3_cabinet(assets / "tum_fr3_cabinet_keyframes")]


def build_asset_scenes(assets: str | Path, out: str | Path, progress: bool = False) -> dict[str, int]:
    """Every real training scene of ../shared/assets into `out` (3DMatch layout); scenes
    already written (their gt.log present) are kept. Returns the pair count per scene."""
    assets, out = Path(assets), Path(out)
    folders = ("tum_fr1_rpy", "tum_fr3_cabinet_keyframes", "pcl_real_scans", "object_meshes")
    if not all((assets / folder).is_dir() for folder in folders):
        raise ValueError(f"{assets} is not the assets folder (expected {', '.join(folders)} "
                         "in it, as in ../shared/assets)")
    sequences = asset_sequences(assets)
    counts: dict[str, int] = {}
    with tqdm(total=len(sequences) + len(REAL_SCANS), desc="real scenes", unit="scene",
              disable=None if progress else True) as bar:
        def build(name: str, make, *args) -> None:
            gt_log = out / name / "gt.log"
            counts[name] = len(read_gt_log(gt_log).matrices) if gt_log.is_file() else make(*args)
            bar.update()
        for sequence in sequences:
            build(sequence.name, build_tum_scene, sequence, out)
        for index, (name, scan) in enumerate(REAL_SCANS.items()):
            build(name, build_scan_scene, name, assets / scan.path, out, SLAB_PAIRS_PER_SCAN,
                  index, scan.vertical, scan.window)
    return counts
