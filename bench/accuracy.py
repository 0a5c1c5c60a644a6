"""Registration accuracy of GeoTransformer beside the classical back-ends, on real or
held-out synthetic pairs.

Real pairs (the acceptance benchmark), stage by stage:

    python bench/accuracy.py --real ../shared/data/real_validation [--weights CHECKPOINT]
        [--orientations 1] [--backends geotransformer,fpfh-ransac,kiss-matcher] [--seeds 3]
        [--rotations K [--max-degrees 30]] [--synthetic-pairs 60] [--input-scale 1]
        [--output result.json] [--markdown]

prints per pair and per band (3DMatch > 30 % overlap, 3DLoMatch 10-30 %) the paper's stage
metrics (`pipelines.evaluation.stage_metrics`): patch inlier ratio (PIR, coarse matching),
inlier ratio (IR, fine matching; per pair also IR_answer, the same under GeoTransformer's
answer: above IR on a failed pair, its matches favour the wrong answer), feature-matching
recall (FMR), RRE / RTE of the registered pairs, registration recall (RR: mean
source-point displacement < 0.2 m) and the median seconds per pair of GeoTransformer (one
network pass unless --orientations), FPFH + RANSAC 5 cm (each of --seeds seeds; IR of its
mutual FPFH matches) and KISS-Matcher 5 cm, all in one run. The acceptance figures are those
of the pairs as given.
- `--rotations K` adds K copies of each pair with its source turned by up to --max-degrees
  (more trials of the same geometry, for choosing checkpoints).
- `--input-scale S` runs GeoTransformer on the clouds scaled by S: the same weights at a voxel
  S times finer, for the cost and accuracy of a finer scale without training one.
- `--synthetic-pairs N` adds up to N non-consecutive held-out synthetic pairs per band from
  --data (bands "synthetic 3DMatch" / "synthetic 3DLoMatch"), the same metrics beside the
  real ones.

Held-out synthetic scenes, registration recall over the 3DMatch protocol:

    python bench/accuracy.py [--weights CHECKPOINT] [--scenes 7] [--frames 1000] [--seed 9000] [--data DIR]
                             [--backends geotransformer,fpfh-ransac]

Generates (or reuses) held-out synthetic scenes with a seed the training data never uses
(1000-frame sequences: revisits give many non-consecutive pairs, 50-frame fragments as in training),
then runs the 3DMatch pair protocol (`pipelines.evaluation.pairs`) on the 3DMatch-like
(> 30 % overlap) and 3DLoMatch-like (10-30 %) sets with both back-ends in one run:
GeoTransformer (the bundled model, or --weights) and FPFH + RANSAC with the tutorial settings at
5 cm. Prints the registration recall (RMSE < 0.2 m over non-consecutive pairs) of each, the
pair counts per band, and whether the real 3DMatch demo pair in ../shared registers.
`--backends geotransformer` skips the baseline (half the time) while iterating on a model; the
acceptance figures come from a run with both.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from pipelines.reconstruction.config import ReconstructionConfig  # noqa: E402
SHARED = ROOT.parent / "shared"
BACKENDS = ("geotransformer", "fpfh-ransac")
LABELS = {"geotransformer": "GeoTransformer", "fpfh-ransac": "FPFH+RANSAC 5 cm"}
#: Registration settings of both back-ends: 5 cm voxels, RANSAC with the Open3D tutorial's settings.
PAIR_CONFIG = {"voxel_size": 0.05, "seed": 0, "ransac_max_iteration": 100000, "ransac_confidence": 0.999}


def held_out_scenes(folder: Path, scenes: int, seed: int, frames: int) -> Path:
    from pipelines.synthetic import SynthConfig, generate_dataset
    generate_dataset(folder, scenes=scenes, seed=seed, config=SynthConfig(frames=frames),
                     resume=folder.exists(), progress=True)
    return folder


def band_recall(folder: Path, band: str, config: ReconstructionConfig,
                backends: tuple[str, ...] = BACKENDS) -> dict[str, tuple[int, float, float]]:
    """(recall pairs, registration recall, seconds per pair) of each back-end over all scenes
    of a band."""
    from pipelines.evaluation.pairs import evaluate_pairs
    table = evaluate_pairs(folder / band, backends, config, fragments_root=folder)["table"]
    result = {}
    for backend in backends:
        rows = [row for scene, row in table[backend].items() if scene != "mean" and row["recall_pairs"]]
        total = sum(int(row["recall_pairs"]) for row in rows)
        registered = sum(row["registration_recall"] * row["recall_pairs"] for row in rows)
        seconds = np.mean([row["seconds_per_pair"] for row in rows])
        result[backend] = (total, registered / total if total else float("nan"), seconds)
    return result


def load_demo_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The real 3DMatch demo pair in ../shared: (src, ref, gt src -> ref, gt.info 6x6), or None
    where ../shared lacks it."""
    from pipelines.io_formats import read_gt_info
    folder = SHARED / "data" / "demo_pair"
    if not folder.is_dir():
        return None
    src, ref, gt = (np.load(folder / f) for f in ("src.npy", "ref.npy", "gt.npy"))
    info = read_gt_info(SHARED / "data" / "3dmatch_benchmark" / "3DMatch" / "7-scenes-redkitchen"
                        / "gt.info").matrices[(0, 6)]
    return src, ref, gt, info


