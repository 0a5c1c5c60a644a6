"""Reconstruction settings: typed per-stage sections, read from and written to the flat JSON
keys of Open3D's reconstruction system.

The keys follow `examples/python/reconstruction_system/default_config.py` of Open3D, so a
config written for Open3D's system works here; keys this pipeline adds carry `open3d=False`
in their field metadata. Open3D keys that do not apply here (output paths, SLAC) are accepted
and ignored; any other unknown key is an error (a typo would otherwise be silently ignored).
Each field also names the stages whose results depend on it: the stages' resume keys
(`STAGE_SETTINGS`) are derived from that.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from pipelines.json_files import read_json_object

#: kiss-matcher is an optional extra (`pip install kiss-matcher`), checked before a run starts.
BACKENDS = ("geotransformer", "fpfh-ransac", "fgr", "kiss-matcher")
#: who cross-checks a fragment folder's ambiguous answers (`second_opinion`)
SECOND_OPINIONS = ("none", "fpfh-ransac", "fgr", "kiss-matcher")
# Open3D's own names for its global registration methods.
BACKEND_ALIASES = {"ransac": "fpfh-ransac"}
ICP_METHODS = ("color", "point_to_plane", "point_to_point")
ODOMETRY_INITS = ("constant_velocity", "identity")
STAGES = ("fragments", "registration", "optimization", "refinement", "frames", "scene",
          "preview")


def setting(default: Any, check: str | tuple[str, ...], stages: tuple[str, ...] = (),
            open3d: bool = True) -> Any:
    """A settings field: its default, its rule (`_check_value`), the stages it affects, and
    whether Open3D's reconstruction system has the key too."""
    return field(default=default, metadata={"check": check, "stages": stages, "open3d": open3d})


