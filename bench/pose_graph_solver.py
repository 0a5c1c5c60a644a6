"""Sparse frame-level pose-graph solver vs Open3D's dense Levenberg-Marquardt, same graphs.

Graphs shaped like the "frames" stage's (`frame_level/`): fragments of 100 frames, each a chain
with keyframe loop closures (every 5th frame, 70 % of keyframe pairs), two edges from
each fragment to random others between random frames, and the link between consecutive
fragments; edges 1 cm / 10 mrad off, nodes started 2 cm / 20 mrad off. Or a stored graph
(`--graph scene/frame_registration.json` of a finished run). Each solve runs in a child
process, so its wall time and peak memory are its own; medians of `--repeats` runs.
Prints per size: seconds and peak RSS of each solver, the speed-up, and the largest
difference in node position between the two results (Open3D stops on its default
criteria, the sparse solver at 1e-10 steps).

    python bench/pose_graph_solver.py --frames 500 1000 2000 --sparse-only 5000 --repeats 3
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.reconstruction.geometry_files import read_pose_graph, write_pose_graph  # noqa: E402
from pipelines.reconstruction.optimization import optimize_pose_graph  # noqa: E402
from pipelines.reconstruction.sparse_optimization import optimize_pose_graph_sparse  # noqa: E402
from pipelines.synthetic.pose_graphs import noisy_pose_graph, random_trajectory  # noqa: E402

reg = o3d.pipelines.registration
FRAGMENT = 100
KEYFRAME = 5


def frame_like_graph(frames: int, seed: int = 0) -> reg.PoseGraph:
    """A graph with the structure of the "frames" stage's (module docstring)."""
    rng = np.random.default_rng(seed)
    truth = random_trajectory(rng, frames, 0.02)
    pairs = [(i, i + 1) for i in range(frames - 1)]
    starts = list(range(0, frames, FRAGMENT))
    for start in starts:
        keys = range(start, min(start + FRAGMENT, frames), KEYFRAME)
        pairs += [(a, b) for a in keys for b in keys if b > a + KEYFRAME and rng.random() < 0.7]
        for other in rng.choice(len(starts), 2):
            a, b = start + rng.integers(FRAGMENT), starts[other] + rng.integers(FRAGMENT)
            if a != b and max(a, b) < frames:
                pairs.append((min(a, b), max(a, b)))
    return noisy_pose_graph(rng, truth, pairs, edge_noise=0.01, node_noise=0.02,
                            min_information=100.0)


def solve(solver: str, graph_path: Path, result_path: Path) -> None:
    """Child process: optimise the stored graph, print seconds and peak RSS (MB) as JSON."""
    graph = read_pose_graph(graph_path)
    start = time.perf_counter()
    if solver == "sparse":
        result = optimize_pose_graph_sparse(graph)
    else:
        result = optimize_pose_graph(graph, max_correspondence_distance=1.0,
                                     preference_loop_closure=1.0, edge_prune_threshold=0.0)
    seconds = time.perf_counter() - start
    write_pose_graph(result_path, result)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"seconds": seconds, "peak_mb": peak_mb}))


def measure(solver: str, graph_path: Path, result_path: Path, repeats: int) -> dict:
    runs = []
    for _ in range(repeats):
        output = subprocess.run([sys.executable, __file__, "--child", solver, str(graph_path),
                                 str(result_path)], check=True, capture_output=True, text=True)
        runs.append(json.loads(output.stdout.strip().splitlines()[-1]))
    return {key: statistics.median(run[key] for run in runs) for key in runs[0]}


def positions(path: Path) -> np.ndarray:
    return np.array([np.asarray(node.pose)[:3, 3] for node in read_pose_graph(path).nodes])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, nargs="*", default=[500, 1000, 2000])
    parser.add_argument("--sparse-only", type=int, nargs="*", default=[5000],
                        help="sizes where Open3D's dense solver would need too much memory")
    parser.add_argument("--graph", type=Path, nargs="*", default=[],
                        help="stored all-certain pose graphs (Open3D JSON)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        solve(args.child[0], Path(args.child[1]), Path(args.child[2]))
        return
    cases = [(f"{n} frames", n, True) for n in args.frames]
    cases += [(f"{n} frames", n, False) for n in args.sparse_only]
    cases += [(str(path), path, True) for path in args.graph]
    print("| graph | nodes / edges | Open3D s | Open3D peak MB | sparse s | sparse peak MB | "
          "speed-up | max position difference (mm) |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        for name, source, with_open3d in cases:
            graph_path = work / "graph.json"
            graph = (read_pose_graph(source) if isinstance(source, Path)
                     else frame_like_graph(source))
            write_pose_graph(graph_path, graph)
            sparse = measure("sparse", graph_path, work / "sparse.json", args.repeats)
            row = f"| {name} | {len(graph.nodes)} / {len(graph.edges)} | "
            if with_open3d:
                dense = measure("open3d", graph_path, work / "open3d.json", args.repeats)
                difference = 1000 * np.abs(positions(work / "sparse.json")
                                           - positions(work / "open3d.json")).max()
                row += (f"{dense['seconds']:.2f} | {dense['peak_mb']:.0f} | {sparse['seconds']:.2f}"
                        f" | {sparse['peak_mb']:.0f} | {dense['seconds'] / sparse['seconds']:.1f}x"
                        f" | {difference:.3f} |")
            else:
                row += f"- | - | {sparse['seconds']:.2f} | {sparse['peak_mb']:.0f} | - | - |"
            print(row, flush=True)


if __name__ == "__main__":
    main()
