"""Model configurations: the reference's `3dmatch`, `kitti` and `modelnet` set-ups.

The architecture fields decide the state_dict layout (tests check it equals the released
checkpoints' manifests); the others are the reference's inference settings.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .registration.lgr import LGRConfig

SELF_CROSS_x3 = ("self", "cross", "self", "cross", "self", "cross")


@dataclass(frozen=True)
class GeoTransformerConfig:
    name: str
    # Backbone (KPConv-FPN).
    num_stages: int
    voxel_size: float               # stage-0 voxel; stage i uses voxel_size * 2^i
    base_radius: float              # KPConv radius / voxel_size
    base_sigma: float               # KPConv influence / voxel_size
    init_dim: int = 64
    kernel_size: int = 15
    group_norm: int = 32
    backbone_output_dim: int = 256
    fine_stage: int = 1             # stage of the fine (point matching) level, 0-based
    neighbor_limits: tuple[int, ...] | None = None   # None: calibrate on the data
    # Geometric transformer.
    transformer_input_dim: int = 1024
    hidden_dim: int = 256
    output_dim: int = 256
    num_heads: int = 4
    blocks: tuple[str, ...] = SELF_CROSS_x3
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: str = "max"
    lite: bool = False              # shared geometric self-attention (paper sec. 3.2)
    # Matching.
    num_points_in_patch: int = 64
    matching_radius: float = 0.05   # ground-truth point matching radius (training, metrics)
    num_correspondences: int = 256
    dual_normalization: bool = True
    num_sinkhorn_iterations: int = 100
    lgr: LGRConfig = field(default_factory=LGRConfig)
    # Inference: network passes over rotated copies of the source (registration.orientations).
    orientations: int = 1           # 1: the paper's single pass
    # Passes stop once an answer puts this share of the source within one voxel of the
    # target (0: every pass runs).
    orientation_stop: float = 0.0
    # Inference budgets per cloud (`inputs.fit_budgets`): beyond max_points the network sees a
    # seeded sample; beyond max_superpoints (its coarsest level: attention is quadratic in
    # them) it sees the pair at a coarser voxel. None: no limit.
    max_points: int | None = 30000
    max_superpoints: int | None = 1000
    # Largest scene the model was trained on (bounding-box diagonal, metres): wider clouds get
    # a notice naming a better-suited model or back-end.
    training_extent_m: float = 20.0

    @property
    def init_radius(self) -> float:
        return self.base_radius * self.voxel_size

    @property
    def init_sigma(self) -> float:
        return self.base_sigma * self.voxel_size

    def replace(self, **changes) -> "GeoTransformerConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-JSON form, saved inside the project's checkpoints and run folders."""
        return dataclasses.asdict(self)


def config_from_dict(data: dict) -> GeoTransformerConfig:
    """Inverse of `GeoTransformerConfig.to_dict` (unknown keys are an error)."""
    data = dict(data)
    known = {f.name for f in dataclasses.fields(GeoTransformerConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown model config keys: {', '.join(unknown)}")
    lgr = dict(data.get("lgr", {}))
    unknown_lgr = sorted(set(lgr) - {f.name for f in dataclasses.fields(LGRConfig)})
    if unknown_lgr:
        raise ValueError(f"unknown lgr config keys: {', '.join(unknown_lgr)}")
    data["lgr"] = LGRConfig(**lgr)
    for key in ("neighbor_limits", "blocks"):
        if data.get(key) is not None:
            data[key] = tuple(data[key])
    return GeoTransformerConfig(**data)


CONFIGS: dict[str, GeoTransformerConfig] = {
    "3dmatch": GeoTransformerConfig(
        name="3dmatch", num_stages=4, voxel_size=0.025, base_radius=2.5, base_sigma=2.0,
        neighbor_limits=(38, 36, 36, 38), transformer_input_dim=1024, hidden_dim=256,
        sigma_d=0.2, num_points_in_patch=64, matching_radius=0.05, num_correspondences=256,
        lgr=LGRConfig(k=3, acceptance_radius=0.1)),
    "kitti": GeoTransformerConfig(
        name="kitti", num_stages=5, voxel_size=0.3, base_radius=4.25, base_sigma=2.0,
        transformer_input_dim=2048, hidden_dim=128, sigma_d=4.8, num_points_in_patch=128,
        matching_radius=0.6, num_correspondences=256, lgr=LGRConfig(k=2, acceptance_radius=1.0),
        training_extent_m=160.0),     # Velodyne scans, ~80 m range
    "modelnet": GeoTransformerConfig(
        name="modelnet", num_stages=3, voxel_size=0.05, base_radius=2.5, base_sigma=2.0,
        fine_stage=0, transformer_input_dim=512, hidden_dim=256, sigma_d=0.2,
        num_points_in_patch=128, matching_radius=0.05, num_correspondences=128,
        lgr=LGRConfig(k=3, acceptance_radius=0.1), training_extent_m=4.0),   # objects in the unit sphere
}


def get_config(config: str | GeoTransformerConfig) -> GeoTransformerConfig:
    """A named configuration (`3dmatch`, `kitti`, `modelnet`, or `<name>-lite`) or a config object."""
    if isinstance(config, GeoTransformerConfig):
        return config
    name = str(config).lower()
    lite = name.endswith("-lite")
    base = name[: -len("-lite")] if lite else name
    if base not in CONFIGS:
        raise ValueError(f"unknown model config {config!r}; choose one of "
                         f"{', '.join(CONFIGS)} (append '-lite' for the shared-attention variant)")
    cfg = CONFIGS[base]
    return cfg.replace(name=name, lite=True) if lite else cfg
