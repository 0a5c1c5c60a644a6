"""Where coarse matching stops transferring: patch inlier ratio of the top superpoint matches
made from the backbone's features and from the geometric transformer's, on real validation
pairs and on the pairs a model was trained on, in one process.

    python bench/coarse_matching.py --real ../shared/data/real_validation \\
        --set "NAME=FOLDER" [--set ...] [--pairs 30] [--weights CHECKPOINT] [--markdown]

Each --set is a folder of training pairs (`o3d-geotr train --data` layouts), of which --pairs
are drawn (seeded). Per set and feature: PIR@32 and PIR@256, the share of the 32 / 256 best
dual-normalised superpoint matches whose patches overlap under the ground truth, and the
chance level (overlapping superpoint pairs / all pairs). A model that matches its training
pairs far better than real validation pairs has learnt its training scenes, not what real
scans share; a transformer that adds little over its backbone on real pairs has learnt no
context that transfers.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import o3d_geotr  # noqa: E402
from o3d_geotr.matching.superpoint import superpoint_matching  # noqa: E402
from pipelines.evaluation.stage_metrics import read_real_pairs  # noqa: E402
from pipelines.training.datasets import open_pairs, read_points  # noqa: E402
from pipelines.training.targets import node_correspondences  # noqa: E402

TOP = (32, 256)


def pair_ratios(model, source: np.ndarray, target: np.ndarray, transformation: np.ndarray
                ) -> dict[str, list[float]] | None:
    """PIR@k of backbone and transformer features, and the chance level, of one pair (None if
    no superpoint pair overlaps)."""
    out, _, _ = model.network_output(source, target)
    corr, _ = node_correspondences(out["ref"], out["src"], torch.from_numpy(transformation).float(),
                                   model.cfg.matching_radius)
    if not len(corr):
        return None
    overlapping = set(map(tuple, corr.tolist()))
    masks = out["ref"].node_masks, out["src"].node_masks
    features = {"backbone": (F.normalize(out["ref_feats_c_backbone"], dim=1),
                             F.normalize(out["src_feats_c_backbone"], dim=1)),
                "transformer": (out["ref_feats_c"], out["src_feats_c"])}
    ratios = {}
    for name, (ref_feats, src_feats) in features.items():
        ref, src, _ = superpoint_matching(ref_feats, src_feats, *masks, max(TOP),
                                          model.cfg.dual_normalization)
        hits = np.array([pair in overlapping for pair in zip(ref.tolist(), src.tolist())])
        ratios[name] = [float(hits[:k].mean()) for k in TOP]
    chance = len(overlapping) / (int(masks[0].sum()) * int(masks[1].sum()))
    ratios["chance"] = [chance] * len(TOP)
    return ratios


def training_pairs(folder: str, count: int, seed: int = 0):
    """`count` seeded pairs of a training folder as (source, target, source -> target)."""
    records = open_pairs(folder)
    rng = np.random.default_rng(seed)
    for index in rng.choice(len(records), min(count, len(records)), replace=False):
        record = records[int(index)]
        yield read_points(record.src_path), read_points(record.ref_path), record.transform


def summarise(model, pairs) -> dict[str, tuple[int, list[float]]]:
    per_feature: dict[str, list[list[float]]] = {}
    for source, target, transformation in pairs:
        ratios = pair_ratios(model, source, target, transformation)
        for name, values in (ratios or {}).items():
            per_feature.setdefault(name, []).append(values)
    return {name: (len(rows), np.mean(rows, axis=0).tolist()) for name, rows in per_feature.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", required=True, help="folder of real pairs (real_validation layout)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=FOLDER",
                        help="a folder of training pairs, with its name in the table")
    parser.add_argument("--pairs", type=int, default=30, help="pairs drawn per --set")
    parser.add_argument("--weights", default=None, help="checkpoint (default: bundled)")
    parser.add_argument("--markdown", action="store_true")
    args = parser.parse_args()
    model = o3d_geotr.load_model(args.weights)
    sets = {"real validation": summarise(model, ((p.source, p.target, p.transformation)
                                                 for p in read_real_pairs(Path(args.real))))}
    for item in args.set:
        name, _, folder = item.partition("=")
        if not folder:
            parser.error(f"--set takes NAME=FOLDER, got {item!r}")
        sets[name] = summarise(model, training_pairs(folder, args.pairs))
    header = ["set", "features", "pairs"] + [f"PIR@{k}" for k in TOP]
    rows = [[name, feature, str(count)] + [f"{v:.3f}" for v in values]
            for name, table in sets.items() for feature, (count, values) in table.items()]
    if args.markdown:
        print("| " + " | ".join(header) + " |\n|" + "---|" * len(header))
        print("\n".join("| " + " | ".join(row) + " |" for row in rows))
    else:
        print("  ".join(f"{h:>16}" for h in header))
        print("\n".join("  ".join(f"{c:>16}" for c in row) for row in rows))


if __name__ == "__main__":
    main()
