"""Inference weights from a training run: the model, its config and neighbour limits, and
where they came from (steps, data, last validation); no optimizer or RNG state, so the file
is small enough to ship inside the package and loads with `o3d_geotr.load_model(path)`."""
from __future__ import annotations

import os
from pathlib import Path

import torch

from pipelines.io_formats import atomic_path

from ..checkpoint import read_checkpoint
from .state import CHECKPOINT

PROVENANCE_KEYS = ("step", "training")


def inference_weights(checkpoint: dict) -> dict:
    """The part of a training checkpoint that inference needs, plus its provenance."""
    missing = [key for key in ("model", "config", "neighbor_limits") if key not in checkpoint]
    if missing:
        raise ValueError(f"not a training checkpoint of this project (missing {', '.join(missing)})")
    history = checkpoint.get("history", {})
    validation = history.get("validation", [])
    return {"model": checkpoint["model"], "config": checkpoint["config"],
            "neighbor_limits": list(checkpoint["neighbor_limits"]),
            "provenance": {**{k: checkpoint[k] for k in PROVENANCE_KEYS if k in checkpoint},
                           "last_validation": validation[-1] if validation else None}}


def export_weights(run: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write the inference weights of `run` (a run folder or its checkpoint file) to `out`."""
    source = Path(run)
    if source.is_dir():
        source = source / CHECKPOINT
    weights = inference_weights(read_checkpoint(source))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        torch.save(weights, tmp)
    return out
