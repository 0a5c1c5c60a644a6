"""Real-data robustness: the real 3DMatch demo pair in ../shared, registered as given and under
K random rotations of its source, by GeoTransformer (one or more weight files) and by Open3D
FPFH + RANSAC (5 cm, tutorial settings) in the same run.

    python bench/real_pair_rotations.py [--weights W ...] [--rotations 12] [--seed 0]

The acceptance check ("the bundled model registers the demo pair") is a single trial: the
KPConv backbone is not rotation invariant, so whether one orientation of one pair registers
says little about real scans. Rotating the source about its centroid (the ground truth
follows) gives K more trials on the same real geometry: the share registered (RMSE < 0.2 m
with the pair's gt.info) estimates how often the model registers a real pair of this kind.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"
DEMO = SHARED / "data" / "demo_pair"
GT_INFO = SHARED / "data" / "3dmatch_benchmark" / "3DMatch" / "7-scenes-redkitchen" / "gt.info"
FPFH_VOXEL = 0.05


def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", nargs="*", default=[None],
                        help="GeoTransformer weight files (default: the bundled weights)")
    parser.add_argument("--rotations", type=int, default=12, help="random source rotations")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rotations")
    args = parser.parse_args()
    if not DEMO.is_dir():
        parser.error(f"the real demo pair is missing: {DEMO}")
    import o3d_geotr
    from o3d_geotr.baselines import registration_fpfh_ransac
    from pipelines.evaluation.rotations import motions_about_centroid, rotated_pair_errors
    from pipelines.io_formats import read_gt_info
    src, ref, gt = (np.load(DEMO / name) for name in ("src.npy", "ref.npy", "gt.npy"))
    info = read_gt_info(GT_INFO).matrices[(0, 6)]
    motions = motions_about_centroid(src, args.rotations, args.seed)
    backends = {"FPFH+RANSAC 5 cm": lambda s, r: np.asarray(registration_fpfh_ransac(
        cloud(s), cloud(r), voxel_size=FPFH_VOXEL, seed=0).transformation)}
    for weights in args.weights:
        model = o3d_geotr.load_model(weights)
        backends[f"GeoTransformer {weights or '(bundled)'}"] = (
            lambda s, r, model=model: np.asarray(o3d_geotr.registration_geotransformer(
                s, r, model=model).transformation))
    print(f"real demo pair (7-scenes-redkitchen 0-6), as given + {args.rotations} source rotations "
          f"(seed {args.seed}); registered: RMSE < 0.2 m")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for label, register in backends.items():
            errors = rotated_pair_errors(register, src, ref, gt, info, motions)
            rotated = errors[1:]
            print(f"{label:70s} as given {errors[0]:.3f} m  rotated registered "
                  f"{int((rotated < 0.2).sum()):2d}/{len(rotated)}  median {np.median(rotated):.3f} m",
                  flush=True)


if __name__ == "__main__":
    main()
