"""Multiway benchmark: ATE of the same reconstruction pipeline with each back-end.

On held-out synthetic sequences (generated here with `pipelines.synthetic`, seeds from
--seed on, which training data must not use) or on given RGB-D folders (--input, each with
a ground-truth trajectory, default `trajectory.log`), every back-end runs the same pipeline
in the same process; the "fragments" stage is made once per sequence and shared, so the
back-ends see identical fragments. Prints ATE (m) per sequence and back-end, wall time per
stage (median of --repeats runs), loop closures kept / rejected / pruned, how many of the
loop closures that survived the first optimisation are wrong against the ground truth
(relative pose off by more than WRONG_LOOP_CLOSURE m at 1 m), the stage-1 floor (the ATE
left if every fragment were placed perfectly: each fragment's own trajectory rigidly aligned
to the ground truth on its own, so only its odometry drift remains; the same for every
back-end), and whether geotransformer beat both classical back-ends. Back-ends that cannot
run here (e.g. geotransformer without weights) are reported as unavailable, not skipped
silently.
Rerunning with the same --work resumes (each run folder is a resumable reconstruction);
use a new --work for fresh timings.

    python bench/multiway.py --sequences 3 --frames 1000 --markdown
    python bench/multiway.py --input ../shared/data/rgbd_frames --gt odometry.log \
        --config '{"n_frames_per_fragment": 2}' --backends fpfh-ransac fgr

`--unordered` benchmarks unordered fragment sets instead (no odometry; synthetic and real
fragments, each in its own frame): bench/multiway_unordered.py.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines import reconstruct  # noqa: E402
from pipelines.evaluation import evaluate_trajectory_files  # noqa: E402
from pipelines.evaluation.trajectory import absolute_trajectory_error  # noqa: E402
from pipelines.io_formats import read_camera_poses_log  # noqa: E402
from pipelines.reconstruction.fragments import fragment_poses  # noqa: E402
from pipelines.reconstruction.geometry_files import read_pose_graph  # noqa: E402
from pipelines.reconstruction.odometry import transform_deviation  # noqa: E402
from pipelines.reconstruction.pipeline import GLOBAL_POSE_GRAPH_OPTIMIZED  # noqa: E402
from pipelines.reconstruction.backends import check_backend  # noqa: E402
from pipelines.reconstruction.config import BACKENDS, load_config  # noqa: E402
from pipelines.reconstruction.state import STATE_FOLDER  # noqa: E402

STAGES = ("fragments", "registration", "optimization", "refinement", "frames", "scene")
WRONG_LOOP_CLOSURE = 0.1   # metres at 1 m (translation + rotation angle), see transform_deviation


def make_sequences(work: Path, count: int, frames: int, seed: int,
                   frames_per_fragment: int) -> list[Path]:
    """Generate (or reuse) `count` synthetic sequences under work/sequences."""
    from pipelines.synthetic import SynthConfig, generate_scene
    folders = []
    for index in range(count):
        folder = work / "sequences" / f"seed{seed}_scene{index}_{frames}f"
        if not (folder / "trajectory.log").is_file():
            generate_scene(folder, seed=seed, index=index, overwrite=True, progress=True,
                           config=SynthConfig(frames=frames,
                                              frames_per_fragment=frames_per_fragment))
        folders.append(folder)
    return folders


def share_fragments(done: Path, fresh: Path) -> None:
    """Give `fresh` the finished "fragments" stage of `done`, so it resumes after fragments."""
    fresh.mkdir(parents=True, exist_ok=True)
    shutil.copytree(done / "fragments", fresh / "fragments", dirs_exist_ok=True)
    (fresh / STATE_FOLDER).mkdir(exist_ok=True)
    for record in (done / STATE_FOLDER).glob("fragment*.json"):
        shutil.copy(record, fresh / STATE_FOLDER / record.name)


def fragment_truth(camera_to_world: list[np.ndarray], s: int, t: int,
                   frames_per_fragment: int) -> np.ndarray:
    """Ground-truth fragment s -> fragment t transformation (a fragment's frame is its first
    camera's)."""
    return (np.linalg.inv(camera_to_world[t * frames_per_fragment])
            @ camera_to_world[s * frames_per_fragment])


def wrong_loop_closures(out: Path, camera_to_world: list[np.ndarray], fragments: list[int],
                        frames_per_fragment: int) -> int:
    """Loop closures kept by the first optimisation whose relative pose is off the ground
    truth by more than WRONG_LOOP_CLOSURE."""
    wrong = 0
    for edge in read_pose_graph(out / GLOBAL_POSE_GRAPH_OPTIMIZED).edges:
        s, t = edge.source_node_id, edge.target_node_id
        if edge.uncertain:
            truth = fragment_truth(camera_to_world, fragments[s], fragments[t],
                                   frames_per_fragment)
            wrong += int(transform_deviation(np.asarray(edge.transformation), truth)
                         > WRONG_LOOP_CLOSURE)
    return wrong


def stage1_floor(out: Path, camera_to_world: list[np.ndarray], n_fragments: int,
                 frames_per_fragment: int) -> float | None:
    """ATE RMSE (m) over all frames with each fragment's trajectory aligned on its own
    (fragments of fewer than 3 frames, which a rigid alignment cannot pin, left out); None if
    no fragment has 3 frames."""
    errors = []
    for fragment in range(n_fragments):
        start = fragment * frames_per_fragment
        inner = fragment_poses(out, fragment)
        if len(inner) < 3:
            continue
        errors.append(absolute_trajectory_error(
            inner, camera_to_world[start:start + len(inner)]).errors)
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2))) if errors else None