def _check_value(key: str, value: Any, check: str | tuple[str, ...]) -> None:
    """ValueError naming `key` unless `value` obeys `check`: a tuple of allowed values, or
    positive / non-negative / unit ([0, 1]) numbers, positive integers, integers, booleans,
    strings, a depth in metres or "auto"."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    integer = isinstance(value, int) and not isinstance(value, bool)
    rules = {"positive": (number and value > 0, "a positive number"),
             "non_negative": (number and value >= 0, "a number >= 0 (0 turns it off)"),
             "unit": (number and 0 <= value <= 1, "a number in [0, 1]"),
             "positive_int": (integer and value > 0, "a positive integer"),
             "int": (integer, "an integer"),
             "bool": (isinstance(value, bool), "true or false"),
             "path": (isinstance(value, str), "a string (a file path, or \"\" for the default)"),
             "depth": (value == "auto" or (number and value > 0),
                       "a positive number of metres or \"auto\"")}
    if isinstance(check, tuple):
        if value not in check:
            raise ValueError(f"{key} {value!r} is not one of {list(check)}")
        return
    ok, what = rules[check]
    if not ok:
        raise ValueError(f"config key {key!r} must be {what}, got {value!r}")


class _Section:
    """Checks every field of a settings section when it is made."""

    def __post_init__(self) -> None:
        for item in dataclasses.fields(self):
            _check_value(item.name, getattr(self, item.name), item.metadata["check"])


@dataclass(frozen=True)
class InputSettings(_Section):
    """RGB-D input: intrinsics, depth units and the depth range used."""
    path_intrinsic: str = setting("", "path")   # "" -> <input>/camera_intrinsic.json or default
    depth_scale: float = setting(1000.0, "positive", ("fragments", "scene"))  # units per metre
    depth_min: float = setting(0.3, "non_negative", ("fragments", "frames"))  # metres
    # metres; "auto": where 80 % of the sequence's depth lies, within [3, 4] m (depth_range.py)
    depth_max: float | str = setting("auto", "depth", ("fragments", "frames", "scene"),
                                     open3d=False)
    frame_rate: float = setting(30.0, "positive", ("scene",), open3d=False)  # Hz, TUM stamps

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.depth_max != "auto" and self.depth_min >= self.depth_max:
            raise ValueError(f"depth_min {self.depth_min!r} must be a number >= 0 and below "
                             f"depth_max {self.depth_max!r}")


@dataclass(frozen=True)
class OdometrySettings(_Section):
    """Frame-to-frame RGB-D odometry, checked by depth ICP, and its degenerate directions."""
    depth_diff_max: float = setting(0.07, "positive", ("fragments", "frames"))  # metres
    # start of consecutive-frame odometry: the previous pair's checked motion (also the prior
    # kept in degenerate directions), or "identity" (Open3D)
    odometry_init: str = setting("constant_velocity", ODOMETRY_INITS, ("fragments", "frames"),
                                 open3d=False)
    # depth ICP replaces RGB-D odometry that disagrees with it by more (metres at 1 m) unless
    # colour prefers the odometry; 0: off
    odometry_icp_max_deviation: float = setting(0.02, "non_negative", ("fragments", "frames"),
                                                open3d=False)
    # motion directions whose point-to-plane information per point is lower (mean squared
    # residual per metre / radian of motion) are taken from the initial motion where 2 or more
    # are, keyframe loop closures with 2 or more are dropped (plain walls), and every odometry
    # edge keeps a share of its information along them; 0: off
    odometry_degenerate_eigenvalue: float = setting(0.005, "non_negative",
                                                    ("fragments", "frames"), open3d=False)
    # that share (degeneracy.py), in (0, 1]; 1 keeps Open3D's information
    odometry_weak_information_share: float = setting(0.01, "unit", ("fragments", "frames"),
                                                     open3d=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.odometry_weak_information_share <= 0:
            raise ValueError("config key 'odometry_weak_information_share' must lie in (0, 1], "
                             f"got {self.odometry_weak_information_share!r}")


@dataclass(frozen=True)
class FragmentSettings(_Section):
    """Fragments: how many frames each, keyframe loop closures, the TSDF they are fused in."""
    n_frames_per_fragment: int = setting(100, "positive_int", ("fragments",))
    n_keyframes_per_n_frame: int = setting(5, "positive_int", ("fragments",))
    tsdf_cubic_size: float = setting(3.0, "positive", ("fragments", "scene"))  # voxel: / 512
    sdf_trunc: float = setting(0.04, "positive", ("fragments", "scene"))       # metres
    # initial TSDF voxel-block capacity; grows as needed (Open3D's 40000 preallocates 3.3 GB)
    block_count: int = setting(2000, "positive_int", ("fragments", "scene"))
    preference_loop_closure_odometry: float = setting(0.1, "positive", ("fragments",))
    # fragments made in parallel worker processes, one per core (the files are the same)
    python_multi_threading: bool = setting(True, "bool")


@dataclass(frozen=True)
class RegistrationSettings(_Section):
    """Pairwise fragment registration: the back-end, its voxel, budget and seed."""
    voxel_size: float = setting(0.05, "positive",                   # registration / ICP, metres
                                ("registration", "optimization", "refinement", "frames"))
    global_registration: str = setting("geotransformer", BACKENDS, ("registration",))
    # "" -> the package's default model
    geotransformer_weights: str = setting("", "path", ("registration",), open3d=False)
    # GeoTransformer network passes per pair at most, over rotated copies of the source (1:
    # the paper's single pass; more for fragments in arbitrary frames; the model's
    # orientation_stop ends them at an answer that puts enough of the source on the target)
    geotransformer_orientations: int = setting(1, "positive_int", ("registration",), open3d=False)
    # the weak-edge rule (registration.py); Open3D's fixed 0.3
    min_overlap_ratio: float = setting(0.3, "unit", ("registration", "refinement"), open3d=False)
    # a back-end answer whose own ambiguity (GeoTransformer: the best distinct rival's share
    # of the source on the target over the answer's) exceeds this is not an edge
    max_ambiguity: float = setting(0.6, "unit", ("registration",), open3d=False)
    # nor is one whose aligned overlap pins some motion direction less than this (the
    # smallest eigenvalue of the point-to-plane information per correspondence: fragments
    # that meet only on a plane can slide along it); 0: off
    min_weakest_direction: float = setting(0.0005, "non_negative", ("registration",), open3d=False)
    # fragment folders: a fragment outside the consensus placement joins where an answer the
    # bridge rule left undecided and another open answer agree on where it lies
    # (consistency.loop_placed_fragments); false: such a fragment is named not placed
    loop_placement: bool = setting(True, "bool", ("registration",), open3d=False)
    # fragment folders: another back-end asked too where the back-end's answer is ambiguous;
    # where the two agree, the answer is an edge (registration.second_opinion_verdict)
    second_opinion: str = setting("none", SECOND_OPINIONS, ("registration",), open3d=False)
    # FPFH + RANSAC budget (Open3D tutorial values)
    ransac_max_iteration: int = setting(100000, "positive_int", ("registration",), open3d=False)
    ransac_confidence: float = setting(0.999, "unit", ("registration",), open3d=False)
    seed: int = setting(0, "int", ("registration",), open3d=False)


@dataclass(frozen=True)
class OptimizationSettings(_Section):
    """The global pose graph optimisation with line processes (Choi et al. 2015)."""
    preference_loop_closure_registration: float = setting(5.0, "positive",
                                                          ("optimization", "refinement"))
    # Open3D's line-process prune default
    edge_prune_threshold: float = setting(0.25, "unit",
                                          ("fragments", "optimization", "refinement"))


@dataclass(frozen=True)
class RefinementSettings(_Section):
    """ICP refinement of the kept edges after the first optimisation."""
    # falls back to point_to_plane for fragments without colour
    icp_method: str = setting("color", ICP_METHODS, ("registration", "refinement"))
    # refinement also registers, by ICP, pairs that overlap by min_overlap_ratio under the
    # optimised poses (refinement.py); off by default (docs/design.md)
    discover_loop_closures: bool = setting(False, "bool", ("refinement",), open3d=False)
    # fragment folders: a last pass registers, by ICP from the refined placement, every pair
    # of placed fragments that overlaps by min_overlap_ratio there, and optimises again, so
    # that the result does not depend on which edges the back-end found (refinement.py)
    refine_from_placement: bool = setting(True, "bool", ("refinement",), open3d=False)


@dataclass(frozen=True)
class FrameLevelSettings(_Section):
    """RGB-D input: a last, frame-level pose graph in which fragments bend where the
    fragment edges say so (`frame_level/`)."""
    frame_level_optimization: bool = setting(True, "bool", ("scene",), open3d=False)


@dataclass(frozen=True)
class OutputSettings(_Section):
    """What the run writes beyond the scene: scene/preview.png, an offscreen render (a few
    seconds per run; off for batch runs that do not look at it)."""
    render_preview: bool = setting(True, "bool", open3d=False)


SECTIONS = {"input": InputSettings, "odometry": OdometrySettings, "fragments": FragmentSettings,
            "registration": RegistrationSettings, "optimization": OptimizationSettings,
            "refinement": RefinementSettings, "frames": FrameLevelSettings,
            "output": OutputSettings}


@dataclass(frozen=True)
class ReconstructionConfig:
    """All settings of one `reconstruct` run, one section per concern."""
    input: InputSettings = InputSettings()
    odometry: OdometrySettings = OdometrySettings()
    fragments: FragmentSettings = FragmentSettings()
    registration: RegistrationSettings = RegistrationSettings()
    optimization: OptimizationSettings = OptimizationSettings()
    refinement: RefinementSettings = RefinementSettings()
    frames: FrameLevelSettings = FrameLevelSettings()
    output: OutputSettings = OutputSettings()

    @classmethod
    def from_open3d(cls, keys: Mapping[str, Any]) -> "ReconstructionConfig":
        """From flat Open3D-style keys (defaults for the missing ones); ValueError naming an
        unknown or bad key. Open3D keys with no meaning here are ignored."""
        ignored = unused_open3d_keys(keys)
        unknown = sorted(set(keys) - set(KEY_SECTIONS) - set(ignored))
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; known keys: "
                             f"{sorted(KEY_SECTIONS)}")
        values = {k: v for k, v in keys.items() if k not in ignored}
        backend = values.get("global_registration")
        values.update({"global_registration": BACKEND_ALIASES.get(backend, backend)}
                      if backend is not None else {})
        return cls(**{name: section(**{k: v for k, v in values.items()
                                       if KEY_SECTIONS[k] == name})
                      for name, section in SECTIONS.items()})

    def to_open3d(self) -> dict[str, Any]:
        """The flat Open3D-style keys of every setting (what `from_open3d` reads back)."""
        return {k: v for name in SECTIONS for k, v in
                dataclasses.asdict(getattr(self, name)).items()}

    def replace(self, **keys: Any) -> "ReconstructionConfig":
        """A copy with some flat keys changed (checked like the rest)."""
        return ReconstructionConfig.from_open3d({**self.to_open3d(), **keys})


#: which section holds each flat key
KEY_SECTIONS = {item.name: name for name, section in SECTIONS.items()
                for item in dataclasses.fields(section)}
#: the keys each stage's result depends on (its resume key hashes them)
STAGE_SETTINGS = {stage: tuple(item.name for section in SECTIONS.values()
                               for item in dataclasses.fields(section)
                               if stage in item.metadata["stages"]) for stage in STAGES}
#: the defaults as flat keys
DEFAULT_CONFIG: dict[str, Any] = ReconstructionConfig().to_open3d()

# Open3D reconstruction-system keys with no meaning here: the out-folder layout is fixed and
# SLAC is not part of this pipeline.
OPEN3D_UNUSED_KEYS = frozenset({
    "name", "path_dataset", "depth_map_type", "debug_mode",
    "max_iterations", "distance_threshold", "fitness_threshold", "regularizer_weight", "method",
    "device", "save_output_as"})
OPEN3D_UNUSED_PREFIXES = ("template_", "folder_", "subfolder_")


def unused_open3d_keys(config: Mapping[str, Any]) -> list[str]:
    """The keys of `config` that Open3D's system knows and this pipeline ignores."""
    return sorted(k for k in config
                  if k in OPEN3D_UNUSED_KEYS or k.startswith(OPEN3D_UNUSED_PREFIXES))


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The flat keys of a JSON config file (not yet checked)."""
    return read_json_object(path, "config file")


def load_config(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> ReconstructionConfig:
    """Defaults, then the JSON file at `path`, then `overrides` (CLI flags; None values skipped)."""
    keys = read_config_file(path) if path is not None else {}
    keys.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return ReconstructionConfig.from_open3d(keys)
