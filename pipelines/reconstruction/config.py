"""Reconstruction settings: Open3D reconstruction-system JSON keys, stated defaults, overrides.

The keys follow `examples/python/reconstruction_system/default_config.py` of Open3D so that a
config written for Open3D's system works here; keys this pipeline adds are marked (new).
Open3D keys that do not apply here (output paths, SLAC) are accepted and ignored;
any other unknown key is an error (a typo would otherwise be silently ignored).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

#: kiss-matcher is an optional extra (`pip install kiss-matcher`), checked before a run starts.
BACKENDS = ("geotransformer", "fpfh-ransac", "fgr", "kiss-matcher")
# Open3D's own names for its global registration methods.
BACKEND_ALIASES = {"ransac": "fpfh-ransac"}
ICP_METHODS = ("color", "point_to_plane", "point_to_point")
ODOMETRY_INITS = ("constant_velocity", "identity")

DEFAULT_CONFIG: dict[str, Any] = {
    # RGB-D input
    "path_intrinsic": "",             # "" -> <input>/camera_intrinsic.json, else PrimeSense default
    "depth_scale": 1000.0,            # depth units per metre (1000: millimetre PNGs)
    "depth_min": 0.3,                 # metres
    "depth_max": "auto",              # metres; deeper pixels are ignored. "auto" (new
                                      # default): the depth under which 80 % of the
                                      # sequence's depth lies, within [3, 4] m (Open3D: 3.0;
                                      # depth_range.py)
    "depth_diff_max": 0.07,           # odometry correspondence depth gap, metres
    "odometry_init": "constant_velocity",  # (new) start of consecutive-frame odometry: the
                                      # previous pair's checked motion (also the prior kept
                                      # in degenerate directions), or "identity" (Open3D)
    "odometry_icp_max_deviation": 0.02,  # (new) depth ICP replaces RGB-D odometry that
                                      # disagrees with it by more (metres at 1 m) unless
                                      # colour prefers the odometry; 0: off
    "odometry_degenerate_eigenvalue": 0.005,  # (new) motion directions whose point-to-plane
                                      # information per point is lower (mean squared residual
                                      # per metre / radian of motion) are taken from the
                                      # initial motion between consecutive frames where 2
                                      # or more are, keyframe loop closures with 2 or more
                                      # are dropped (plain walls), and every odometry edge
                                      # keeps a share of its information along them; 0: off
    "odometry_weak_information_share": 0.01,  # (new) that share (degeneracy.py), in (0, 1];
                                      # 1 keeps Open3D's information
    "frame_rate": 30.0,               # (new) Hz, for TUM timestamps (frame index / rate)
    # Stage 1: fragments
    "n_frames_per_fragment": 100,
    "n_keyframes_per_n_frame": 5,     # keyframe loop closures inside a fragment
    "tsdf_cubic_size": 3.0,           # TSDF voxel = tsdf_cubic_size / 512 (Open3D)
    "sdf_trunc": 0.04,                # TSDF truncation distance, metres
    "block_count": 2000,              # initial TSDF voxel-block capacity; grows as needed
                                      # (Open3D's 40000 preallocates 3.3 GB on the CPU)
    "preference_loop_closure_odometry": 0.1,
    "python_multi_threading": True,   # fragments made in parallel worker processes, one per
                                      # core (Open3D's key; the files are the same either way)
    # Stage 2: fragment registration
    "voxel_size": 0.05,               # registration / ICP voxel, metres
    "global_registration": "geotransformer",
    "geotransformer_weights": "",     # (new) "" -> the package's default model
    "min_overlap_ratio": 0.3,         # (new name; Open3D's fixed 0.3) weak-edge rule, registration.py
    "ransac_max_iteration": 100000,   # (new) FPFH+RANSAC budget (Open3D tutorial value)
    "ransac_confidence": 0.999,       # (new)
    # Stage 3: global optimisation and refinement
    "preference_loop_closure_registration": 5.0,
    "edge_prune_threshold": 0.25,     # (new name; Open3D's line-process prune default)
    "icp_method": "color",            # falls back to point_to_plane for fragments without colour
    "discover_loop_closures": False,  # (new) refinement also registers, by ICP, pairs that
                                      # overlap by min_overlap_ratio under the optimised
                                      # poses (refinement.py); off: made most held-out
                                      # runs worse (BENCHMARKS.md, session 15)
    "frame_level_optimization": True,  # (new) RGB-D input: a last, frame-level pose graph
                                      # lets fragments bend where the fragment edges say so
                                      # (frame_graph.py; BENCHMARKS.md, session 18)
    # Determinism
    "seed": 0,                        # (new)
}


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


def _check_positive(config: Mapping[str, Any], keys: tuple[str, ...]) -> None:
    for key in keys:
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
            raise ValueError(f"config key {key!r} must be a positive number, got {value!r}")


def validate_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """A normalised copy of `config` (aliases resolved); ValueError naming a bad key."""
    ignored = unused_open3d_keys(config)
    unknown = sorted(set(config) - set(DEFAULT_CONFIG) - set(ignored))
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown}; known keys: {sorted(DEFAULT_CONFIG)}")
    merged = {**DEFAULT_CONFIG, **{k: v for k, v in config.items() if k not in ignored}}
    backend = BACKEND_ALIASES.get(merged["global_registration"], merged["global_registration"])
    if backend not in BACKENDS:
        raise ValueError(f"global_registration {merged['global_registration']!r} is not one of "
                         f"{list(BACKENDS)}")
    merged["global_registration"] = backend
    if not isinstance(merged["path_intrinsic"], str) or not isinstance(
            merged["geotransformer_weights"], str):
        raise ValueError("config keys 'path_intrinsic' and 'geotransformer_weights' must be "
                         "strings (file paths, or \"\" for the default)")
    for key, allowed in (("icp_method", ICP_METHODS), ("odometry_init", ODOMETRY_INITS)):
        if merged[key] not in allowed:
            raise ValueError(f"{key} {merged[key]!r} is not one of {list(allowed)}")
    depth_max = merged["depth_max"]   # "auto": depth_range.py chooses it per sequence
    if depth_max != "auto" and (isinstance(depth_max, bool) or not isinstance(
            depth_max, (int, float)) or depth_max <= 0):
        raise ValueError(f"config key 'depth_max' must be a positive number of metres or "
                         f"\"auto\", got {depth_max!r}")
    _check_positive(merged, ("depth_scale", "depth_diff_max", "frame_rate",
                             "n_frames_per_fragment", "n_keyframes_per_n_frame",
                             "tsdf_cubic_size", "sdf_trunc", "block_count", "voxel_size",
                             "ransac_max_iteration",
                             "preference_loop_closure_odometry",
                             "preference_loop_closure_registration",
                             "odometry_weak_information_share"))
    for key, what in (("odometry_icp_max_deviation", "the depth ICP check"),
                      ("odometry_degenerate_eigenvalue", "the degenerate-direction fallback")):
        value = merged[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
            raise ValueError(f"{key} must be >= 0 (0 turns {what} off), got {value!r}")
    for key in ("n_frames_per_fragment", "n_keyframes_per_n_frame", "block_count",
                "ransac_max_iteration", "seed"):
        if isinstance(merged[key], bool) or not isinstance(merged[key], int):
            raise ValueError(f"config key {key!r} must be an integer, got {merged[key]!r}")
    for key in ("discover_loop_closures", "frame_level_optimization", "python_multi_threading"):
        if not isinstance(merged[key], bool):
            raise ValueError(f"config key {key!r} must be true or false, got {merged[key]!r}")
    depth_min = merged["depth_min"]
    if not (isinstance(depth_min, (int, float)) and 0 <= depth_min
            and (depth_max == "auto" or depth_min < depth_max)):
        raise ValueError(f"depth_min {depth_min!r} must be a number >= 0 and below depth_max "
                         f"{depth_max!r}")
    for key in ("min_overlap_ratio", "edge_prune_threshold", "ransac_confidence",
                "odometry_weak_information_share"):
        if not 0 <= merged[key] <= 1:
            raise ValueError(f"config key {key!r} must lie in [0, 1], got {merged[key]!r}")
    return merged


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The settings object of a JSON config file (not yet validated)."""
    path = Path(path)
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"config file {path} does not exist") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"config file {path} is not valid JSON: {error}") from None
    if not isinstance(config, dict):
        raise ValueError(f"config file {path} must hold a JSON object of settings")
    return config


def load_config(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Defaults, then the JSON file at `path`, then `overrides` (CLI flags; None values skipped)."""
    config = read_config_file(path) if path is not None else {}
    config.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return validate_config(config)
