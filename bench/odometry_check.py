"""Stage-1 odometry check against the ground truth: RGB-D odometry, depth ICP and the referee.

For every consecutive frame pair of RGB-D sequences with a ground-truth trajectory, runs
Open3D's hybrid RGB-D odometry (from the identity, as stage 1 does) and the depth ICP check
started from it, and scores against the true relative pose (metres at 1 m, see
`transform_deviation`) what each rule would keep:
- `rgbd`: the odometry result always; `icp`: the ICP result always;
- `icp-wins`: ICP where the two disagree by more than `odometry_icp_max_deviation`
  (the rule up to session 11);
- `colour-referee`: on such a disagreement the one with the lower photometric residual,
  ties to ICP (the shipped rule, `CheckedOdometry`).
Prints per sequence and rule the mean / median / worst error and the pairs off by more than
1 and 2 cm, and how often colour picked the better result on disagreements. ~1 s per pair.

    python bench/odometry_check.py ~/.cache/o3d_geotr/heldout-1000/synth-000-room
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.io_formats import read_camera_poses_log  # noqa: E402
from pipelines.reconstruction.config import load_config  # noqa: E402
from pipelines.reconstruction.inputs import discover_rgbd_sequence  # noqa: E402
from pipelines.reconstruction.odometry import CheckedOdometry, transform_deviation  # noqa: E402

RULES = ("rgbd", "icp", "icp-wins", "colour-referee")


def pair_errors(sequence_folder: Path, gt_name: str, limit: int | None) -> dict[str, np.ndarray]:
    """Per rule, the error (m at 1 m) of the kept result for each successful frame pair; and
    under "disagree" whether the pair was a disagreement, under "colour_right" whether colour
    chose the better one."""
    config = load_config(None, {})
    sequence = discover_rgbd_sequence(sequence_folder, config)
    camera_to_world = read_camera_poses_log(sequence_folder / gt_name)
    odometry = CheckedOdometry(sequence, config)
    rows = []
    for source in range(min(len(sequence), limit or len(sequence)) - 1):
        target = source + 1
        truth = np.linalg.inv(camera_to_world[target]) @ camera_to_world[source]
        success, rgbd, _ = odometry.rgbd(source, target, np.identity(4))
        if not success:
            continue
        icp = odometry.depth_icp(source, target, rgbd)
        if icp is None:   # no depth correspondence: the check keeps the odometry result
            icp = rgbd
        disagree = transform_deviation(icp, rgbd) > config["odometry_icp_max_deviation"]
        colour_keeps_rgbd = disagree and odometry.colour_prefers(source, target, rgbd, icp)
        errors = [transform_deviation(rgbd, truth), transform_deviation(icp, truth)]
        rows.append((errors[0], errors[1], errors[int(disagree)],
                     errors[0] if colour_keeps_rgbd or not disagree else errors[1], disagree,
                     (errors[0] <= errors[1]) == colour_keeps_rgbd))
    table = np.array(rows, dtype=float).reshape(-1, 6)
    result = {rule: table[:, k] for k, rule in enumerate(RULES)}
    result["disagree"], result["colour_right"] = table[:, 4] > 0, table[:, 5] > 0
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequences", nargs="+", type=Path)
    parser.add_argument("--gt", default="trajectory.log")
    parser.add_argument("--frames", type=int, help="only the first FRAMES frames")
    args = parser.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    print("| sequence | rule | pairs | mean (mm) | median (mm) | max (mm) | > 10 mm | > 20 mm |")
    print("|---|---|---|---|---|---|---|---|")
    notes = []
    for folder in args.sequences:
        result = pair_errors(folder, args.gt, args.frames)
        for rule in RULES:
            error = result[rule] * 1000
            print(f"| {folder.name} | {rule} | {len(error)} | {error.mean():.2f} | "
                  f"{np.median(error):.2f} | {error.max():.1f} | {(error > 10).sum()} | "
                  f"{(error > 20).sum()} |")
        disagree = result["disagree"]
        notes.append(f"{folder.name}: {disagree.sum()} disagreements, colour picked the better "
                     f"result on {(result['colour_right'] & disagree).sum()}")
    print("\n".join(notes))


if __name__ == "__main__":
    main()
