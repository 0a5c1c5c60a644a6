"""How many patch points the point-matching loss labels as matched, for candidate radii tau.

The fine loss (paper section 3.5) labels a point of a ground-truth patch pair as matched when
its partner under the gt transform lies within tau, else it goes to the dustbin. tau must suit
the fine-level spacing of the model: with 5 cm voxels the fine points are ~10 cm apart, and a
tau of 5 cm leaves most true partners unlabelled. For a few training pairs this prints, per
tau, the fraction of valid patch points with a match (the figures behind the 5 cm recipe's
`loss.positive_radius` of 0.1 m).

    python bench/point_match_labels.py --data DIR [--weights RUN_OR_CHECKPOINT] [--pairs 12]
                                       [--radii 0.025,0.05,0.1]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from o3d_geotr.api import load_model  # noqa: E402
from pipelines.training.augmentation import AugmentConfig  # noqa: E402
from pipelines.training.datasets import PairDataset, open_pairs, select_overlap  # noqa: E402
from pipelines.training.losses import point_matching_labels  # noqa: E402
from pipelines.training.objective import sampled_targets  # noqa: E402


def matched_fractions(model, pair, radii: list[float], rng: np.random.Generator) -> list[float]:
    """Fraction of valid ref and src points of the gt patch pairs training would sample
    (`sampled_targets`) with a partner within each radius."""
    net = model.model
    pyramid = net.pyramid(pair.ref_points, pair.src_points, list(net.cfg.neighbor_limits))
    transform = torch.from_numpy(pair.transform)
    with torch.no_grad():
        enc = net.encode(pyramid)
        _, ref_nodes, src_nodes = sampled_targets(net, enc, transform, rng)
        ref_pts, ref_masks, _, _ = enc["ref"].gather(ref_nodes)
        src_pts, src_masks, _, _ = enc["src"].gather(src_nodes)
    valid = int(ref_masks.sum() + src_masks.sum())
    fractions = []
    for radius in radii:
        labels = point_matching_labels(ref_pts, src_pts, ref_masks, src_masks, transform, radius)
        unmatched = int(labels[:, :-1, -1].sum() + labels[:, -1, :-1].sum())
        fractions.append(1.0 - unmatched / max(valid, 1))
    return fractions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="training data folder (3DMatch layout)")
    parser.add_argument("--weights", default=None, help="model whose pyramid and patches to use (default: bundled)")
    parser.add_argument("--pairs", type=int, default=12)
    parser.add_argument("--radii", default="0.025,0.05,0.1", help="comma-separated tau values, metres")
    args = parser.parse_args()
    radii = [float(value) for value in args.radii.split(",")]
    model = load_model(args.weights)
    voxel = model.model.cfg.voxel_size
    records = select_overlap(open_pairs(args.data), 0.1)
    rng = np.random.default_rng(0)
    picks = rng.choice(len(records), min(args.pairs, len(records)), replace=False)
    dataset = PairDataset([records[i] for i in picks], AugmentConfig(rotation=False, noise=0.0), voxel_size=voxel)
    table = np.array([matched_fractions(model, dataset.original(i), radii, rng) for i in range(len(dataset))])
    print(f"{len(dataset)} pairs, model voxel {voxel} m: fraction of gt patch points with a match within tau")
    for radius, column in zip(radii, table.T):
        print(f"  tau {radius:.3f} m: {column.mean():.3f} (min {column.min():.3f}, max {column.max():.3f})")


if __name__ == "__main__":
    main()
