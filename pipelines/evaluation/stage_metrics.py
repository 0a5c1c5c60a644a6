"""The paper's stage metrics of a back-end on pairs with ground truth (real or synthetic).

Per pair, for GeoTransformer (one network pass, the shipped default):
- PIR (patch inlier ratio): share of the superpoint matches whose patches overlap under the
  ground truth (coarse matching);
- IR (inlier ratio): share of the output point correspondences within 0.1 m under the
  ground truth (fine matching); FMR: share of pairs with IR > 5 %;
- RRE (degrees), RTE (metres), RMSE: mean distance by which the estimate moves the source
  points away from their true place; registered when RMSE < 0.2 m (estimation).
For the classical back-ends: IR of their putative feature matches (FPFH: mutual nearest
neighbours in feature space, as RANSAC sees them), the errors, and the seconds of the call.
The three stages separate where a domain gap bites: coarse matching (PIR), fine matching
(IR given PIR) or estimation (RR given IR).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import torch

from o3d_geotr import baselines
from pipelines.training.metrics import pair_metrics
from pipelines.training.targets import node_correspondences

from pipelines.io_formats import read_gt_log
from pipelines.reconstruction.inputs import read_fragment

from pipelines.dataset_layout import discover_scenes, fragment_path, real_pair_folders, scene_name

from .motion_errors import rotation_error_degrees, translation_error
from .pairs import FMR_INLIER_RATIO, RR_RMSE, inlier_ratio, putative_correspondences

CLASSICAL_VOXEL = 0.05     # metres: the Open3D tutorial's voxel for room-scale scans


@dataclass
class GroundTruthPair:
    """Two clouds (metres) and the true motion of source into target."""
    name: str
    band: str            # "3DMatch" (> 30 % overlap) or "3DLoMatch" (10-30 %)
    source: np.ndarray
    target: np.ndarray
    transformation: np.ndarray


def read_real_pairs(folder: Path) -> list[GroundTruthPair]:
    """The pairs of a folder laid out as ../shared/data/real_validation: one sub-folder per
    pair with source.npy, target.npy, gt.txt (source -> target) and meta.json (its band)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder} is not a folder of real pairs (expected sub-folders with "
                         "source.npy, target.npy, gt.txt, meta.json)")
    pairs = []
    for pair_dir in real_pair_folders(folder):
        meta = json.loads((pair_dir / "meta.json").read_text())
        pairs.append(GroundTruthPair(pair_dir.name, meta["benchmark"],
                                     np.load(pair_dir / "source.npy"),
                                     np.load(pair_dir / "target.npy"),
                                     np.loadtxt(pair_dir / "gt.txt")))
    if not pairs:
        raise ValueError(f"{folder} holds no pair folders (source.npy, target.npy, gt.txt)")
    return pairs


def motion_errors(estimate: np.ndarray, truth: np.ndarray, source: np.ndarray) -> dict:
    """RRE (degrees), RTE (metres), RMSE (mean displacement of the source points, metres)
    and RR (RMSE < 0.2 m) of an estimated source -> target motion."""
    realign = np.linalg.inv(truth) @ estimate
    moved = source @ realign[:3, :3].T + realign[:3, 3]
    rmse = float(np.linalg.norm(moved - source, axis=1).mean())
    return {"RRE": rotation_error_degrees(estimate, truth), "RTE": translation_error(estimate, truth),
            "RMSE": rmse, "RR": float(rmse < RR_RMSE)}


def _network_units(motion: np.ndarray, input_scale: float) -> torch.Tensor:
    """A motion in metres as the network sees it on clouds scaled by `input_scale`."""
    scaled = torch.tensor(np.asarray(motion), dtype=torch.float32)
    scaled[:3, 3] *= input_scale
    return scaled