def run_backend(sequence: Path, gt: Path, backend: str, config: dict, work: Path,
                repeats: int) -> dict:
    """Reconstruct `sequence` `repeats` times with `backend`; ATE and median stage times."""
    fragments_done = work / "runs" / sequence.name / "fragments_only"
    timings: dict[str, list[float]] = {}    # each stage of the report; the markdown shows STAGES
    report: dict = {}
    for repeat in range(repeats):
        out = work / "runs" / sequence.name / f"{backend}_{repeat}"
        if (fragments_done / STATE_FOLDER / "fragments.json").is_file():
            share_fragments(fragments_done, out)
        start = time.perf_counter()
        report = reconstruct(sequence, out, {**config, "global_registration": backend},
                             progress=True)
        wall = time.perf_counter() - start
        if not fragments_done.exists() and "fragments" in report["stages"]:
            share_fragments(out, fragments_done)
        for stage, values in report["stages"].items():
            timings.setdefault(stage, []).append(values["seconds"])
        timings.setdefault("wall", []).append(wall)
    ate = evaluate_trajectory_files(out / "scene" / "trajectory.log", gt,
                                    config.get("frame_rate", 30.0))
    registration = report["stages"]["registration"]
    wrong = floor = None
    if report["input_kind"] == "rgbd":
        camera_to_world = read_camera_poses_log(gt)
        wrong = wrong_loop_closures(out, camera_to_world, registration["fragments_in_graph"],
                                    config["n_frames_per_fragment"])
        floor = stage1_floor(out, camera_to_world, report["stages"]["fragments"]["fragments"],
                             config["n_frames_per_fragment"])
    return {"ate_rmse": ate.ate_rmse, "ate_max": ate.summary["max"],
            "frames": ate.summary["frames"], "ate_stage1_floor": floor,
            "seconds": {k: statistics.median(v) for k, v in timings.items() if v},
            "loop_closures_kept": registration["loop_closures_kept"],
            "loop_closures_rejected": registration["loop_closures_rejected"],
            "loop_closures_wrong_after_optimization": wrong,
            "loop_closures_pruned": report["stages"]["optimization"]["loop_closures_pruned"]
            + report["stages"]["refinement"]["loop_closures_pruned"],
            "loop_closures_discovered": len(report["stages"]["refinement"]
                                            ["loop_closures_discovered"])}


def markdown(results: dict) -> str:
    """Rows: sequence x back-end; ATE, stage times (s), loop closures kept/rejected/pruned/
    discovered in refinement and wrong after the first optimisation."""
    lines = ["| sequence | back-end | frames | ATE RMSE (m) | ATE max (m) | stage-1 floor (m) | "
             + " | ".join(f"{s} (s)" for s in STAGES) + " | loops kept/rej/pruned/found | wrong |",
             "|" + "---|" * (9 + len(STAGES))]
    for sequence, rows in results.items():
        for backend, row in rows.items():
            if "unavailable" in row:
                lines.append(f"| {sequence} | {backend} | - | unavailable: "
                             f"{row['unavailable']} |" + " |" * (3 + len(STAGES)))
                continue
            times = " | ".join(f"{row['seconds'].get(s, 0.0):.1f}" for s in STAGES)
            wrong = row["loop_closures_wrong_after_optimization"]
            floor = row.get("ate_stage1_floor")
            lines.append(f"| {sequence} | {backend} | {row['frames']} | {row['ate_rmse']:.4f} | "
                         f"{row['ate_max']:.4f} | {'-' if floor is None else f'{floor:.4f}'} | "
                         f"{times} | {row['loop_closures_kept']}/"
                         f"{row['loop_closures_rejected']}/{row['loop_closures_pruned']}/"
                         f"{row['loop_closures_discovered']} | "
                         f"{'-' if wrong is None else wrong} |")
    return "\n".join(lines)


