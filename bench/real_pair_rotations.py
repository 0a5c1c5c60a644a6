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
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"
DEMO = SHARED / "data" / "demo_pair"
GT_INFO = SHARED / "data" / "3dmatch_benchmark" / "3DMatch" / "7-scenes-redkitchen" / "gt.info"
FPFH_VOXEL = 0.05


def rotations_about_centroid(points: np.ndarray, count: int, seed: int) -> list[np.ndarray]:
    """The identity, then `count` random rigid motions that rotate `points` about their centroid."""
    centroid = points.mean(0)
    motions = [np.eye(4)]
    for rotation in Rotation.random(count, random_state=seed).as_matrix():
        motion = np.eye(4)
        motion[:3, :3] = rotation
        motion[:3, 3] = centroid - rotation @ centroid
        motions.append(motion)
    return motions


def trial_errors(register, src: np.ndarray, ref: np.ndarray, gt: np.ndarray, info: np.ndarray,
                 motions: list[np.ndarray]) -> np.ndarray:
    """RMSE (gt.info) of `register(moved_src, ref)` for each motion applied to the source."""
    from pipelines.evaluation.pairs import transformation_rmse
    errors = []
    for motion in motions:
        moved = src @ motion[:3, :3].T + motion[:3, 3]
        estimate = register(moved, ref)
        errors.append(transformation_rmse(estimate @ motion, gt, info))
    return np.array(errors)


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
    from pipelines.io_formats import read_gt_info
    src, ref, gt = (np.load(DEMO / name) for name in ("src.npy", "ref.npy", "gt.npy"))
    info = read_gt_info(GT_INFO).matrices[(0, 6)]
    motions = rotations_about_centroid(src, args.rotations, args.seed)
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
            errors = trial_errors(register, src, ref, gt, info, motions)
            rotated = errors[1:]
            print(f"{label:70s} as given {errors[0]:.3f} m  rotated registered "
                  f"{int((rotated < 0.2).sum()):2d}/{len(rotated)}  median {np.median(rotated):.3f} m",
                  flush=True)


if __name__ == "__main__":
    main()
