"""Does a fragment set's truth fit its geometry? ICP variants started from the true relative
pose of every overlapping pair: how far each moves it, and how well the clouds fit there.

Where independent ICP variants agree with each other, fit the clouds better than the truth
does, and all end centimetres from it, the truth is what is off, and an ATE below that
distance cannot rank back-ends on the set (the unordered benchmark's "truth's ICP spread").
The variants: the pipeline's refinement ICP (`multiscale_icp` at its scales), point-to-plane
ICP with a Tukey kernel, and generalized ICP. Fit: the share of source points within 2.5 cm of
the target, and their RMSE.

    python bench/truth_fit.py --real ../shared/data/real_validation --work /tmp/truth_fit
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from multiway_unordered import (load_set, make_real_sets, overlapping_pairs, pose_error,  # noqa: E402
                                set_clouds)
from pipelines.reconstruction.config import load_config  # noqa: E402
from pipelines.reconstruction.icp import multiscale_icp  # noqa: E402
from pipelines.reconstruction.refinement import REFINE_ITERATIONS, refinement_scales  # noqa: E402

reg = o3d.pipelines.registration
FIT_RADIUS = 0.025     # metres: the fragments' own resolution
ITERATIONS = 50


def pipeline_icp(source, target, start: np.ndarray, voxel: float) -> np.ndarray:
    return multiscale_icp(source, target, refinement_scales(voxel), REFINE_ITERATIONS, start)[0]


def tukey_icp(source, target, start: np.ndarray, voxel: float) -> np.ndarray:
    transformation = start
    for radius in refinement_scales(voxel):
        transformation = reg.registration_icp(
            source, target, radius, transformation,
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=radius)),
            reg.ICPConvergenceCriteria(max_iteration=ITERATIONS)).transformation
    return transformation


def generalized_icp(source, target, start: np.ndarray, voxel: float) -> np.ndarray:
    transformation = start
    for radius in refinement_scales(voxel)[:2]:
        transformation = reg.registration_generalized_icp(
            source, target, radius, transformation,
            reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(max_iteration=ITERATIONS)).transformation
    return transformation


VARIANTS = {"pipeline ICP": pipeline_icp, "point-to-plane, Tukey": tukey_icp,
            "generalized ICP": generalized_icp}


def fit(source, target, transformation: np.ndarray) -> tuple[float, float]:
    """Share of `source` within FIT_RADIUS of `target` under `transformation`, and its RMSE."""
    evaluation = reg.evaluate_registration(source, target, FIT_RADIUS, transformation)
    return evaluation.fitness, evaluation.inlier_rmse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--real", type=Path, default=ROOT.parent / "shared" / "data" / "real_validation")
    parser.add_argument("--work", type=Path, default=Path("truth_fit"))
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    truth = load_set(make_real_sets(args.work, args.real, args.seed)[0])
    voxel = load_config().registration.voxel_size
    clouds = set_clouds(truth.folder, len(truth.poses))
    for cloud in clouds:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.5 * voxel, max_nn=30))
    moves = {name: [] for name in VARIANTS}
    apart, better = [], {name: 0 for name in VARIANTS}
    print("| pair | truth: share within 2.5 cm / RMSE | " +
          " | ".join(f"{name}: moved (cm, deg), share / RMSE" for name in VARIANTS) + " |")
    print("|---|---|" + "---|" * len(VARIANTS))
    for s, t in overlapping_pairs(truth, clouds):
        start = truth.relative(s, t)
        share, rmse = fit(clouds[s], clouds[t], start)
        cells, ends = [f"{share:.3f} / {100 * rmse:.2f} cm"], []
        for name, icp in VARIANTS.items():
            end = icp(clouds[s], clouds[t], start, voxel)
            metres, degrees = pose_error(end, start, truth.centres[s])
            end_share, end_rmse = fit(clouds[s], clouds[t], end)
            moves[name].append(metres)
            better[name] += end_share > share and end_rmse < rmse
            ends.append(end)
            cells.append(f"{100 * metres:.1f}, {degrees:.2f}; {end_share:.3f} / {100 * end_rmse:.2f} cm")
        apart.append(max(pose_error(a, b, truth.centres[s])[0]
                         for k, a in enumerate(ends) for b in ends[k + 1:]))
        print(f"| {s}-{t} | " + " | ".join(cells) + " |", flush=True)
    print(f"\n{len(apart)} overlapping pairs of {truth.name}:")
    for name in VARIANTS:
        print(f"- {name}: moves the truth by {100 * statistics.median(moves[name]):.1f} cm "
              f"(median; {100 * min(moves[name]):.1f}-{100 * max(moves[name]):.1f}), and fits "
              f"better there (more points within 2.5 cm at a lower RMSE) on {better[name]} pairs")
    print(f"- the three ends lie within {100 * statistics.median(apart):.1f} cm of each other "
          f"(median over pairs of the largest distance between two of them; at most "
          f"{100 * max(apart):.1f} cm)")


if __name__ == "__main__":
    main()
