"""Frame-to-frame odometry for the "fragments" stage: RGB-D odometry checked by depth ICP.

On views dominated by large plain walls with quantised depth, Open3D's hybrid (photometric +
geometric) odometry can slide centimetres per frame even when started at the true motion,
and a fragment fused with such a chain is bent beyond repair by later stages; point-to-plane
ICP on the two depth clouds, started from the odometry result, stays much closer there. So
each odometry result is checked by that ICP. Where the two disagree by more than
`odometry_icp_max_deviation`, colour referees (`photometric.py`), since ICP slides too where
the depth holds a motion weakly: the ICP result (and its geometric information matrix)
replaces the odometry result only if its photometric residual is not higher. Where they
agree the odometry result is kept (it also uses colour).

In motion directions the depth does not constrain (`degeneracy.py`) every result keeps only
`odometry_weak_information_share` of its information, so that in the fragment pose graph the
edges that do see them decide there; where two or more are weak (degenerate), a result
between consecutive frames takes the initial motion there. A keyframe loop closure (started
from the odometry chain, no motion prior) with any weak direction is dropped: the line
process cannot tell a slid one from a true one, and its other directions are no better
verified. Its weak directions are checked first with the two depth clouds placed by the
chain, which drops most such loop closures before their odometry runs. Figures:
docs/design.md, "Odometry check by depth ICP" and "Degenerate odometry".
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import open3d as o3d

from .config import ReconstructionConfig
from ..evaluation.motion_errors import rotation_error_degrees, translation_error
from .degeneracy import (down_weight_weak_directions, is_degenerate,
                         keep_initial_in_weak_directions, point_to_plane_information,
                         weak_directions)
from .inputs import RGBDSequence, read_frame
from .numerics import quantize_information, quantize_transform
from .photometric import photometric_residual

reg = o3d.pipelines.registration
odometry = o3d.pipelines.odometry

# Depth clouds for the check: voxel (metres), normal radius and ICP distance in voxels
# (2 cm: more accurate and faster than 1 cm; docs/design.md, "Odometry check by depth ICP").
CHECK_VOXEL = 0.02
NORMAL_RADIUS_VOXELS = 3
ICP_DISTANCE_VOXELS = 2.5
ICP_ITERATIONS = 30
# Depth clouds kept: a whole default fragment (100 frames), so keyframe pairs reuse them too.
CLOUD_CACHE_SIZE = 100
# RGB-D images kept (2.4 MB each at 640 x 480): consecutive pairs share a frame, and the
# colour check rereads both; a fragment's keyframes too (`image_cache_size`), as each
# is in a loop-closure pair with every other keyframe.
IMAGE_CACHE_SIZE = 4
# A frame whose depth cloud has fewer points cannot be registered (a sensor dropout):
# odometry to or from it is a failure, not an Open3D abort in the ICP check.
MIN_DEPTH_POINTS = 10


def read_rgbd_image(sequence: RGBDSequence, index: int) -> o3d.geometry.RGBDImage:
    """Frame `index` as an intensity RGBDImage for odometry (depth in metres, truncated)."""
    color, depth = read_frame(sequence, index)
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        color, depth, depth_scale=sequence.depth_scale, depth_trunc=sequence.depth_max,
        convert_rgb_to_intensity=True)


def depth_cloud(sequence: RGBDSequence, index: int, voxel: float = CHECK_VOXEL
                ) -> o3d.geometry.PointCloud:
    """Frame `index`'s depth as a point cloud voxelised at `voxel` metres, with normals
    (camera frame)."""
    _, depth = read_frame(sequence, index)
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        depth, sequence.intrinsic, depth_scale=sequence.depth_scale, depth_trunc=sequence.depth_max)
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=NORMAL_RADIUS_VOXELS * voxel, max_nn=30))
    return cloud


def _cached(cache: dict[int, Any], index: int, size: int, make: Callable[[], Any]) -> Any:
    """cache[index], made on a miss; the least recently used entry goes first."""
    value = cache.pop(index) if index in cache else make()
    cache[index] = value      # dicts keep insertion order: the last is the most recent
    if len(cache) > size:
        cache.pop(next(iter(cache)))
    return value


def image_cache_size(config: ReconstructionConfig) -> int:
    """RGB-D images to keep: all of a fragment's keyframes and a consecutive pair."""
    fragments = config.fragments
    keyframes = -(-int(fragments.n_frames_per_fragment) // int(fragments.n_keyframes_per_n_frame))
    return max(IMAGE_CACHE_SIZE, keyframes + 2)


def transform_deviation(a: np.ndarray, b: np.ndarray, radius: float = 1.0) -> float:
    """How far two rigid transforms move points within `radius` metres of the camera apart
    (translation difference + rotation angle x radius), in metres."""
    return translation_error(a, b) + np.radians(rotation_error_degrees(a, b)) * radius


def hybrid_rgbd_odometry(source: o3d.geometry.RGBDImage, target: o3d.geometry.RGBDImage,
                         sequence: RGBDSequence, init: np.ndarray, config: ReconstructionConfig
                         ) -> tuple[bool, np.ndarray, np.ndarray]:
    """Open3D's hybrid RGB-D odometry of two frames of `sequence` (`read_rgbd_image`):
    (success, source -> target, information). A non-finite result is a failure (identity,
    identity information): Open3D 0.20 reports success with an all-NaN transformation on
    some pairs (docs/design.md, "Odometry check by depth ICP")."""
    option = odometry.OdometryOption(depth_diff_max=config.odometry.depth_diff_max,
                                     depth_min=config.input.depth_min,
                                     depth_max=sequence.depth_max)
    success, transformation, information = odometry.compute_rgbd_odometry(
        source, target, sequence.intrinsic, init,
        odometry.RGBDOdometryJacobianFromHybridTerm(), option)
    transformation, information = np.asarray(transformation), np.asarray(information)
    if not (np.isfinite(transformation).all() and np.isfinite(information).all()):
        return False, np.identity(4), np.identity(6)
    return bool(success), transformation, information


class CheckedOdometry:
    """Odometry between frames of one sequence, with depth clouds kept for reuse."""

    def __init__(self, sequence: RGBDSequence, config: ReconstructionConfig):
        self.sequence, self.config = sequence, config
        self._clouds: dict[int, o3d.geometry.PointCloud] = {}
        self._images: dict[int, o3d.geometry.RGBDImage] = {}
        self._image_cache_size = image_cache_size(config)
        self.replaced = 0    # results where depth ICP replaced the RGB-D odometry
        self.icp_overruled = 0  # disagreements where colour kept the RGB-D odometry
        self.degenerate = 0  # results with motion directions taken from the initial motion
        self.weak_loop_closures = 0  # loop closures (no prior) failed for a weak direction

    def _cloud(self, index: int) -> o3d.geometry.PointCloud:
        return _cached(self._clouds, index, CLOUD_CACHE_SIZE,
                       lambda: depth_cloud(self.sequence, index))

    def _image(self, index: int) -> o3d.geometry.RGBDImage:
        return _cached(self._images, index, self._image_cache_size,
                       lambda: read_rgbd_image(self.sequence, index))

    def rgbd(self, source: int, target: int, init: np.ndarray) -> tuple[bool, np.ndarray, np.ndarray]:
        """`hybrid_rgbd_odometry` of frames `source` -> `target` (cached images)."""
        return hybrid_rgbd_odometry(self._image(source), self._image(target), self.sequence,
                                    init, self.config)

    def __call__(self, source: int, target: int, init: np.ndarray, init_is_prior: bool = True
                 ) -> tuple[bool, np.ndarray, np.ndarray]:
        """Checked odometry (success, source -> target, information), quantised for
        reproducible files. `init_is_prior`: `init` is a motion prior, taken in degenerate
        directions; else (a loop closure started from a drifting chain) a result with a weak
        direction, at `init` or at the result, cannot be verified and is a failure. The
        information is down-weighted along every weak direction. A frame without depth
        (fewer than MIN_DEPTH_POINTS points) fails."""
        failure = False, np.identity(4), np.identity(6)
        depth_points = min(len(self._cloud(i).points) for i in (source, target))
        if depth_points < MIN_DEPTH_POINTS:
            return failure
        if not init_is_prior and self._weak_directions(source, target, init).shape[1]:
            self.weak_loop_closures += 1
            return failure
        success, transformation, information = self.rgbd(source, target, init)
        if success:          # failures stay failures (the caller's rule)
            transformation, information = self._icp_checked(source, target, transformation,
                                                            information)
            weak = self._weak_directions(source, target, transformation)
            if not init_is_prior and weak.shape[1]:
                success = False
                self.weak_loop_closures += 1
            elif is_degenerate(weak):
                transformation = keep_initial_in_weak_directions(transformation, init, weak)
                self.degenerate += 1
            information = down_weight_weak_directions(
                information, weak, self.config.odometry.odometry_weak_information_share)
        return success, quantize_transform(transformation), quantize_information(information)

    def _icp_checked(self, source: int, target: int, transformation: np.ndarray,
                     information: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The depth ICP result and its information where it disagrees with odometry."""
        max_deviation = self.config.odometry.odometry_icp_max_deviation
        if max_deviation == 0:
            return transformation, information
        refined = self.depth_icp(source, target, transformation)
        if refined is None or transform_deviation(refined, transformation) <= max_deviation:
            return transformation, information
        if self.colour_prefers(source, target, transformation, refined):
            self.icp_overruled += 1
            return transformation, information
        self.replaced += 1
        return refined, np.asarray(reg.get_information_matrix_from_point_clouds(
            self._cloud(source), self._cloud(target), ICP_DISTANCE_VOXELS * CHECK_VOXEL,
            refined))

    def depth_icp(self, source: int, target: int, init: np.ndarray) -> np.ndarray | None:
        """Point-to-plane ICP of the two depth clouds from `init` (source -> target), or None
        where no point corresponds."""
        result = reg.registration_icp(self._cloud(source), self._cloud(target),
                                      ICP_DISTANCE_VOXELS * CHECK_VOXEL, init,
                                      reg.TransformationEstimationPointToPlane(),
                                      reg.ICPConvergenceCriteria(max_iteration=ICP_ITERATIONS))
        return np.asarray(result.transformation) if result.fitness > 0 else None

    def colour_prefers(self, source: int, target: int, odometry_result: np.ndarray,
                        icp_result: np.ndarray) -> bool:
        """Whether the odometry result's photometric residual is lower than ICP's (ties go
        to ICP, as on images without texture)."""
        residual = [photometric_residual(self._image(source), self._image(target),
                                         self.sequence.intrinsic, candidate,
                                         self.config.odometry.depth_diff_max)
                    for candidate in (odometry_result, icp_result)]
        return residual[0] < residual[1]

    def _weak_directions(self, source: int, target: int, transformation: np.ndarray
                         ) -> np.ndarray:
        """Motion directions the depth clouds do not constrain at `transformation` (6 x k,
        k >= 0)."""
        min_eigenvalue = self.config.odometry.odometry_degenerate_eigenvalue
        if min_eigenvalue == 0:
            return np.zeros((6, 0))
        information = point_to_plane_information(self._cloud(source), self._cloud(target),
                                                 transformation,
                                                 ICP_DISTANCE_VOXELS * CHECK_VOXEL)
        return weak_directions(information, min_eigenvalue)