def demo_pair_rmse(weights: str | None) -> float | None:
    import o3d_geotr
    from pipelines.evaluation.pairs import transformation_rmse
    pair = load_demo_pair()
    if pair is None:
        return None
    src, ref, gt, info = pair
    model = o3d_geotr.load_model(weights)
    estimate = np.asarray(o3d_geotr.registration_geotransformer(src, ref, model=model).transformation)
    return transformation_rmse(estimate, gt, info)


REAL_BACKENDS = ("geotransformer", "fpfh-ransac", "kiss-matcher")
STAGE_COLUMNS = ("pairs", "PIR", "IR", "FMR", "RR", "RRE", "RTE", "seconds")


def _cell(value) -> str:
    return "-" if value is None else f"{value:.0f}" if isinstance(value, int) else f"{value:.3f}"


def stage_lines(table: dict, markdown: bool) -> list[str]:
    """One line per back-end and band: the summary columns (PIR / IR only where measured)."""
    header = ["backend", "band", *STAGE_COLUMNS]
    rows = [[backend, band, *(_cell(summary.get(key)) for key in STAGE_COLUMNS)]
            for backend, bands in table.items() for band, summary in bands.items()]
    if markdown:
        return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
            ["| " + " | ".join(row) + " |" for row in rows]
    return ["".join(f"{cell:>15}" if k < 2 else f"{cell:>9}" for k, cell in enumerate(line))
            for line in [header] + rows]