def geotransformer_metrics(model, pair: GroundTruthPair, seed: int = 0,
                           orientations: int = 1, input_scale: float = 1.0) -> dict:
    """Stage metrics of `model` (a loaded `GeoTransformerRegistration`): PIR and IR of its
    network pass on the pair as given, errors and seconds of the public call
    `registration_geotransformer` with `orientations` passes (1: the shipped default).
    input_scale: the network sees the clouds scaled by it (2: its geometry at half its voxel,
    as a model configured at half the voxel size would see them). IR_answer: the IR under the
    answer instead of the truth; above IR on a failed pair, the correspondences agree with the
    wrong answer more than with the truth, so matching failed, not the estimator."""
    import o3d_geotr
    start = time.perf_counter()
    result = o3d_geotr.registration_geotransformer(pair.source, pair.target, model=model,
                                                   seed=seed, orientations=orientations,
                                                   scale=input_scale)
    seconds = time.perf_counter() - start
    out, src_points, _ = model.network_output(pair.source, pair.target, seed=seed,
                                              scale=input_scale)
    truth, answer = (_network_units(motion, input_scale)
                     for motion in (pair.transformation, np.asarray(result.transformation)))
    corr = node_correspondences(out["ref"], out["src"], truth, model.cfg.matching_radius)
    stages = pair_metrics(out, truth, corr, torch.from_numpy(src_points))   # the trainer's PIR, IR
    agreeing = pair_metrics(out, answer, corr, torch.from_numpy(src_points))["IR"]
    errors = motion_errors(np.asarray(result.transformation), pair.transformation, pair.source)
    return {"PIR": stages["PIR"], "IR": stages["IR"], "IR_answer": agreeing, **errors,
            "seconds": seconds, "superpoint_pairs_overlapping": int(len(corr[0])),
            "correspondences": int(len(out["src_corr_points"]))}


