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
from accuracy import LABELS, PAIR_CONFIG, load_demo_pair  # noqa: E402  (bench/ is the script's folder)


def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", nargs="*", default=[None],
                        help="GeoTransformer weight files (default: the bundled weights)")
    parser.add_argument("--rotations", type=int, default=12, help="random source rotations")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rotations")
    args = parser.parse_args()
    pair = load_demo_pair()
    if pair is None:
        parser.error("the real demo pair is missing from ../shared/data/demo_pair")
    from pipelines.evaluation.rotations import motions_about_centroid, rotated_pair_errors
    from pipelines.reconstruction.backends import register_global
    src, ref, gt, info = pair
    motions = motions_about_centroid(src, args.rotations, args.seed)
    # the accuracy benchmark's back-ends and settings, one entry per weight file
    runs = [(LABELS["fpfh-ransac"], "fpfh-ransac", PAIR_CONFIG)] + [
        (f"{LABELS['geotransformer']} {weights or '(bundled)'}", "geotransformer",
         {**PAIR_CONFIG, "geotransformer_weights": weights or ""}) for weights in args.weights]
    print(f"real demo pair (7-scenes-redkitchen 0-6), as given + {args.rotations} source rotations "
          f"(seed {args.seed}); registered: RMSE < 0.2 m")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for label, backend, config in runs:
            errors = rotated_pair_errors(
                lambda s, r: np.asarray(register_global(backend, cloud(s), cloud(r), config).transformation),
                src, ref, gt, info, motions)
            rotated = errors[1:]
            print(f"{label:70s} as given {errors[0]:.3f} m  rotated registered "
                  f"{int((rotated < 0.2).sum()):2d}/{len(rotated)}  median {np.median(rotated):.3f} m",
                  flush=True)


if __name__ == "__main__":
    main()
