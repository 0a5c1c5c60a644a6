"""End-to-end pairwise registration time: GeoTransformer vs Open3D FPFH + RANSAC, same pair.

    python bench/pair_speed.py [--runs 5] [--threads 2]

Pair: the real 3DMatch demo pair from ../shared (already voxelised at 2.5 cm), so GeoTransformer
runs with voxel_size=None (pre-processing = pyramid) and FPFH + RANSAC with the tutorial's
settings at 2.5 cm (100000 iterations, 0.999). Each method runs in its own fresh process
(1 warm-up, then the median of --runs), which also reports its peak RSS. Then one run on
synthetic clouds giving ~2000 superpoints per cloud. Weights: the bundled model if installed,
else the reference's deterministic test weights (speed does not depend on the values).
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def demo_pair() -> tuple[np.ndarray, np.ndarray]:
    folder = SHARED / "data" / "demo_pair"
    if not folder.is_dir():
        sys.exit(f"needs the real demo pair in {folder}")
    return np.load(folder / "src.npy"), np.load(folder / "ref.npy")


def large_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points in a 2.6 m cube: about 13^3 = 2197 occupied 0.2 m superpoint voxels."""
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 2.6, (12000, 3)), rng.uniform(0, 2.6, (12000, 3))


def load_registration():
    import o3d_geotr
    from o3d_geotr.api import DEFAULT_WEIGHTS
    if DEFAULT_WEIGHTS.is_file():
        return o3d_geotr.load_model(), "bundled"
    sys.path.insert(0, str(SHARED / "reference"))
    from golden_weights import golden_state_dict
    return o3d_geotr.load_model(golden_state_dict("3dmatch")), "golden test weights"


def worker(method: str, pair: str, runs: int, threads: int, warmup: bool = True) -> dict:
    import open3d as o3d
    import torch
    torch.set_num_threads(threads)
    src, ref = demo_pair() if pair == "demo" else large_pair()
    info = {}
    if method == "geotransformer":
        registration, info["weights"] = load_registration()

        def run():
            corr = registration.match(src, ref, voxel_size=None, max_points=None)
            info["superpoints"] = [corr.counts["source_superpoints"], corr.counts["target_superpoints"]]
            return corr.timings
    else:
        from o3d_geotr.baselines import registration_fpfh_ransac
        src_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        ref_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref))

        def run():
            registration_fpfh_ransac(src_pcd, ref_pcd, voxel_size=0.025)
            return {}
    if warmup:
        run()
    times, parts = [], []
    for _ in range(runs):
        start = time.perf_counter()
        parts.append(run())
        times.append(time.perf_counter() - start)
    info.update(median_s=statistics.median(times), times_s=times,
                peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20)
    if parts and parts[0]:
        info["median_parts_s"] = {k: statistics.median(p[k] for p in parts) for k in parts[0]
                                  if isinstance(parts[0][k], float)}
    return info


def measure(method: str, pair: str, runs: int, threads: int, warmup: bool = True) -> dict:
    out = subprocess.run([sys.executable, __file__, "--worker", method, "--pair", pair,
                          "--runs", str(runs), "--threads", str(threads)] + ([] if warmup else ["--no-warmup"]),
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--worker", choices=["geotransformer", "fpfh-ransac"])
    parser.add_argument("--pair", choices=["demo", "large"], default="demo")
    parser.add_argument("--no-warmup", action="store_true")
    parser.add_argument("--skip-large", action="store_true", help="only the demo pair")
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.pair, args.runs, args.threads, not args.no_warmup)))
        return
    geo = measure("geotransformer", "demo", args.runs, args.threads)
    fpfh = measure("fpfh-ransac", "demo", args.runs, args.threads)
    print(f"demo pair (3DMatch 7-scenes-redkitchen 0/6), {args.threads} threads, median of {args.runs}:")
    print(f"  GeoTransformer ({geo['weights']}): {geo['median_s']:.3f} s  peak RSS {geo['peak_rss_gb']:.2f} GB"
          f"  parts {json.dumps({k: round(v, 3) for k, v in geo.get('median_parts_s', {}).items()})}")
    print(f"  FPFH + RANSAC (2.5 cm, 100000 it): {fpfh['median_s']:.3f} s  peak RSS {fpfh['peak_rss_gb']:.2f} GB")
    print(f"  ratio GeoTransformer / FPFH+RANSAC = {geo['median_s'] / fpfh['median_s']:.3f}")
    if args.skip_large:
        return
    large = measure("geotransformer", "large", 1, args.threads, warmup=False)
    print(f"large synthetic pair (superpoints source/target {large.get('superpoints')}), one run: "
          f"{large['median_s']:.2f} s  peak RSS {large['peak_rss_gb']:.2f} GB  parts "
          f"{json.dumps({k: round(v, 2) for k, v in large.get('median_parts_s', {}).items()})}")


if __name__ == "__main__":
    main()
