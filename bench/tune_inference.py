"""Inference-only settings of a trained model, chosen on its run's *validation* scenes (never
on the held-out benchmark scenes): registration recall and seconds per pair of GeoTransformer
for each candidate setting, one line each, so the best can go into
`o3d-geotr export-weights RUN OUT --inference JSON`.

    python bench/tune_inference.py RUN_OR_CHECKPOINT SCENE [SCENE ...] [--setting JSON ...]

SCENE: a validation scene folder in the 3DMatch layout (gt.log + gt.info + cloud_bin_*.ply,
e.g. a synthetic scene's fragments/ folder). Without --setting it tries the defaults and a
small grid over the superpoint-correspondence count and the LGR acceptance radius.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GRID = [{}] + [{"num_correspondences": n, "lgr": {"acceptance_radius": 0.2}} for n in (256, 512, 1024)]


def recall(backend: str, config: dict, scenes: list[Path]) -> tuple[int, float, float]:
    """(recall pairs, registration recall, seconds per pair) of `backend` over `scenes`."""
    from pipelines.evaluation.pairs import evaluate_scene, summarize
    summary = summarize([r for scene in scenes for r in evaluate_scene(scene, [backend], config)])
    return summary["recall_pairs"], summary["registration_recall"], summary["seconds_per_pair"]


def report(label: str, figures: tuple[int, float, float]) -> None:
    pairs, registration_recall, seconds = figures
    print(f"{label:60s} recall pairs {pairs:4d}  RR {registration_recall:.3f}  {seconds:.2f} s/pair", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="training run folder or checkpoint / exported weights")
    parser.add_argument("scenes", type=Path, nargs="+", help="validation scene folders (3DMatch layout)")
    parser.add_argument("--setting", action="append", default=None,
                        help='inference settings as JSON, e.g. \'{"num_correspondences": 1024}\' (repeatable)')
    parser.add_argument("--baseline", action="store_true",
                        help="also Open3D FPFH + RANSAC (tutorial settings, 5 cm) on the same pairs")
    args = parser.parse_args()
    import open3d as o3d
    from accuracy import PAIR_CONFIG
    from pipelines.training.export import inference_weights, read_run_checkpoint, with_inference_settings
    checkpoint = read_run_checkpoint(args.run)
    weights = checkpoint if "provenance" in checkpoint else inference_weights(checkpoint)
    settings = [json.loads(s) for s in args.setting] if args.setting else GRID
    with tempfile.TemporaryDirectory() as folder, \
            o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if args.baseline:
            report("FPFH + RANSAC 5 cm", recall("fpfh-ransac", PAIR_CONFIG, args.scenes))
        for number, setting in enumerate(settings):
            path = Path(folder) / f"weights-{number}.pth"   # the back-end caches models by path
            torch.save(with_inference_settings(weights, setting) if setting else weights, path)
            report(json.dumps(setting), recall("geotransformer", {**PAIR_CONFIG, "geotransformer_weights": str(path)},
                                               args.scenes))


if __name__ == "__main__":
    main()
