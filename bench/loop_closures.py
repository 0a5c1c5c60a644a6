"""Loop-closure quality of a multiway run against the ground truth, per back-end.

The multiway ATE depends on which loop closures reach the pose graph: right ones pull the
fragments together, wrong ones must be pruned by the line process. This scores every
loop-closure candidate (non-consecutive fragment pair) of finished `reconstruct` run folders
on the same fragments, without redoing the run: the back-end answers come from each run's
pair cache (computed and cached there when missing, e.g. for other weights via --config).
A registration is *accurate* within ACCURATE m at 1 m of the ground-truth relative pose of
the fragments' first cameras, *rough* within ROUGH m (the fragments' own bends make even
perfect registrations deviate by a few cm), else wrong; *kept* is the weak-edge rule's verdict.

    python bench/loop_closures.py W/runs/SEQ/geotransformer_0 W/runs/SEQ/fpfh-ransac_0 \
        --gt SEQ/trajectory.log [--pairs]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.io_formats import read_camera_poses_log  # noqa: E402
from pipelines.reconstruction.config import load_config  # noqa: E402
from pipelines.reconstruction.inputs import read_fragment  # noqa: E402
from pipelines.reconstruction.odometry import transform_deviation  # noqa: E402
from pipelines.reconstruction.pair_cache import PairCache  # noqa: E402
from pipelines.reconstruction.pipeline import PAIR_CACHE, REPORT  # noqa: E402
from pipelines.reconstruction.registration import (  # noqa: E402
    register_loop_closure_pair, verification_clouds)
from multiway import WRONG_LOOP_CLOSURE, fragment_truth  # noqa: E402  (bench/, this folder)

# metres at 1 m (see transform_deviation); accurate is what bench/multiway.py does not
# count as wrong
ACCURATE, ROUGH = WRONG_LOOP_CLOSURE, 0.5


def score_run(run: Path, camera_to_world: list[np.ndarray], overrides: dict) -> list[dict]:
    """Every loop-closure candidate of `run`: pair, deviation from the truth, overlap, kept."""
    report = json.loads((run / REPORT).read_text())
    config = load_config(None, {**report["config"], **overrides})
    paths = sorted((run / "fragments").glob("fragment_[0-9][0-9][0-9].ply"))
    clouds = [read_fragment(path) for path in paths]
    verification = verification_clouds(clouds, config["voxel_size"])
    cache = PairCache(run / PAIR_CACHE)
    step = config["n_frames_per_fragment"]
    rows = []
    for s in range(len(paths)):
        for t in range(s + 2, len(paths)):
            edge = register_loop_closure_pair(paths, clouds, verification, s, t, config, cache)
            truth = fragment_truth(camera_to_world, s, t, step)
            rows.append({"pair": (s, t), "kept": edge["kept"], "overlap": edge["overlap"],
                         "deviation": transform_deviation(edge["transformation"], truth)})
    return rows


def summary_line(name: str, rows: list[dict]) -> str:
    """Counts of accurate / rough / wrong registrations, all and kept."""
    def counts(selected: list[dict]) -> str:
        accurate = sum(r["deviation"] < ACCURATE for r in selected)
        rough = sum(ACCURATE <= r["deviation"] < ROUGH for r in selected)
        return f"{accurate} / {rough} / {len(selected) - accurate - rough}"
    kept = [r for r in rows if r["kept"]]
    return f"| {name} | {len(rows)} | {counts(rows)} | {len(kept)} | {counts(kept)} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished reconstruct run folders")
    parser.add_argument("--gt", type=Path, required=True, help="ground-truth trajectory.log")
    parser.add_argument("--config", default="{}", help="JSON overrides of the runs' configs")
    parser.add_argument("--pairs", action="store_true", help="also list every pair")
    args = parser.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    camera_to_world = read_camera_poses_log(args.gt)
    scored = {run: score_run(run, camera_to_world, json.loads(args.config)) for run in args.runs}
    print("| run | candidates | accurate / rough / wrong | kept | kept accurate / rough / wrong |")
    print("|---|---|---|---|---|")
    for run, rows in scored.items():
        print(summary_line(f"{run.parent.name}/{run.name}", rows))
    if args.pairs:
        for run, rows in scored.items():
            print(f"\n{run}: pair deviation (m at 1 m) overlap, K = kept")
            print("  ".join(f"{r['pair'][0]}-{r['pair'][1]} {r['deviation']:.2f} "
                            f"{r['overlap']:.2f}{' K' if r['kept'] else ''}" for r in rows))


if __name__ == "__main__":
    main()
