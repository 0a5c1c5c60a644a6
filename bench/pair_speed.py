"""End-to-end pairwise registration time: GeoTransformer vs Open3D FPFH + RANSAC, same pair.

    python bench/pair_speed.py [--runs 5] [--threads 2]
    python bench/pair_speed.py --load [--runs 5]

Pair: the real 3DMatch demo pair from ../shared (already voxelised at 2.5 cm), so GeoTransformer
runs with voxel_size=None (pre-processing = pyramid) and FPFH + RANSAC with the tutorial's
settings at 2.5 cm (100000 iterations, 0.999). Each method runs in its own fresh process
(1 warm-up, then the median of --runs), which also reports its peak RSS. Then one run on
synthetic clouds giving ~2000 superpoints per cloud. Weights: the bundled model if installed,
else the reference's deterministic test weights (speed does not depend on the values).

--load: the demo pair at the default settings, as a user calls it, beside one competing
CPU-bound process (a single-threaded numpy loop) against the one-thread time without it:
GeoTransformer's default threads ("auto": the idle cores) and, for comparison, torch's own
setting (all cores). The
load averages are printed with each figure (other work on the machine counts too).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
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


# A single-threaded CPU-bound process: the competing load of --load.
BUSY_LOOP = "import numpy as np\na = np.random.rand(300, 300)\nwhile True:\n    a = a @ a / 300.0"
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def load_registration(threads):
    import o3d_geotr
    from o3d_geotr.api import DEFAULT_WEIGHTS
    if DEFAULT_WEIGHTS.is_file():
        return o3d_geotr.load_model(threads=threads), "bundled"
    sys.path.insert(0, str(SHARED / "reference"))
    from golden_weights import golden_state_dict
    return o3d_geotr.load_model(golden_state_dict("3dmatch"), threads=threads), "golden test weights"


def worker(method: str, pair: str, runs: int, threads: str, warmup: bool = True,
           default_settings: bool = False) -> dict:
    """Timings in this process. threads: "auto" (the package's default), "torch" (torch's own
    setting) or a number; default_settings: the pair as a user passes it (voxel_size and
    budgets left at their defaults)."""
    import open3d as o3d
    src, ref = demo_pair() if pair == "demo" else large_pair()
    info = {}
    if method == "geotransformer":
        registration, info["weights"] = load_registration(
            None if threads == "torch" else threads if threads == "auto" else int(threads))
        options = {} if default_settings else {"voxel_size": None, "max_points": None,
                                               "max_superpoints": None}

        def run():
            corr = registration.match(src, ref, **options)
            info["superpoints"] = [corr.counts["source_superpoints"], corr.counts["target_superpoints"]]
            info["threads_used"] = corr.threads
            return corr.timings
    else:
        import torch
        torch.set_num_threads(int(threads))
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
                peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
                loadavg=Path("/proc/loadavg").read_text().split()[:4])
    if parts and parts[0]:
        info["median_parts_s"] = {k: statistics.median(p[k] for p in parts) for k in parts[0]
                                  if isinstance(parts[0][k], float)}
    return info


def measure(method: str, pair: str, runs: int, threads, warmup: bool = True, *flags: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--worker", method, "--pair", pair,
                          "--runs", str(runs), "--threads", str(threads)]
                         + ([] if warmup else ["--no-warmup"]) + list(flags),
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _line(label: str, info: dict) -> str:
    return (f"  {label}: median {info['median_s']:.3f} s  runs "
            f"{' '.join(f'{t:.2f}' for t in info['times_s'])}  threads {info.get('threads_used')}  "
            f"load average {' '.join(info['loadavg'][:3])} (running {info['loadavg'][3]})")


def under_load(runs: int) -> None:
    """--load: default calls beside one CPU-bound process vs the one-thread time without it."""
    alone = measure("geotransformer", "demo", runs, 1, True, "--default-settings")
    busy = subprocess.Popen([sys.executable, "-c", BUSY_LOOP], env={**os.environ, **SINGLE_THREAD_ENV})
    try:
        time.sleep(1.0)     # the competitor is running before the first call
        loaded = measure("geotransformer", "demo", runs, "auto", True, "--default-settings")
        before = measure("geotransformer", "demo", runs, "torch", True, "--default-settings")
    finally:
        busy.kill()
        busy.wait()
    print(f"demo pair, default settings, median of {runs} after 1 warm-up ({os.cpu_count()} cores):")
    print(_line("1 thread, no competing process", alone))
    print(_line("default threads, 1 competing process", loaded))
    print(_line("torch's threads, 1 competing process", before))
    print(f"  ratio default under load / 1 thread without = {loaded['median_s'] / alone['median_s']:.2f}"
          f"  (torch's own: {before['median_s'] / alone['median_s']:.2f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", default="2", help="torch threads: a number, 'auto' (the package's default: the idle cores) or "
                             "'torch' (torch's own setting)")
    parser.add_argument("--worker", choices=["geotransformer", "fpfh-ransac"])
    parser.add_argument("--pair", choices=["demo", "large"], default="demo")
    parser.add_argument("--no-warmup", action="store_true")
    parser.add_argument("--default-settings", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--skip-large", action="store_true", help="only the demo pair")
    parser.add_argument("--load", action="store_true",
                        help="default calls beside one competing CPU-bound process")
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.pair, args.runs, args.threads, not args.no_warmup,
                                args.default_settings)))
        return
    if args.load:
        under_load(args.runs)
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
    large = measure("geotransformer", "large", 1, args.threads, False)
    print(f"large synthetic pair (superpoints source/target {large.get('superpoints')}), one run: "
          f"{large['median_s']:.2f} s  peak RSS {large['peak_rss_gb']:.2f} GB  parts "
          f"{json.dumps({k: round(v, 2) for k, v in large.get('median_parts_s', {}).items()})}")


if __name__ == "__main__":
    main()
