"""Loop-closure registration time of the multiway pipeline's back-ends, on the same pairs.

The "registration" stage registers every non-consecutive fragment pair globally, so its time
grows with the square of the fragment count. On a folder of fragment clouds (`fragment_*.ply`, e.g. a run's
`fragments/`), the first --pairs such pairs are registered with the pipeline's own
`register_global` by GeoTransformer with its inference fast paths (compacted optimal
transport, inlier counts by one matrix product), by GeoTransformer without them (padded
transport, residual-tensor counts: the reference's formulation), and by FPFH + RANSAC,
alternating per pair, --repeats times, in one process. Prints each pair's median seconds, the
medians over pairs, their ratios, and how far the two GeoTransformer answers differ.

    python bench/loop_closure_speed.py FRAGMENTS_FOLDER [--pairs 6] [--repeats 3]
"""
from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from o3d_geotr.registration import lgr  # noqa: E402
from pipelines.reconstruction.backends import geotransformer_model, register_global  # noqa: E402
from pipelines.reconstruction.config import ReconstructionConfig  # noqa: E402
from pipelines.reconstruction.odometry import transform_deviation  # noqa: E402

MODES = ("geotransformer", "geotransformer, no fast paths", "fpfh-ransac")
FAST_COUNTS = lgr.inlier_counts


def set_fast_paths(on: bool) -> None:
    """Switch the bundled model's inference fast paths (this process only)."""
    geotransformer_model("").model.optimal_transport.compact = on
    lgr.inlier_counts = FAST_COUNTS if on else lgr.direct_inlier_counts


def register(mode: str, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
             config: ReconstructionConfig) -> tuple[float, np.ndarray]:
    """Seconds and transformation of one registration in `mode`."""
    set_fast_paths(mode == "geotransformer")
    backend = "fpfh-ransac" if mode == "fpfh-ransac" else "geotransformer"
    start = time.perf_counter()
    result = register_global(backend, source, target, config)
    return time.perf_counter() - start, np.asarray(result.transformation)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("fragments", type=Path, help="folder of fragment_*.ply")
    parser.add_argument("--pairs", type=int, default=6, help="non-consecutive pairs, in order")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    paths = sorted(args.fragments.glob("fragment_[0-9][0-9][0-9].ply"))
    pairs = [(s, t) for s, t in itertools.combinations(range(len(paths)), 2) if t > s + 1]
    pairs = pairs[:args.pairs]
    if not pairs:
        sys.exit(f"{args.fragments}: needs at least 3 fragment_NNN.ply files")
    config = ReconstructionConfig()
    geotransformer_model("")            # loaded before timing
    clouds = {i: o3d.io.read_point_cloud(str(paths[i])) for pair in pairs for i in pair}
    print(f"{len(pairs)} loop-closure pairs of {args.fragments}, median of {args.repeats}\n")
    print("| pair | " + " | ".join(f"{m} (s)" for m in MODES) + " | fast vs not (mm at 1 m) |")
    print("|---|" + "---|" * (len(MODES) + 1))
    medians = {m: [] for m in MODES}
    for s, t in pairs:
        seconds = {m: [] for m in MODES}
        answers = {}
        for _ in range(args.repeats):
            for mode in MODES:
                elapsed, answers[mode] = register(mode, clouds[s], clouds[t], config)
                seconds[mode].append(elapsed)
        for mode in MODES:
            medians[mode].append(statistics.median(seconds[mode]))
        difference = 1000 * transform_deviation(answers[MODES[0]], answers[MODES[1]])
        print(f"| {s} -> {t} | " + " | ".join(f"{medians[m][-1]:.2f}" for m in MODES)
              + f" | {difference:.4f} |", flush=True)
    overall = {m: statistics.median(v) for m, v in medians.items()}
    print("| median | " + " | ".join(f"{overall[m]:.2f}" for m in MODES) + " | |")
    print(f"\nratio GeoTransformer / without fast paths = "
          f"{overall[MODES[0]] / overall[MODES[1]]:.2f}; GeoTransformer / FPFH + RANSAC = "
          f"{overall[MODES[0]] / overall[MODES[2]]:.2f} (without fast paths: "
          f"{overall[MODES[1]] / overall[MODES[2]]:.2f})")


if __name__ == "__main__":
    main()
