"""Inference weights from a training run: the model, its config and neighbour limits, and
where they came from (steps, data, last validation); no optimizer or RNG state, so the file
is small enough to ship inside the package and loads with `o3d_geotr.load_model(path)`.

A fine-tuned run may also be exported as a weight-space interpolation with the run it started
from (WiSE-FT, Wortsman et al., CVPR 2022): (1 - alpha) * base + alpha * fine-tuned, which
keeps more of the base model's robustness off the fine-tuning data."""
from __future__ import annotations

import os
from pathlib import Path

import torch

from pipelines.atomic import atomic_path

from o3d_geotr.checkpoint import read_checkpoint
from o3d_geotr.config import config_from_dict
from .state import CHECKPOINT

PROVENANCE_KEYS = ("step", "training")
#: Model config keys that only change inference (no weight depends on them): settings tuned
#: on validation data after training may override them at export.
INFERENCE_KEYS = ("num_correspondences", "dual_normalization", "num_sinkhorn_iterations",
                  "orientations", "orientation_stop", "max_points", "max_superpoints",
                  "training_extent_m")


def inference_weights(checkpoint: dict) -> dict:
    """The part of a training checkpoint that inference needs (its weight average where the
    run keeps one), plus its provenance."""
    missing = [key for key in ("model", "config", "neighbor_limits") if key not in checkpoint]
    if missing:
        raise ValueError(f"not a training checkpoint of this project (missing {', '.join(missing)})")
    if "provenance" in checkpoint:   # already exported
        provenance = checkpoint["provenance"]
    else:
        validation = checkpoint.get("history", {}).get("validation", [])
        provenance = {**{k: checkpoint[k] for k in PROVENANCE_KEYS if k in checkpoint},
                      "last_validation": validation[-1] if validation else None,
                      "weights": "moving average" if "average" in checkpoint else "last step"}
    return {"model": checkpoint.get("average", checkpoint["model"]), "config": checkpoint["config"],
            "neighbor_limits": list(checkpoint["neighbor_limits"]), "provenance": provenance}


def with_inference_settings(weights: dict, settings: dict) -> dict:
    """`weights` with inference-only config keys replaced (INFERENCE_KEYS, and "lgr": {...}
    for local-to-global registration keys); recorded in the provenance, on top of settings
    an earlier export applied."""
    unknown = sorted(set(settings) - set(INFERENCE_KEYS) - {"lgr"})
    if unknown:
        raise ValueError(f"not inference-only settings: {', '.join(unknown)} (allowed: "
                         f"{', '.join(INFERENCE_KEYS)}, lgr)")
    config = _merged(weights["config"], settings)
    config_from_dict(config)   # unknown lgr keys fail here, not at load time
    earlier = weights["provenance"].get("inference_settings", {})
    return {**weights, "config": config,
            "provenance": {**weights["provenance"], "inference_settings": _merged(earlier, settings)}}


def _merged(config: dict, settings: dict) -> dict:
    """`config` with `settings` on top, the nested "lgr" dict merged key by key."""
    merged = {**config, **{k: v for k, v in settings.items() if k != "lgr"}}
    if "lgr" in config or "lgr" in settings:
        merged["lgr"] = {**config.get("lgr", {}), **settings.get("lgr", {})}
    return merged


def interpolate_weights(base: dict, fine_tuned: dict, alpha: float) -> dict:
    """Inference weights (1 - alpha) * base + alpha * fine_tuned, with fine_tuned's config and
    neighbour limits; both must be the same model (config equal up to its name and
    inference-only keys, same keys and shapes)."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1] (0: the base weights, 1: the fine-tuned "
                         f"ones), got {alpha}")
    if _architecture(base["config"]) != _architecture(fine_tuned["config"]):
        raise ValueError("cannot interpolate: the two checkpoints have different model "
                         "configs; interpolate a fine-tuned run with the run it started from")
    shapes = [{k: tuple(v.shape) for k, v in w["model"].items()} for w in (base, fine_tuned)]
    if shapes[0] != shapes[1]:
        raise ValueError("cannot interpolate: the two checkpoints have different weights "
                         "(keys or shapes)")
    model = {key: torch.lerp(base["model"][key].double(), value.double(), alpha).to(value.dtype)
             if value.is_floating_point() else value
             for key, value in fine_tuned["model"].items()}
    provenance = {**fine_tuned["provenance"],
                  "interpolated_from": {"base": base["provenance"], "alpha": alpha}}
    return {**fine_tuned, "model": model, "provenance": provenance}


def _architecture(config: dict) -> dict:
    """The config keys that weights depend on."""
    return {k: v for k, v in config.items() if k not in ("name", "lgr", *INFERENCE_KEYS)}


def read_run_checkpoint(run: str | os.PathLike) -> dict:
    """The checkpoint of `run`: a run folder (its checkpoint.pth) or a checkpoint file."""
    source = Path(run)
    return read_checkpoint(source / CHECKPOINT if source.is_dir() else source)


def export_weights(run: str | os.PathLike, out: str | os.PathLike,
                   inference: dict | None = None, base: str | os.PathLike | None = None,
                   alpha: float = 0.5) -> Path:
    """Write the inference weights of `run` (a run folder or its checkpoint file) to `out`,
    interpolated with those of run `base` if given (see `interpolate_weights`), with
    `inference` settings (see `with_inference_settings`) if given."""
    weights = inference_weights(read_run_checkpoint(run))
    if base is not None:
        weights = interpolate_weights(inference_weights(read_run_checkpoint(base)), weights, alpha)
    if inference:
        weights = with_inference_settings(weights, inference)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        torch.save(weights, tmp)
    return out
