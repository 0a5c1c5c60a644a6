"""Reading checkpoints: released reference files (`{'model': state_dict, ...}` or a bare
state_dict) and the project's own (which also carry their config and neighbour limits)."""
from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
import torch

SHOW_KEYS = 5


def read_checkpoint(weights) -> dict:
    """A checkpoint path, a state_dict, or a checkpoint dict -> {'model': state_dict, ...}."""
    if isinstance(weights, (str, os.PathLike)):
        path = os.fspath(weights)
        if not os.path.isfile(path):
            raise ValueError(f"checkpoint file not found: {path}")
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises many types for corrupt or foreign files
            raise ValueError(f"cannot read checkpoint {path}: {err.__class__.__name__}: "
                             f"{str(err).splitlines()[0] if str(err) else ''}") from None
    elif isinstance(weights, Mapping):
        data = weights
    else:
        raise ValueError(f"weights must be a checkpoint path or a state_dict, got {type(weights).__name__}")
    if not isinstance(data, Mapping):
        raise ValueError(f"checkpoint holds a {type(data).__name__}, not a dict of tensors")
    checkpoint = dict(data) if "model" in data else {"model": data}
    checkpoint["model"] = {k: torch.as_tensor(np.asarray(v)) if isinstance(v, np.ndarray) else v
                           for k, v in checkpoint["model"].items()}
    return checkpoint


def check_state_dict(model: torch.nn.Module, state_dict: Mapping, config_name: str) -> None:
    """ValueError naming the first missing, unexpected and mis-shaped keys, if any."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    given = {k: tuple(v.shape) for k, v in state_dict.items()}
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    mis_shaped = [f"{k} {given[k]} (config wants {expected[k]})"
                  for k in expected if k in given and given[k] != expected[k]]
    problems = []
    for label, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", mis_shaped)):
        if keys:
            more = f" and {len(keys) - SHOW_KEYS} more" if len(keys) > SHOW_KEYS else ""
            problems.append(f"{label}: {', '.join(keys[:SHOW_KEYS])}{more}")
    if problems:
        raise ValueError(f"checkpoint does not match the '{config_name}' model config ("
                         + "; ".join(problems) + "); pass the config the checkpoint was trained "
                         "with (3dmatch, kitti, modelnet, or a -lite variant)")
