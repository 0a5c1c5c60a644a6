"""The 3DMatch pair-registration protocol on a 3DMatch-layout folder.

Layout: DATASET/<scene>/ (or DATASET/<scene>/fragments/, the synthetic generator's, or
DATASET itself) with gt.log and gt.info; cloud_bin_<i>.ply beside them or, as in the
official 3DMatch split of benchmark files and fragments, under FRAGMENTS/<scene>/.
gt.log entry (i, j) maps fragment j into fragment i: each pair registers j onto i.

Metrics (as the 3DMatch / GeoTransformer evaluations):
- inlier ratio (IR): share of a back-end's putative correspondences within 10 cm under the
  ground truth; feature-matching recall (FMR): share of pairs with IR > 5 %. Over all pairs.
- registration recall (RR): share of non-consecutive pairs (j > i + 1) whose error
  sqrt(xi^T info xi / info[0, 0]) < 0.2 m, xi = (t, q_xyz) of inv(gt) @ estimate, info from
  gt.info (translation first). RRE (degrees) and RTE (metres) are averaged over the pairs
  that count as registered.
Per scene, then the mean over scenes.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from o3d_geotr.baselines import preprocess_fpfh
from pipelines.dataset_layout import discover_scenes, fragment_path, scene_name
from pipelines.io_formats import read_gt_info, read_gt_log
from pipelines.reconstruction.backends import check_backend, geotransformer_model, register_global
from pipelines.reconstruction.inputs import read_fragment
from pipelines.reconstruction.config import ReconstructionConfig

from .motion_errors import rotation_error_degrees, translation_error

INLIER_DISTANCE = 0.1       # metres
FMR_INLIER_RATIO = 0.05
RR_RMSE = 0.2               # metres


@dataclass
class PairEvaluation:
    """One registered pair and its errors."""

    scene: str
    backend: str
    source: int
    target: int
    inlier_ratio: float
    rmse: float
    rre: float
    rte: float
    seconds: float

    @property
    def counts_for_recall(self) -> bool:
        return self.source > self.target + 1

    @property
    def registered(self) -> bool:
        return self.rmse < RR_RMSE


def transformation_rmse(estimate: np.ndarray, ground_truth: np.ndarray,
                        information: np.ndarray) -> float:
    """3DMatch's error of `estimate` against `ground_truth` under a gt.info matrix."""
    delta = np.linalg.inv(ground_truth) @ estimate
    quaternion = Rotation.from_matrix(delta[:3, :3]).as_quat()  # x, y, z, w
    if quaternion[3] < 0:
        quaternion = -quaternion
    xi = np.concatenate([delta[:3, 3], quaternion[:3]])
    return float(np.sqrt(max(xi @ information @ xi / information[0, 0], 0.0)))