def real_benchmark(args: argparse.Namespace) -> None:
    """Stage metrics of every back-end on the real pairs (and synthetic ones), one run."""
    import o3d_geotr
    from pipelines.evaluation import stage_metrics
    backends = tuple(name.strip() for name in args.backends.split(",") if name.strip())
    unknown = sorted(set(backends) - set(REAL_BACKENDS))
    if unknown or not backends:
        raise SystemExit(f"--backends takes a comma-separated subset of {', '.join(REAL_BACKENDS)}, "
                         f"got {args.backends!r}")
    pairs = stage_metrics.read_real_pairs(args.real)
    if args.rotations:
        pairs += stage_metrics.rotated_copies(pairs, args.rotations, args.max_degrees or None)
    if args.synthetic_pairs:
        folder = held_out_scenes(args.data, args.scenes, args.seed, args.frames)
        for band in ("3DMatch", "3DLoMatch"):
            pairs += stage_metrics.read_fragment_pairs(folder / band, f"synthetic {band}", folder,
                                                       args.synthetic_pairs)
    model = o3d_geotr.load_model(args.weights) if "geotransformer" in backends else None
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        rows = stage_metrics.evaluate(pairs, model, backends, tuple(range(args.seeds)),
                                      args.orientations, args.input_scale)
    for row in rows:
        measured = "  ".join(f"{key} {row[key]:.3f}" for key in ("PIR", "IR", "IR_answer", "RMSE", "RRE", "RTE", "seconds")
                             if key in row)
        print(f"{row['pair']:<40}{row['band']:<10}{row['backend']:<15}seed {row['seed']}  {measured}")
    table = stage_metrics.band_table(rows)
    print("\n".join(stage_lines(table, args.markdown)))
    if args.output:
        args.output.write_text(json.dumps({"weights": args.weights or "bundled",
                                           "orientations": args.orientations,
                                           "input_scale": args.input_scale,
                                           "table": table, "rows": rows}, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=None, help="GeoTransformer checkpoint (default: bundled)")
    parser.add_argument("--scenes", type=int, default=7,
                        help="held-out scenes (7 x 1000 frames give 278 + 189 recall pairs)")
    parser.add_argument("--frames", type=int, default=1000, help="RGB-D frames per held-out scene")
    parser.add_argument("--seed", type=int, default=9000, help="held-out seed (training uses others)")
    parser.add_argument("--data", type=Path, default=Path.home() / ".cache" / "o3d_geotr" / "heldout-1000")
    parser.add_argument("--backends", default=None,
                        help="comma-separated back-ends to run (default: all of the mode's)")
    parser.add_argument("--real", type=Path, default=None,
                        help="folder of real pairs (../shared/data/real_validation layout)")
    parser.add_argument("--orientations", type=int, default=1,
                        help="GeoTransformer passes with --real (1: the shipped default)")
    parser.add_argument("--input-scale", type=float, default=1.0,
                        help="with --real: GeoTransformer sees the clouds scaled by this (2: the "
                             "network at half its voxel, the reference's 2.5 cm for the 5 cm model)")
    parser.add_argument("--seeds", type=int, default=3, help="FPFH + RANSAC seeds with --real")
    parser.add_argument("--rotations", type=int, default=0,
                        help="with --real: also this many copies of each pair, its source turned "
                             "about its centroid (rows <pair>@k; the band summaries include them)")
    parser.add_argument("--max-degrees", type=float, default=30.0,
                        help="largest turn of --rotations (0: uniform over all rotations)")
    parser.add_argument("--synthetic-pairs", type=int, default=0,
                        help="with --real: also this many held-out synthetic pairs per band from --data")
    parser.add_argument("--output", type=Path, default=None, help="with --real: JSON of every row")
    parser.add_argument("--markdown", action="store_true", help="with --real: a markdown table")
    args = parser.parse_args()
    if args.real is not None:
        args.backends = args.backends or ",".join(REAL_BACKENDS)
        real_benchmark(args)
        return
    args.backends = args.backends or ",".join(BACKENDS)
    backends = tuple(name.strip() for name in args.backends.split(",") if name.strip())
    unknown = sorted(set(backends) - set(BACKENDS))
    if unknown or not backends:
        parser.error(f"--backends takes a comma-separated subset of {', '.join(BACKENDS)}, "
                     f"got {args.backends!r}")
    config = ReconstructionConfig.from_open3d({**PAIR_CONFIG, "geotransformer_weights": args.weights or ""})
    folder = held_out_scenes(args.data, args.scenes, args.seed, args.frames)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for band in ("3DMatch", "3DLoMatch"):
            recall = band_recall(folder, band, config, backends)
            pairs = next(iter(recall.values()))[0]
            figures = "  ".join(f"RR {LABELS[name]} {rr:.3f} ({seconds:.2f} s/pair)"
                                for name, (_, rr, seconds) in recall.items())
            print(f"{band:10s} recall pairs {pairs:4d}  {figures}")
    rmse = demo_pair_rmse(args.weights) if "geotransformer" in backends else None
    if rmse is not None:
        print(f"real 3DMatch demo pair: RMSE {rmse:.3f} m, registered: {rmse < 0.2}")


if __name__ == "__main__":
    main()
