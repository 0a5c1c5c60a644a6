"""Generate synthetic RGB-D scans with ground truth: one scene, or a dataset of scenes.

Layout of a dataset folder OUT:

    OUT/synth_config.json                 seed, settings, scene names (for --resume)
    OUT/<scene>/color/000000.png ...      8-bit RGB            (Open3D reconstruction system
    OUT/<scene>/depth/000000.png ...      uint16 millimetres    reads this folder as is)
    OUT/<scene>/camera_intrinsic.json     Open3D PinholeCameraIntrinsic JSON
    OUT/<scene>/trajectory.log            ground-truth camera-to-world poses, Redwood .log
    OUT/<scene>/mesh.ply                  ground-truth scene mesh (vertex colours)
    OUT/<scene>/scene.json                what the scene contains, settings, pair counts
    OUT/<scene>/fragments/cloud_bin_<i>.ply        3DMatch fragments (2.5 cm, own frame)
    OUT/<scene>/fragments/fragment_poses.log       fragment-to-world poses, Redwood .log
    OUT/<scene>/fragments/{gt.log,gt.info}         pairs with overlap > 10 %
    OUT/<scene>/fragments/gt_overlap.log           overlap of every pair
    OUT/3DMatch/<scene>/{gt.log,gt.info,gt_overlap.log}     pairs with overlap > 30 %
    OUT/3DLoMatch/<scene>/{gt.log,gt.info,gt_overlap.log}   pairs with 10 % < overlap <= 30 %

A scene is built in a hidden `.<scene>.partial` folder and renamed when complete, so a
scene folder that exists is whole; an interrupted dataset run continues with `resume=True`.
Everything is a function of (seed, scene index, settings): same inputs, same bytes.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..atomic import atomic_write_text
from ..io_formats import (FragmentPairs, read_gt_info, read_gt_log, read_overlap_log,
                          write_camera_intrinsic_json, write_camera_poses_log)
from .config import SynthConfig
from .fragments import FragmentFusion, pair_ground_truth
from .meshes import load_library
from .noise import noisy_color, noisy_depth
from .render import Renderer
from .scene import build_scene, layout_kind_for
from .trajectory import make_trajectory
from .writers import (color_to_uint8, depth_to_millimetres, write_fragment, write_frame,
                      write_mesh, write_pair_files)

GENERATOR_VERSION = 1
MANIFEST = "synth_config.json"
SCENE_INFO = "scene.json"
MATCH_DIR, LOMATCH_DIR = "3DMatch", "3DLoMatch"


@dataclass(frozen=True)
class SceneResult:
    name: str
    path: Path
    layout: str
    num_fragments: int
    pairs_3dmatch: int
    pairs_3dlomatch: int


def scene_name(index: int, seed: int) -> str:
    return f"synth-{index:03d}-{layout_kind_for(index, seed)}"


def _rng(seed: int, index: int, *stream: int) -> np.random.Generator:
    """Independent random stream per (seed, scene, purpose[, frame])."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, *stream)))


def _check_seed(seed: int) -> None:
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")


