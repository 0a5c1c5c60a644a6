"""Training checkpoints: the api's checkpoint format ({'model', 'config', 'neighbor_limits'},
so `load_model(RUN_DIR/checkpoint.pth)` works) plus what exact resume needs: optimizer,
step, RNG states of torch / numpy / python, history. Written atomically."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from pipelines.atomic import atomic_path

CHECKPOINT = "checkpoint.pth"


def rng_states() -> dict:
    """The global RNG states, as tensors / plain values (loadable with weights_only)."""
    name, key, pos, has_gauss, gauss = np.random.get_state()
    version, internal, python_gauss = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": [name, torch.from_numpy(key.astype(np.int64)), pos, has_gauss, gauss],
            "python": [version, list(internal), python_gauss]}


def restore_rng_states(states: dict) -> None:
    torch.set_rng_state(states["torch"])
    name, key, pos, has_gauss, gauss = states["numpy"]
    np.random.set_state((name, key.numpy().astype(np.uint32), pos, has_gauss, gauss))
    version, internal, python_gauss = states["python"]
    random.setstate((version, tuple(internal), python_gauss))


def save_checkpoint(run_dir: Path, payload: dict) -> Path:
    path = run_dir / CHECKPOINT
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(run_dir: Path) -> dict:
    path = run_dir / CHECKPOINT
    if not path.is_file():
        raise ValueError(f"cannot resume: {path} does not exist (no checkpoint was written "
                         "yet); start the run again without --resume")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt files
        raise ValueError(f"cannot read {path}: {str(err).splitlines()[0]}") from None