def putative_correspondences(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                             voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Matched (source points, target points) an FPFH back-end's estimator starts from:
    mutual nearest neighbours in FPFH space of the clouds voxelised at `voxel_size` (what
    RANSAC / FGR consume).
    """
    source_down, source_fpfh = preprocess_fpfh(source, voxel_size)
    target_down, target_fpfh = preprocess_fpfh(target, voxel_size)
    source_features, target_features = source_fpfh.data.T, target_fpfh.data.T
    forward = cKDTree(target_features).query(source_features)[1]
    backward = cKDTree(source_features).query(target_features)[1]
    mutual = np.flatnonzero(backward[forward] == np.arange(len(forward)))
    return (np.asarray(source_down.points)[mutual],
            np.asarray(target_down.points)[forward[mutual]])


def register_pair(backend: str, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                  config: ReconstructionConfig
                  ) -> tuple[np.ndarray, float, tuple[np.ndarray, np.ndarray]]:
    """(estimated source -> target transform, its wall time, putative correspondences).

    GeoTransformer's one `match` call gives both the transform and the correspondences
    (exactly what `register_global` would return); the FPFH back-ends' matches are computed
    apart, outside the timing."""
    start = time.perf_counter()
    if backend == "geotransformer":
        match = geotransformer_model(config.registration.geotransformer_weights).match(
            source, target, seed=config.registration.seed,
            orientations=config.registration.geotransformer_orientations)
        seconds = time.perf_counter() - start
        return match.transformation, seconds, (np.asarray(match.source_points),
                                               np.asarray(match.target_points))
    estimate = np.asarray(register_global(backend, source, target, config).transformation)
    seconds = time.perf_counter() - start
    return estimate, seconds, putative_correspondences(source, target,
                                                       config.registration.voxel_size)


def inlier_ratio(source_points: np.ndarray, target_points: np.ndarray,
                 ground_truth: np.ndarray) -> float:
    """Share of correspondences within INLIER_DISTANCE after applying the ground truth."""
    if len(source_points) == 0:
        return 0.0
    moved = source_points @ ground_truth[:3, :3].T + ground_truth[:3, 3]
    return float(np.mean(np.linalg.norm(moved - target_points, axis=1) < INLIER_DISTANCE))


def evaluate_scene(scene: Path, backends: Sequence[str], config: ReconstructionConfig,
                   fragments_root: Path | None = None) -> list[PairEvaluation]:
    """Register every gt.log pair of `scene` with every back-end."""
    poses = read_gt_log(scene / "gt.log").matrices
    info_path = scene / "gt.info"
    if not info_path.is_file():
        raise ValueError(f"{info_path} is missing; registration recall needs gt.info")
    informations = read_gt_info(info_path).matrices
    clouds: dict[int, o3d.geometry.PointCloud] = {}

    def cloud(index: int) -> o3d.geometry.PointCloud:
        if index not in clouds:
            clouds[index] = read_fragment(fragment_path(scene, index, fragments_root))
        return clouds[index]

    results = []
    for (i, j), ground_truth in poses.items():
        if (i, j) not in informations:
            raise ValueError(f"{info_path} has no entry for pair {i} {j} of gt.log")
        for backend in backends:
            estimate, seconds, (source_points, target_points) = register_pair(
                backend, cloud(j), cloud(i), config)
            results.append(PairEvaluation(
                scene_name(scene), backend, j, i,
                inlier_ratio(source_points, target_points, ground_truth),
                transformation_rmse(estimate, ground_truth, informations[(i, j)]),
                rotation_error_degrees(estimate, ground_truth),
                translation_error(estimate, ground_truth), seconds))
    return results


def summarize(results: Sequence[PairEvaluation]) -> dict[str, float]:
    """IR, FMR over all pairs; RR over non-consecutive pairs; RRE/RTE over registered ones."""
    recall_pairs = [r for r in results if r.counts_for_recall]
    registered = [r for r in recall_pairs if r.registered]
    nan = float("nan")
    return {
        "pairs": len(results), "recall_pairs": len(recall_pairs),
        "inlier_ratio": float(np.mean([r.inlier_ratio for r in results])) if results else nan,
        "feature_matching_recall": float(np.mean([r.inlier_ratio > FMR_INLIER_RATIO
                                                  for r in results])) if results else nan,
        "registration_recall": len(registered) / len(recall_pairs) if recall_pairs else nan,
        "rre_degrees": float(np.mean([r.rre for r in registered])) if registered else nan,
        "rte_metres": float(np.mean([r.rte for r in registered])) if registered else nan,
        "seconds_per_pair": float(np.mean([r.seconds for r in results])) if results else nan,
    }


def evaluate_pairs(dataset: str | Path, backends: Sequence[str], config: ReconstructionConfig,
                   fragments_root: str | Path | None = None) -> dict[str, Any]:
    """Per-scene and mean-over-scenes metrics for each back-end, plus every pair's record."""
    scenes = discover_scenes(dataset)
    for backend in backends:
        check_backend(backend, config)
    root = Path(fragments_root) if fragments_root is not None else None
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pairs = [r for scene in scenes for r in evaluate_scene(scene, backends, config, root)]
    table: dict[str, dict[str, dict[str, float]]] = {}
    for backend in backends:
        names = [scene_name(scene) for scene in scenes]
        per_scene = {name: summarize([r for r in pairs if r.backend == backend
                                      and r.scene == name]) for name in names}
        keys = next(iter(per_scene.values())).keys()
        mean = {key: float(np.nanmean([s[key] for s in per_scene.values()]))
                if any(np.isfinite(s[key]) for s in per_scene.values()) else float("nan")
                for key in keys}
        table[backend] = {**per_scene, "mean": mean}
    return {"table": table, "pairs": [asdict(r) for r in pairs]}


def format_table(table: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """Plain-text table: one row per back-end and scene, the scene mean last."""
    header = (f"{'backend':<15}{'scene':<28}{'pairs':>6}{'IR':>8}{'FMR':>8}{'RR':>8}"
              f"{'RRE(deg)':>10}{'RTE(m)':>9}{'s/pair':>8}")
    lines = [header, "-" * len(header)]
    for backend, scenes in table.items():
        for scene, row in scenes.items():
            lines.append(f"{backend:<15}{scene:<28}{row['pairs']:>6.0f}"
                         f"{row['inlier_ratio']:>8.3f}{row['feature_matching_recall']:>8.3f}"
                         f"{row['registration_recall']:>8.3f}{row['rre_degrees']:>10.2f}"
                         f"{row['rte_metres']:>9.3f}{row['seconds_per_pair']:>8.2f}")
    return "\n".join(lines)
