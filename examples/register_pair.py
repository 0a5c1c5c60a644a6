"""Open3D's FPFH + RANSAC tutorial pipeline and GeoTransformer side by side on a pair with
ground truth: the real 3DMatch demo pair from ../shared when present, else a synthetic pair.

    python examples/register_pair.py [--weights CHECKPOINT] [--config 3dmatch]

Prints, for each method, the time and the rotation / translation error against the ground
truth, and the 3DMatch registration-recall test (RMSE over the source < 0.2 m).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

import o3d_geotr
from o3d_geotr.baselines import registration_fpfh_ransac

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def load_pair() -> tuple[o3d.geometry.PointCloud, o3d.geometry.PointCloud, np.ndarray, str]:
    """(source, target, gt source->target, description)."""
    demo = SHARED / "data" / "demo_pair"
    if demo.is_dir():
        clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(demo / f)))
                  for f in ("src.npy", "ref.npy")]
        return clouds[0], clouds[1], np.load(demo / "gt.npy"), "3DMatch 7-scenes-redkitchen 0/6 (real)"
    from pipelines.io_formats import read_gt_log
    from pipelines.synthetic import SynthConfig, generate_scene
    fragments = Path(tempfile.mkdtemp()) / "scene" / "fragments"
    generate_scene(fragments.parent, seed=0, index=0, config=SynthConfig(frames=120, frames_per_fragment=30))
    (i, j), gt = next(iter(read_gt_log(fragments / "gt.log").matrices.items()))   # gt maps j into i
    clouds = [o3d.io.read_point_cloud(str(fragments / f"cloud_bin_{k}.ply")) for k in (j, i)]
    return clouds[0], clouds[1], gt, f"synthetic fragments {i}/{j}"


def errors(estimate: np.ndarray, gt: np.ndarray, source: o3d.geometry.PointCloud) -> str:
    delta = np.linalg.inv(gt) @ estimate
    rre = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    rte = np.linalg.norm(estimate[:3, 3] - gt[:3, 3])
    points = np.asarray(source.points)
    rmse = np.sqrt(np.mean(np.sum((points @ delta[:3, :3].T + delta[:3, 3] - points) ** 2, axis=1)))
    return f"RRE {rre:6.2f} deg  RTE {rte:6.3f} m  RMSE {rmse:6.3f} m  registered: {rmse < 0.2}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=None, help="GeoTransformer checkpoint (default: bundled)")
    parser.add_argument("--config", default="3dmatch")
    args = parser.parse_args()
    source, target, gt, name = load_pair()
    print(f"pair: {name}, {len(source.points)} / {len(target.points)} points")

    start = time.perf_counter()
    ransac = registration_fpfh_ransac(source, target, voxel_size=0.05)   # tutorial settings
    print(f"FPFH + RANSAC   {time.perf_counter() - start:6.2f} s  {errors(np.asarray(ransac.transformation), gt, source)}")

    model = o3d_geotr.load_model(args.weights, config=args.config)       # load once, reuse
    start = time.perf_counter()
    result = o3d_geotr.registration_geotransformer(source, target, model=model)   # the one-line swap
    print(f"GeoTransformer  {time.perf_counter() - start:6.2f} s  {errors(np.asarray(result.transformation), gt, source)}")


if __name__ == "__main__":
    main()
