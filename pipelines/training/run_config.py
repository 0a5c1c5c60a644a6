"""What a training run is: the model config, the training settings, the data; saved as
RUN_DIR/config.json so a run folder says how it was made and `--resume` can check it."""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

from o3d_geotr.config import GeoTransformerConfig, config_from_dict, get_config
from pipelines.json_files import read_json_object

from .augmentation import AugmentConfig
from .losses import LossConfig


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 40000
    learning_rate: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95           # learning rate x lr_decay every decay_steps (paper: per epoch)
    decay_steps: int = 1000
    grad_clip_norm: float = 10.0     # max gradient L2 norm
    num_targets: int = 128           # N_g sampled gt superpoint pairs per training pair
    checkpoint_every: int = 50       # steps
    val_every: int = 500             # steps (0: never)
    val_pairs: int = 32              # held-out pairs per validation
    seed: int = 0
    min_overlap: float = 0.1         # training pairs: min_overlap < overlap <= max_overlap
    max_overlap: float = 1.0
    input_voxel_size: float | None = None   # voxelise clouds at load (None: as stored)
    ema_decay: float = 0.0           # > 0: also keep an exponential moving average of the weights
    augment: AugmentConfig = AugmentConfig()
    loss: LossConfig = LossConfig()

    def __post_init__(self) -> None:
        for name in ("steps", "decay_steps", "num_targets", "checkpoint_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.val_every < 0 or self.val_pairs < 0:
            raise ValueError("val_every and val_pairs must be >= 0")
        if not (self.learning_rate > 0 and 0 < self.lr_decay <= 1 and self.grad_clip_norm > 0):
            raise ValueError("learning_rate and grad_clip_norm must be positive, 0 < lr_decay <= 1")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1) (0: no moving average; 0.999 averages "
                             f"over about the last 1000 steps), got {self.ema_decay}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


def _settings(cls, data: dict, what: str, **nested):
    """`cls(**data)` with nested dataclass fields built from dicts; unknown keys are an error."""
    if not isinstance(data, dict):
        raise ValueError(f"{what} must be a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"unknown {what}: {', '.join(unknown)}")
    values = {**data, **{key: _settings(sub, data.get(key, {}), f"{what} '{key}' keys")
                         for key, sub in nested.items()}}
    try:
        return cls(**values)
    except TypeError as err:
        raise ValueError(f"bad {what}: {err}") from None


def train_config_from_dict(data: dict) -> TrainConfig:
    """Inverse of `TrainConfig.to_dict` (missing keys take their defaults)."""
    return _settings(TrainConfig, data, "training settings", augment=AugmentConfig, loss=LossConfig)


def check_model_config(cfg: GeoTransformerConfig) -> GeoTransformerConfig:
    """Errors a model would only raise deep inside its first forward pass."""
    expected = cfg.init_dim * 2 ** cfg.num_stages
    if cfg.transformer_input_dim != expected:
        raise ValueError(f"transformer_input_dim must be init_dim * 2^num_stages = {expected} "
                         f"(the backbone's coarsest width), got {cfg.transformer_input_dim}")
    if (cfg.init_dim // 2) % cfg.group_norm:   # the first residual block's bottleneck width
        raise ValueError(f"init_dim / 2 ({cfg.init_dim // 2}) must be a multiple of group_norm "
                         f"({cfg.group_norm}); lower group_norm or raise init_dim")
    if cfg.hidden_dim % cfg.num_heads:
        raise ValueError(f"hidden_dim ({cfg.hidden_dim}) must be a multiple of num_heads ({cfg.num_heads})")
    return cfg


def resolve_config(spec: str | os.PathLike) -> tuple[GeoTransformerConfig, dict]:
    """`--config`: a named config (3dmatch, 3dmatch-lite, ...) or a JSON file holding either a
    model config (`GeoTransformerConfig.to_dict()`, or {"base": NAME, ...overrides}) or a run
    config {"model": ..., "training": {...}}. Returns (model config, training settings dict)."""
    path = Path(spec)
    if not (str(spec).endswith(".json") or path.is_file()):
        return check_model_config(get_config(str(spec))), {}
    data = read_json_object(path, "config file")
    training = data.get("training", {}) if "model" in data else {}
    model = data["model"] if "model" in data else data
    if isinstance(model, str):
        model = {"base": model}
    if "base" in model:
        overrides = {k: v for k, v in model.items() if k != "base"}
        base = get_config(model["base"]).to_dict()
        model = {**base, **overrides, "name": overrides.get("name", base["name"])}
    return check_model_config(config_from_dict(model)), training
