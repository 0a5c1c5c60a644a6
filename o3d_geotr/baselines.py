"""Open3D's classical global registration back-ends, with the tutorial's settings.

These are the baselines GeoTransformer is compared against (benchmarks, examples, the
multiway pipeline's `fpfh-ransac` and `fgr` back-ends). Each takes legacy point clouds
and returns an `open3d.pipelines.registration.RegistrationResult` (source -> target).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from .inputs import finite_cloud

reg = o3d.pipelines.registration


def finite_pair(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud
                ) -> tuple[o3d.geometry.PointCloud, o3d.geometry.PointCloud]:
    """Both clouds without their NaN/inf points, with a warning that says how many went:
    on organised depth-camera scans (NaN where depth is missing) Open3D's voxel grid and
    features return identity at fitness 0 without a word."""
    return finite_cloud(source, "source")[0], finite_cloud(target, "target")[0]


def downsample_with_normals(pcd: o3d.geometry.PointCloud,
                            voxel_size: float) -> o3d.geometry.PointCloud:
    """Voxel-downsample and estimate normals from a 2-voxel radius (the tutorial's)."""
    down = pcd.voxel_down_sample(voxel_size)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_size, max_nn=30))
    return down


def preprocess_fpfh(pcd: o3d.geometry.PointCloud, voxel_size: float):
    """Voxel-downsample, estimate normals and compute FPFH (tutorial radii 2x / 5x voxel)."""
    down = downsample_with_normals(pcd, voxel_size)
    fpfh = reg.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_size, max_nn=100))
    return down, fpfh


def registration_fpfh_ransac(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                             voxel_size: float = 0.05, max_iteration: int = 100000,
                             confidence: float = 0.999, seed: int = 0) -> reg.RegistrationResult:
    """FPFH + RANSAC global registration exactly as Open3D's tutorial sets it up."""
    o3d.utility.random.seed(seed)
    source, target = finite_pair(source, target)
    src_down, src_fpfh = preprocess_fpfh(source, voxel_size)
    tgt_down, tgt_fpfh = preprocess_fpfh(target, voxel_size)
    distance = 1.5 * voxel_size
    return reg.registration_ransac_based_on_feature_matching(
        src_down, tgt_down, src_fpfh, tgt_fpfh, True, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(max_iteration, confidence))


def registration_fgr(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                     voxel_size: float = 0.05, seed: int = 0) -> reg.RegistrationResult:
    """Fast Global Registration on FPFH features (tutorial: max distance 0.5 x voxel)."""
    o3d.utility.random.seed(seed)
    source, target = finite_pair(source, target)
    src_down, src_fpfh = preprocess_fpfh(source, voxel_size)
    tgt_down, tgt_fpfh = preprocess_fpfh(target, voxel_size)
    option = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=0.5 * voxel_size)
    return reg.registration_fgr_based_on_feature_matching(
        src_down, tgt_down, src_fpfh, tgt_fpfh, option)


def registration_kiss_matcher(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                              voxel_size: float = 0.05) -> reg.RegistrationResult:
    """KISS-Matcher (Lim et al., ICRA 2025: faster PFH, graph-theoretic outlier pruning, a
    certifiable robust solver) with its own defaults at `voxel_size`. It takes no seed, and
    its answers can differ between calls on the same clouds.

    An optional extra (`pip install kiss-matcher`). `fitness` / `inlier_rmse` are Open3D's
    evaluation at 1.5 x voxel, as the other back-ends report them; a solution the solver
    marks invalid gives an empty result (identity, fitness 0)."""
    try:
        import kiss_matcher
    except ImportError:
        raise ValueError("the kiss-matcher back-end needs the KISS-Matcher package: "
                         "pip install kiss-matcher (or pip install 'o3d_geotr[kiss]')") from None
    source, target = finite_pair(source, target)
    matcher = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(voxel_size))
    solution = matcher.estimate(np.asarray(source.points, dtype=np.float32),
                                np.asarray(target.points, dtype=np.float32))
    if not solution.valid:
        return reg.RegistrationResult()      # identity, fitness 0: no estimate
    transformation = np.eye(4)
    transformation[:3, :3] = np.asarray(solution.rotation)
    transformation[:3, 3] = np.asarray(solution.translation).ravel()
    result = reg.evaluate_registration(source, target, 1.5 * voxel_size, transformation)
    result.transformation = transformation
    return result
