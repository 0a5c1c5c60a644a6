"""The one-line replacement, runnable: Open3D's global registration call, then GeoTransformer's.

    python examples/one_line_swap.py SOURCE.ply TARGET.ply [--weights CHECKPOINT]
"""
from __future__ import annotations

import argparse

import open3d as o3d

import o3d_geotr
from o3d_geotr.baselines import preprocess_fpfh

reg = o3d.pipelines.registration


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source")
    parser.add_argument("target")
    parser.add_argument("--weights", default=None)
    args = parser.parse_args()
    source, target = o3d.io.read_point_cloud(args.source), o3d.io.read_point_cloud(args.target)
    voxel = 0.05

    # Open3D tutorial: FPFH features + RANSAC.
    src_down, src_fpfh = preprocess_fpfh(source, voxel)
    tgt_down, tgt_fpfh = preprocess_fpfh(target, voxel)
    result = reg.registration_ransac_based_on_feature_matching(
        src_down, tgt_down, src_fpfh, tgt_fpfh, True, 1.5 * voxel,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    print("FPFH + RANSAC:\n", result.transformation)

    # The same question answered by GeoTransformer: one line.
    model = o3d_geotr.load_model(args.weights) if args.weights else None
    result = o3d_geotr.registration_geotransformer(source, target, model=model)
    print("GeoTransformer:\n", result.transformation)


if __name__ == "__main__":
    main()
