"""`o3d-geotr train`: train (or fine-tune) GeoTransformer on registration pairs."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import click
import torch

from pipelines.json_files import read_json_object

from o3d_geotr.checkpoint import read_checkpoint
from o3d_geotr.config import config_from_dict
from .datasets import PairDataset, open_pairs, select_overlap, split_scenes
from .run_config import TrainConfig, resolve_config, train_config_from_dict
from .export import export_weights
from .trainer import RUN_CONFIG, Trainer

def _synthesize(data: Path, scenes: int, seed: int) -> None:
    """Generate the missing synthetic scenes into `data` (keeps the complete ones)."""
    from pipelines.synthetic import SynthConfig, generate_dataset   # Open3D: only to generate
    resume = (data / "synth_config.json").is_file()
    click.echo(f"synthetic data: {scenes} scenes (seed {seed}) in {data}")
    generate_dataset(data, scenes=scenes, seed=seed, config=SynthConfig(), resume=resume,
                     progress=True)


def _datasets(info: dict, cfg: TrainConfig) -> tuple[PairDataset, PairDataset | None, dict]:
    records = select_overlap(open_pairs(info["data"], info["metadata"], info["fragments"]),
                             cfg.min_overlap, cfg.max_overlap)
    if info["val_data"] is not None:
        train = records
        val = open_pairs(info["val_data"], info["val_metadata"], info["fragments"])
        val = select_overlap(val, cfg.min_overlap, cfg.max_overlap)
    else:
        train, val = split_scenes(records, info["val_scenes"])
    kwargs = dict(augment=cfg.augment, seed=cfg.seed, voxel_size=cfg.input_voxel_size)
    names = "\n".join(r.name for r in train) + "\n--\n" + "\n".join(r.name for r in val)
    counts = {"train_pairs": len(train), "train_scenes": len({r.scene for r in train}),
              "val_pairs": len(val), "val_scenes_held_out": sorted({r.scene for r in val}),
              "pairs_sha256": hashlib.sha256(names.encode()).hexdigest()}
    if "pairs_sha256" in info and info["pairs_sha256"] != counts["pairs_sha256"]:
        raise ValueError(f"the pairs in {info['data']} changed since the run started (scenes "
                         "added or removed); resume needs the same data, or start a new run")
    return PairDataset(train, **kwargs), PairDataset(val, **kwargs) if val else None, counts


def _path(value: Path | None) -> str | None:
    return str(value.resolve()) if value is not None else None


@click.command("train")
@click.option("--config", "config_spec", default=None,
              help="Model config: 3dmatch, 3dmatch-lite, ... or a JSON file (a model config, "
                   '{"base": "3dmatch-lite", "init_dim": 32, ...}, or a run config.json).')
@click.option("--data", type=click.Path(path_type=Path), default=None,
              help="Training data folder: 3DMatch fragment layout (cloud_bin_*.ply + gt.log, "
                   "also the synthetic generator's output) or, with --metadata, PREDATOR .pth.")
@click.option("--out", "run_dir", type=click.Path(path_type=Path), required=True,
              help="Run folder: config.json, checkpoint.pth, history.json.")
@click.option("--steps", type=int, default=None, help="Total training steps (pairs).")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda or cuda:N.")
@click.option("--resume", is_flag=True, help="Continue the run in --out where it stopped.")
@click.option("--init", "init_weights", type=click.Path(path_type=Path), default=None,
              help="Fine-tune: start a new run from these weights (exported or run checkpoint, or "
                   "a released checkpoint of the same --config) instead of random ones.")
@click.option("--metadata", type=click.Path(path_type=Path), default=None,
              help="PREDATOR-style metadata .pkl (pcd0/pcd1 paths relative to --data).")
@click.option("--fragments", type=click.Path(path_type=Path), default=None,
              help="Folder with <scene>/cloud_bin_*.ply when kept apart from gt.log.")
@click.option("--val-data", type=click.Path(path_type=Path), default=None,
              help="Held-out validation data (default: the last --val-scenes scenes of --data): "
                   "a layout of --data, or pair folders (source.npy, target.npy, gt.txt) such as "
                   "../shared/data/real_validation, to follow real-scan figures during the run.")
@click.option("--val-metadata", type=click.Path(path_type=Path), default=None)
@click.option("--val-scenes", type=int, default=1, show_default=True,
              help="Scenes of --data held out for validation (0: no validation).")
@click.option("--synth-scenes", type=int, default=0,
              help="First generate this many synthetic scenes into --data (resumable cache).")
@click.option("--synth-seed", type=int, default=0, show_default=True)
@click.option("--seed", type=int, default=None, help="Training seed (data order, augmentation).")
@click.option("--checkpoint-every", type=int, default=None, help="Steps between checkpoints.")
@click.option("--val-every", type=int, default=None, help="Steps between validations.")
@click.option("--val-pairs", type=int, default=None, help="Held-out pairs per validation.")
@click.option("--point-limit", type=int, default=None, help="Max points per training cloud.")
@click.option("--min-overlap", type=float, default=None, help="Training pairs have overlap above this.")
@click.option("--input-voxel-size", type=float, default=None,
              help="Voxelise clouds at load (metres), e.g. 0.05 for a 5 cm model.")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="torch CPU threads (default: torch's choice; 1 is fastest on a busy machine).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def train_command(config_spec, data, run_dir, steps, device, resume, init_weights, metadata, fragments, val_data,
                  val_metadata, val_scenes, synth_scenes, synth_seed, seed, checkpoint_every,
                  val_every, val_pairs, point_limit, min_overlap, input_voxel_size, threads,
                  quiet) -> None:
    """Train GeoTransformer (paper losses, Adam, exact resume) into the run folder --out."""
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise click.UsageError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu")
    try:
        torch_device = torch.device(device)
    except RuntimeError:
        raise click.UsageError(f"unknown --device {device!r}; use cpu or cuda") from None
    if threads is not None:
        torch.set_num_threads(threads)
    overrides = dict(steps=steps, seed=seed, checkpoint_every=checkpoint_every,
                     val_every=val_every, val_pairs=val_pairs, min_overlap=min_overlap,
                     input_voxel_size=input_voxel_size)
    try:
        if resume and init_weights is not None:
            raise click.UsageError("--init starts a new run; it cannot be combined with --resume")
        if resume:
            saved_path = run_dir / RUN_CONFIG
            if not saved_path.is_file():
                raise ValueError(f"cannot resume: {saved_path} not found; start a new run "
                                 "without --resume")
            saved = read_json_object(saved_path, "the run's config")
            if not {"model", "training", "data"} <= set(saved):
                raise ValueError(f"cannot resume: {saved_path} is not a run config (it lacks "
                                 "model / training / data); start a new run without --resume")
            if config_spec is not None and resolve_config(config_spec)[0].replace(
                    neighbor_limits=None) != config_from_dict(saved["model"]).replace(neighbor_limits=None):
                raise ValueError(f"--config differs from the model of the run in {run_dir}")
            if data is not None and _path(data) != saved["data"]["data"]:
                raise ValueError(f"--data differs from the run's data {saved['data']['data']}")
            model_cfg = config_from_dict(saved["model"])
            cfg = train_config_from_dict(saved["training"]).replace(steps=steps)
            info = saved["data"]
        else:
            if config_spec is None or data is None:
                raise click.UsageError("a new run needs --config and --data (or pass --resume)")
            if synth_scenes:
                _synthesize(data, synth_scenes, synth_seed)
            model_cfg, training = resolve_config(config_spec)
            cfg = train_config_from_dict(training).replace(**overrides)
            if point_limit is not None:
                cfg = cfg.replace(augment=dataclasses.replace(cfg.augment, point_limit=point_limit))
            info = {"data": _path(data), "metadata": _path(metadata), "fragments": _path(fragments),
                    "val_data": _path(val_data), "val_metadata": _path(val_metadata),
                    "val_scenes": 0 if val_data is not None else val_scenes,
                    "init": _path(init_weights)}
        train, val, counts = _datasets(info, cfg)
        trainer = Trainer(model_cfg, cfg, train, run_dir, val, torch_device,
                          {**info, **counts}, progress=not quiet)
        if resume:
            trainer.resume()
        else:
            trainer.start(read_checkpoint(init_weights) if init_weights is not None else None)
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    click.echo(f"{model_cfg.name}: {counts['train_pairs']} training pairs "
               f"({counts['train_scenes']} scenes), {counts['val_pairs']} validation pairs; "
               f"neighbour limits {list(trainer.model_cfg.neighbor_limits)}; step {trainer.step}"
               f" of {cfg.steps}")
    result = trainer.run()
    state = "stopped (resume with --resume)" if result.interrupted else "done"
    click.echo(f"{state} at step {result.step}; checkpoint {result.checkpoint}")


@click.command("export-weights")
@click.argument("run", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--inference", default=None, metavar="JSON",
              help='Inference-only settings tuned on validation data, e.g. '
                   '\'{"num_correspondences": 1024, "lgr": {"acceptance_radius": 0.2}}\'.')
@click.option("--interpolate-from", "base", default=None, type=click.Path(path_type=Path),
              metavar="BASE", help="Run (or checkpoint) that RUN was fine-tuned from: export "
              "(1 - alpha) * BASE + alpha * RUN (weight-space ensemble, WiSE-FT).")
@click.option("--alpha", default=0.5, show_default=True, type=click.FloatRange(0.0, 1.0),
              help="Weight of RUN with --interpolate-from.")
def export_command(run: Path, out: Path, inference: str | None, base: Path | None,
                   alpha: float) -> None:
    """Write the inference weights of training RUN (folder or checkpoint.pth) to OUT, for
    `load_model(OUT)` / `--model OUT` (model, config, neighbour limits, provenance)."""
    try:
        settings = json.loads(inference) if inference else None
        if settings is not None and not isinstance(settings, dict):
            raise ValueError("--inference must be a JSON object")
        path = export_weights(run, out, settings, base=base, alpha=alpha)
    except json.JSONDecodeError as err:
        raise click.UsageError(f"--inference is not valid JSON: {err}") from None
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    click.echo(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":   # `python -m pipelines.training.cli`: training alone, without Open3D
    train_command()