def _legacy(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def fpfh_inlier_ratio(pair: GroundTruthPair, voxel_size: float = CLASSICAL_VOXEL) -> float:
    """IR of FPFH's mutual nearest neighbours in feature space (RANSAC's putative matches)."""
    matches = putative_correspondences(_legacy(pair.source), _legacy(pair.target), voxel_size)
    return inlier_ratio(*matches, pair.transformation)


def classical_metrics(backend: str, pair: GroundTruthPair, seed: int = 0,
                      voxel_size: float = CLASSICAL_VOXEL) -> dict:
    """Errors and seconds of one call of a classical back-end (`fpfh-ransac`, `kiss-matcher`)."""
    source, target = _legacy(pair.source), _legacy(pair.target)
    start = time.perf_counter()
    if backend == "fpfh-ransac":
        result = baselines.registration_fpfh_ransac(source, target, voxel_size=voxel_size, seed=seed)
    elif backend == "kiss-matcher":
        result = baselines.registration_kiss_matcher(source, target, voxel_size=voxel_size)
    else:
        raise ValueError(f"unknown classical back-end {backend!r} (fpfh-ransac, kiss-matcher)")
    seconds = time.perf_counter() - start
    return {**motion_errors(np.asarray(result.transformation), pair.transformation, pair.source),
            "seconds": seconds}


def summarize_rows(rows: list[dict]) -> dict:
    """Means over runs (pair x seed): PIR and IR where present, FMR, RR, RRE / RTE over the
    registered runs; the median seconds per run; the pair and run counts."""
    summary = {"pairs": len({r["pair"] for r in rows}), "runs": len(rows),
               "RR": float(np.mean([r["RR"] for r in rows])) if rows else float("nan"),
               "seconds": float(np.median([r["seconds"] for r in rows])) if rows else float("nan")}
    for key in ("PIR", "IR"):
        if rows and key in rows[0]:
            summary[key] = float(np.mean([r[key] for r in rows]))
    if rows and "IR" in rows[0]:
        summary["FMR"] = float(np.mean([r["IR"] > FMR_INLIER_RATIO for r in rows]))
    registered = [r for r in rows if r["RR"]]
    for key in ("RRE", "RTE"):
        summary[key] = float(np.mean([r[key] for r in registered])) if registered else float("nan")
    return summary


def read_fragment_pairs(dataset: Path, band: str, fragments_root: Path | None = None,
                        limit: int | None = None) -> list[GroundTruthPair]:
    """Non-consecutive gt.log pairs (the ones registration recall counts) of a 3DMatch-layout
    folder, as ground-truth pairs of `band`; at most `limit`, spread evenly over the list."""
    chosen = []
    for scene in discover_scenes(dataset):
        for (i, j), motion in read_gt_log(scene / "gt.log").matrices.items():
            if j > i + 1:
                chosen.append((scene, i, j, motion))
    if limit is not None and len(chosen) > limit:
        chosen = [chosen[k] for k in np.linspace(0, len(chosen) - 1, limit).round().astype(int)]
    clouds: dict[tuple[Path, int], np.ndarray] = {}     # each fragment read once

    def points(scene: Path, index: int) -> np.ndarray:
        if (scene, index) not in clouds:
            clouds[(scene, index)] = np.asarray(
                read_fragment(fragment_path(scene, index, fragments_root)).points)
        return clouds[(scene, index)]
    return [GroundTruthPair(f"{scene_name(scene)}_{i}-{j}", band, points(scene, j), points(scene, i),
                            motion) for scene, i, j, motion in chosen]


def evaluate(pairs: list[GroundTruthPair], model, backends: tuple[str, ...],
             seeds: tuple[int, ...] = (0, 1, 2), orientations: int = 1,
             input_scale: float = 1.0) -> list[dict]:
    """One row per (pair, back-end, seed): `geotransformer` (`model` with `orientations`
    passes on the clouds scaled by `input_scale`, seed 0 only: one pass is deterministic),
    `fpfh-ransac` (each seed; with its putative matches' IR), `kiss-matcher` (once: it takes
    no seed)."""
    rows = []
    for pair in pairs:
        for backend in backends:
            if backend == "geotransformer":
                runs = [(0, geotransformer_metrics(model, pair, orientations=orientations,
                                                     input_scale=input_scale))]
            elif backend == "fpfh-ransac":
                ir = fpfh_inlier_ratio(pair)
                runs = [(seed, {**classical_metrics(backend, pair, seed), "IR": ir}) for seed in seeds]
            else:
                runs = [(0, classical_metrics(backend, pair))]
            rows += [{"pair": pair.name, "band": pair.band, "backend": backend, "seed": seed, **m}
                     for seed, m in runs]
    return rows


def band_table(rows: list[dict]) -> dict[str, dict[str, dict]]:
    """{back-end: {band or "all": summary}} of `evaluate`'s rows."""
    table: dict[str, dict[str, dict]] = {}
    for backend in dict.fromkeys(r["backend"] for r in rows):
        mine = [r for r in rows if r["backend"] == backend]
        bands = {band: summarize_rows([r for r in mine if r["band"] == band])
                 for band in dict.fromkeys(r["band"] for r in mine)}
        table[backend] = {**bands, "all": summarize_rows(mine)}
    return table


def rotated_copies(pairs: list[GroundTruthPair], count: int, max_degrees: float | None,
                   seed: int = 0) -> list[GroundTruthPair]:
    """`count` copies of each pair with its source turned about its centroid (a random axis,
    an angle uniform up to `max_degrees`; None: uniform over all rotations), the ground truth
    composed with the turn: more trials of the same real geometry for a backbone that is not
    rotation invariant. Named `<pair>@<k>`, same band."""
    from pipelines.training.augmentation import random_rotation
    rng = np.random.default_rng(seed)
    copies = []
    for pair in pairs:
        centroid = pair.source.mean(0)
        for k in range(count):
            motion = np.eye(4)
            motion[:3, :3] = random_rotation(rng, max_degrees)
            motion[:3, 3] = centroid - motion[:3, :3] @ centroid
            moved = pair.source @ motion[:3, :3].T + motion[:3, 3]
            copies.append(GroundTruthPair(f"{pair.name}@{k}", pair.band, moved, pair.target,
                                          pair.transformation @ np.linalg.inv(motion)))
    return copies