def _is_nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def _render_scene(folder: Path, name: str, seed: int, index: int, config: SynthConfig,
                  progress: bool) -> dict:
    """Write every file of one scene into `folder`; returns the scene.json content."""
    kind = layout_kind_for(index, seed)
    meshes = None if config.object_meshes is None else load_library(config.object_meshes)
    scene = build_scene(_rng(seed, index, 0), kind, meshes)
    intrinsic = config.intrinsic_matrix
    renderer = Renderer(scene.mesh, scene.light, intrinsic, config.width, config.height)
    poses = make_trajectory(scene, renderer, config.frames, config.fps, _rng(seed, index, 1))
    write_camera_intrinsic_json(folder / "camera_intrinsic.json", config.width, config.height,
                                intrinsic[0, 0], intrinsic[1, 1], intrinsic[0, 2],
                                intrinsic[1, 2])
    write_camera_poses_log(folder / "trajectory.log", poses)
    write_mesh(folder / "mesh.ply", scene.mesh)

    per_fragment, count = config.frames_per_fragment, config.num_fragments
    fragments, fusion = [], None
    frames = tqdm(range(config.frames), desc=name, unit="frame",
                  disable=None if progress else True, leave=False)  # None: only on a tty
    for k in frames:
        frame = renderer.render(poses[k])
        if config.noise:
            noise_rng = _rng(seed, index, 2, k)
            depth = noisy_depth(frame.depth, frame.incidence, noise_rng, config.depth_min,
                                config.depth_max, config.sensor)
            color = noisy_color(frame.color, noise_rng)
        else:
            depth, color = frame.depth, frame.color
        depth_mm, color8 = depth_to_millimetres(depth), color_to_uint8(color)
        write_frame(folder, k, color8, depth_mm)
        fragment_index, offset = divmod(k, per_fragment)
        if fragment_index >= count:
            continue
        if offset == 0:
            fusion = FragmentFusion(intrinsic, config.tsdf_voxel_size, config.fusion_depth_max)
            first = poses[k]
        fusion.integrate(depth_mm, color8, np.linalg.inv(first) @ poses[k])
        if offset == per_fragment - 1:
            fragments.append(fusion.extract(config.fragment_voxel_size))
            write_fragment(folder / "fragments" / f"cloud_bin_{fragment_index}.ply",
                           fragments[-1])

    first_poses = [poses[f * per_fragment] for f in range(count)]
    truths = pair_ground_truth(fragments, first_poses, config.overlap_radius)
    transforms = FragmentPairs(count, {p: t.transformation for p, t in truths.items()})
    infos = FragmentPairs(count, {p: t.information for p, t in truths.items()})
    overlaps = {p: t.overlap for p, t in truths.items()}
    write_pair_files(folder / "fragments", transforms, infos, overlaps, config.lomatch_overlap)
    write_camera_poses_log(folder / "fragments" / "fragment_poses.log", np.array(first_poses))
    rounded = [round(v, 4) for v in overlaps.values()]
    info = {
        "name": name,
        "index": index, "seed": seed, "generator_version": GENERATOR_VERSION,
        "config": config.to_dict(), "scene": scene.summary(),
        "num_fragments": count,
        "fragment_points": [int(len(f.points)) for f in fragments],
        "pairs_3dmatch": sum(v > config.match_overlap for v in rounded),
        "pairs_3dlomatch": sum(config.lomatch_overlap < v <= config.match_overlap
                               for v in rounded),
    }
    atomic_write_text(folder / SCENE_INFO, json.dumps(info, indent=1) + "\n")
    return info


def _result(folder: Path, info: dict) -> SceneResult:
    return SceneResult(folder.name, folder, info["scene"]["layout"], info["num_fragments"],
                       info["pairs_3dmatch"], info["pairs_3dlomatch"])


def generate_scene(out_dir: str | os.PathLike, seed: int = 0,
                   config: SynthConfig = SynthConfig(), index: int = 0,
                   overwrite: bool = False, progress: bool = False) -> SceneResult:
    """Render one scene (number `index` of the dataset with `seed`) into `out_dir`.

    Refuses a non-empty `out_dir` unless `overwrite`. The folder appears only when complete.
    """
    _check_seed(seed)
    if not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f"index must be a non-negative integer, got {index!r}")
    out_dir = Path(out_dir)
    if _is_nonempty_dir(out_dir) and not overwrite:
        raise ValueError(f"{out_dir} exists and is not empty; pass overwrite=True "
                         "(--overwrite) to replace it")
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} exists and is not a folder")
    partial = out_dir.parent / f".{out_dir.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    try:
        info = _render_scene(partial, out_dir.name, seed, index, config, progress)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(partial, out_dir)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return _result(out_dir, info)