def verdicts(results: dict) -> list[str]:
    """Per sequence: did geotransformer get a lower ATE than every classical back-end?"""
    lines = []
    for sequence, rows in results.items():
        learned = rows.get("geotransformer", {})
        others = [r["ate_rmse"] for b, r in rows.items() if b != "geotransformer"
                  and "ate_rmse" in r]
        if "ate_rmse" not in learned:
            lines.append(f"{sequence}: geotransformer not run ({learned.get('unavailable')})")
        elif not others:
            lines.append(f"{sequence}: geotransformer ATE {learned['ate_rmse']:.4f} m "
                         "(no classical back-end in this run to compare with)")
        else:
            better = all(learned["ate_rmse"] < other for other in others)
            lines.append(f"{sequence}: geotransformer ATE {learned['ate_rmse']:.4f} m "
                         f"{'<' if better else 'NOT <'} classical "
                         f"{', '.join(f'{o:.4f}' for o in others)}")
    return lines


def backend_unavailable(backend: str, config: dict) -> str | None:
    """Why `backend` cannot run here with `config` (its error's first clause), or None."""
    try:
        check_backend(backend, load_config(None, {**config, "global_registration": backend}))
    except (ValueError, OSError, ImportError) as error:
        return str(error).split(":")[0]
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--input", nargs="*", type=Path, default=[],
                        help="RGB-D sequence folders with ground truth (default: generate)")
    parser.add_argument("--gt", default="trajectory.log",
                        help="ground-truth trajectory file name inside each sequence")
    parser.add_argument("--sequences", type=int, default=3)
    parser.add_argument("--frames", type=int, default=None,
                        help="frames per synthetic sequence (default 1000; --unordered: 500)")
    parser.add_argument("--seed", type=int, default=1000, help="held-out synthetic seed")
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument("--weights", default="", help="GeoTransformer weights")
    parser.add_argument("--config", default="{}", help="JSON of config overrides")
    parser.add_argument("--repeats", type=int, default=1, help="runs per back-end (timing)")
    parser.add_argument("--work", type=Path,
                        default=Path.home() / ".cache" / "o3d_geotr" / "bench_multiway",
                        help="sequences and run folders (reused: runs resume)")
    parser.add_argument("--markdown", action="store_true")
    parser.add_argument("--output", type=Path, help="write all results as JSON")
    parser.add_argument("--unordered", action="store_true",
                        help="unordered fragment sets instead: --sequences synthetic scenes "
                             "(two sets each) and the real set from --real")
    parser.add_argument("--real", type=Path,
                        default=ROOT.parent / "shared" / "data" / "real_validation",
                        help="with --unordered: real_validation pairs (left out if absent)")
    parser.add_argument("--real-draws", type=int, default=1,
                        help="with --unordered: draws of random frames for the real sets that "
                             "are moved")
    args = parser.parse_args()
    config = {"n_frames_per_fragment": 100, **json.loads(args.config),
              "geotransformer_weights": args.weights}
    load_config(None, config)
    if args.unordered:
        from multiway_unordered import benchmark_unordered
        benchmark_unordered(args, config)
        return
    sequences = args.input or make_sequences(args.work, args.sequences, args.frames or 1000,
                                             args.seed, config["n_frames_per_fragment"])
    results: dict = {}
    for sequence in sequences:
        rows = results.setdefault(sequence.name, {})
        for backend in args.backends:
            reason = backend_unavailable(backend, config)
            if reason is not None:
                rows[backend] = {"unavailable": reason}
                continue
            rows[backend] = run_backend(sequence, sequence / args.gt, backend, config,
                                        args.work, args.repeats)
            print(f"{sequence.name} {backend}: ATE {rows[backend]['ate_rmse']:.4f} m",
                  flush=True)
    print(markdown(results) if args.markdown else json.dumps(results, indent=1))
    print("\n".join(verdicts(results)))
    if args.output:
        args.output.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