def write_benchmark_splits(out_dir: Path, name: str, config: SynthConfig) -> None:
    """OUT/3DMatch/<scene> and OUT/3DLoMatch/<scene> from the scene's fragment pair files."""
    fragments = out_dir / name / "fragments"
    transforms, infos = read_gt_log(fragments / "gt.log"), read_gt_info(fragments / "gt.info")
    count = json.loads((out_dir / name / SCENE_INFO).read_text())["num_fragments"]
    transforms = FragmentPairs(count, transforms.matrices)
    infos = FragmentPairs(count, infos.matrices)
    overlaps = read_overlap_log(fragments / "gt_overlap.log")
    write_pair_files(out_dir / MATCH_DIR / name, transforms, infos, overlaps,
                     config.match_overlap)
    write_pair_files(out_dir / LOMATCH_DIR / name, transforms, infos, overlaps,
                     config.lomatch_overlap, config.match_overlap)


def _manifest(seed: int, config: SynthConfig, names: list[str]) -> dict:
    return {"generator": "o3d_geotr synthetic RGB-D", "generator_version": GENERATOR_VERSION,
            "seed": seed, "config": config.to_dict(), "scenes": names}


def _previous_manifest(out_dir: Path) -> dict | None:
    path = out_dir / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON ({error}); remove it or use another "
                         "output folder") from None


def _remove_previous(out_dir: Path, previous: dict | None) -> None:
    """Remove what an earlier run wrote (its scenes and their benchmark folders), nothing else."""
    for name in (previous or {}).get("scenes", []):
        if not name or "/" in name or name.startswith("."):
            continue
        for folder in (out_dir / name, out_dir / MATCH_DIR / name, out_dir / LOMATCH_DIR / name):
            shutil.rmtree(folder, ignore_errors=True)


def generate_dataset(out_dir: str | os.PathLike, scenes: int = 1, seed: int = 0,
                     config: SynthConfig = SynthConfig(), overwrite: bool = False,
                     resume: bool = False, progress: bool = False) -> list[SceneResult]:
    """Generate `scenes` scenes into `out_dir` (layout in the module docstring).

    A non-empty `out_dir` is refused unless `overwrite` (replace an earlier run) or
    `resume` (keep the complete scenes of an earlier run with the same seed and settings).
    """
    _check_seed(seed)
    if not isinstance(scenes, (int, np.integer)) or isinstance(scenes, bool) or scenes <= 0:
        raise ValueError(f"scenes must be a positive integer, got {scenes!r}")
    if overwrite and resume:
        raise ValueError("choose either overwrite (start again) or resume (continue), not both")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} exists and is not a folder")
    names = [scene_name(i, seed) for i in range(scenes)]
    manifest = _manifest(seed, config, names)
    if _is_nonempty_dir(out_dir):
        previous = _previous_manifest(out_dir)
        if resume:
            if previous is None:
                raise ValueError(f"cannot resume: {out_dir} has no {MANIFEST} of an earlier "
                                 "synth run; use an empty folder or --overwrite")
            differing = [key for key in ("generator_version", "seed")
                         if previous.get(key) != manifest[key]]
            if SynthConfig.from_dict(previous.get("config", {})) != config:
                differing.append("config")
            if differing:
                raise ValueError(f"cannot resume: {out_dir / MANIFEST} has a different "
                                 f"{', '.join(differing)}; rerun with the same options or "
                                 "use --overwrite")
        elif overwrite:
            _remove_previous(out_dir, previous)
        else:
            raise ValueError(f"output folder {out_dir} exists and is not empty; pass "
                             "--overwrite to replace it or --resume to continue an earlier "
                             "run with the same options")
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / MANIFEST, json.dumps(manifest, indent=1) + "\n")
    results = []
    for index, name in enumerate(tqdm(names, desc="scenes", unit="scene",
                                      disable=None if progress and scenes > 1 else True)):
        folder = out_dir / name
        info_path = folder / SCENE_INFO
        if resume and info_path.is_file():
            result = _result(folder, json.loads(info_path.read_text()))
        else:
            result = generate_scene(folder, seed, config, index, overwrite=True,
                                    progress=progress)
        write_benchmark_splits(out_dir, name, config)
        results.append(result)
    return results
