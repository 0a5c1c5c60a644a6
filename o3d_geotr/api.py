"""Open3D-style registration API: `load_model`, `registration_geotransformer`.

Conventions follow `open3d.pipelines.registration`: the returned transformation maps the
*source* cloud onto the *target* cloud (GeoTransformer's src -> ref), fitness / inlier_rmse /
correspondence_set are Open3D's own evaluation at `max_correspondence_distance`.
"""
from __future__ import annotations

import numbers
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import open3d as o3d
import torch
from scipy.spatial import cKDTree

from .allocator import tune_malloc
from .checkpoint import check_state_dict, read_checkpoint
from .config import GeoTransformerConfig, config_from_dict, get_config
from .inputs import (as_points, check_not_empty, drop_non_finite, limit_points, voxel_downsample,
                     warn_if_wrong_units)
from .model import GeoTransformer
from .ops.pyramid import calibrate_neighbor_limits
from .registration.orientations import apply_motion, motions_about_centroid, pooled_inlier_counts
from .registration.procrustes import weighted_procrustes
from .registration.ransac import ransac_correspondences

reg = o3d.pipelines.registration

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "geotransformer_indoor_5cm.pth"
ESTIMATIONS = ("lgr", "svd", "ransac")
MODEL_VOXEL = "auto"      # voxel_size default: the voxel the loaded model was trained at
MIN_INPUT_POINTS = 16


@dataclass
class Correspondences:
    """Point correspondences found by GeoTransformer, for users who run their own solver.

    Points are in the caller's units and frames; indices point into the clouds the caller
    passed (nearest input point of each matched fine-level point).
    """
    source_points: np.ndarray          # (C, 3)
    target_points: np.ndarray          # (C, 3)
    scores: np.ndarray                 # (C,) matching confidence
    source_indices: np.ndarray         # (C,) int64
    target_indices: np.ndarray         # (C,) int64
    transformation: np.ndarray         # (4, 4) source -> target, from the chosen estimation
    timings: dict = field(default_factory=dict)   # seconds per step
    counts: dict = field(default_factory=dict)    # points / superpoints seen by the network

    def as_vector2i(self) -> o3d.utility.Vector2iVector:
        """(source, target) index pairs, as Open3D's `correspondence_set` holds them."""
        return o3d.utility.Vector2iVector(np.stack([self.source_indices, self.target_indices], 1)
                                          .astype(np.int32))


@dataclass
class _Prepared:
    points: np.ndarray       # model-frame points fed to the network
    original: np.ndarray     # caller's finite points (caller units)
    kept: np.ndarray         # caller row index of each `original` row


class _Pass(NamedTuple):
    """One network pass, in model units, mapped back to the unmoved source."""
    source_points: np.ndarray
    target_points: np.ndarray
    scores: np.ndarray
    transformation: np.ndarray
    counts: dict


class GeoTransformerRegistration:
    """A loaded model plus its pre-processing; reuse it across calls to avoid reloading."""

    def __init__(self, model: GeoTransformer, neighbor_limits: list[int] | None):
        self.model = model.eval()
        self.cfg: GeoTransformerConfig = model.cfg
        self.neighbor_limits = list(neighbor_limits) if neighbor_limits is not None else None

    @property
    def device(self) -> torch.device:
        return self.model.device

    @property
    def min_superpoints(self) -> int:
        return self.cfg.angle_k + 1

    # -- pre-processing ---------------------------------------------------------------
    def input_voxel_size(self, voxel_size: float | str | None) -> float | None:
        """The input voxelisation in metres: "auto" -> the model's stage-0 voxel."""
        if voxel_size == MODEL_VOXEL:
            return self.cfg.voxel_size
        if voxel_size is not None and not (isinstance(voxel_size, (int, float)) and voxel_size > 0):
            raise ValueError(f"voxel_size must be positive (metres), None (points as given) or "
                             f"'{MODEL_VOXEL}' (the model's {self.cfg.voxel_size:g} m), got {voxel_size!r}")
        return voxel_size

    def _prepare(self, cloud, name: str, voxel_size: float | None, scale: float | None,
                 max_points: int | None, seed: int) -> _Prepared:
        points = as_points(cloud, name)
        check_not_empty(points, name, MIN_INPUT_POINTS)
        original, kept = drop_non_finite(points, name, MIN_INPUT_POINTS)
        factor = 1.0 if scale is None else float(scale)
        if not factor > 0 or not np.isfinite(factor):
            raise ValueError(f"scale must be a positive number (e.g. 0.001 for millimetres), got {scale}")
        model_points = original * factor
        if scale is None:
            warn_if_wrong_units(model_points, name, self.cfg.voxel_size)
        if voxel_size is not None:
            model_points = voxel_downsample(model_points, voxel_size)
        model_points = limit_points(model_points, max_points, seed)
        return _Prepared(model_points.astype(np.float32), original, kept)

    def _check_superpoints(self, pyramid, ref_size: int, src_size: int) -> None:
        """ValueError when a cloud gives too few superpoints for the network (the pyramid
        stacks the target (ref) before the source)."""
        coarse_voxel = self.cfg.voxel_size * 2 ** (self.cfg.num_stages - 1)
        named = (("target", ref_size), ("source", src_size))
        for (name, size), count in zip(named, pyramid.lengths[-1]):
            if count < self.min_superpoints:
                raise ValueError(
                    f"{name} is too small for the {self.cfg.num_stages}-stage pyramid: its {size} "
                    f"points give {count} superpoints at the coarsest {coarse_voxel:g} m voxel, and "
                    f"at least {self.min_superpoints} are needed; the cloud must span at least "
                    f"{self.min_superpoints} cells of {coarse_voxel:g} m (check its units, or pass scale=)")

    def _limits(self, ref: np.ndarray, src: np.ndarray) -> list[int]:
        if self.neighbor_limits is None:
            points = np.concatenate([ref, src]).astype(np.float32)
            self.neighbor_limits = calibrate_neighbor_limits(
                [(points, np.array([len(ref), len(src)]))], self.cfg.num_stages,
                self.cfg.voxel_size, self.cfg.init_radius)
        return self.neighbor_limits

    # -- matching -----------------------------------------------------------------------
    def match(self, source, target, voxel_size: float | str | None = MODEL_VOXEL, scale: float | None = None,
              max_points: int | None = 30000, estimation: str = "lgr", seed: int = 0,
              orientations: int | None = None) -> Correspondences:
        """Correspondences and transformation (source -> target) for a pair of clouds.

        orientations: network passes over rotated copies of the source (the identity first,
        then seeded random rotations about its centroid); the pass whose estimate most of the
        pooled correspondences agree with wins (`registration.orientations`). None: the
        model's setting (`orientations` in its config; 1 is the paper's single pass)."""
        if estimation not in ESTIMATIONS:
            raise ValueError(f"estimation must be one of {', '.join(ESTIMATIONS)}, got {estimation!r}")
        orientations = self.cfg.orientations if orientations is None else orientations
        if isinstance(orientations, bool) or not (isinstance(orientations, numbers.Integral)
                                                  and orientations >= 1):
            raise ValueError(f"orientations must be a whole number >= 1 (1: one pass, as in the "
                             f"paper), got {orientations!r}")
        orientations = int(orientations)
        timings = {"preprocess": 0.0, "network": 0.0}
        t0 = time.perf_counter()
        voxel_size = self.input_voxel_size(voxel_size)
        src = self._prepare(source, "source", voxel_size, scale, max_points, seed)
        ref = self._prepare(target, "target", voxel_size, scale, max_points, seed)
        timings["preprocess"] += time.perf_counter() - t0
        passes = [self._network_pass(src.points, ref.points, motion, timings)
                  for motion in motions_about_centroid(src.points, orientations - 1, seed)]
        best = passes[0] if len(passes) == 1 else _best_pass(passes, self.cfg.matching_radius)
        factor = 1.0 if scale is None else float(scale)
        src_pts, ref_pts, scores = best.source_points / factor, best.target_points / factor, best.scores
        transform = best.transformation
        transform[:3, 3] /= factor
        t0 = time.perf_counter()
        if estimation != "lgr" and len(scores) >= 3:
            transform = _estimate(src_pts, ref_pts, scores, estimation, self.cfg.lgr.acceptance_radius / factor, seed)
        timings["estimation"] = time.perf_counter() - t0
        return Correspondences(src_pts, ref_pts, scores, _nearest_rows(src, src_pts),
                               _nearest_rows(ref, ref_pts), transform, timings, best.counts)

    def _forward(self, src_points: np.ndarray, ref_points: np.ndarray, timings: dict):
        """(pyramid, raw network output) of one pass on model-frame points."""
        t0 = time.perf_counter()
        pyramid = self.model.pyramid(ref_points, src_points, self._limits(ref_points, src_points))
        self._check_superpoints(pyramid, len(ref_points), len(src_points))
        timings["preprocess"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.no_grad():
            out = self.model(pyramid)
        timings["network"] += time.perf_counter() - t0
        return pyramid, out

    def network_output(self, source, target, voxel_size: float | str | None = MODEL_VOXEL,
                       scale: float | None = None, max_points: int | None = 30000,
                       seed: int = 0) -> tuple[dict, np.ndarray, np.ndarray]:
        """The raw output of one network pass (superpoint matches, patches, point matches,
        LGR estimate; model units) with the source and target points the network saw: the
        stage-by-stage view behind `match(orientations=1)`, for diagnostics."""
        voxel_size = self.input_voxel_size(voxel_size)
        src = self._prepare(source, "source", voxel_size, scale, max_points, seed)
        ref = self._prepare(target, "target", voxel_size, scale, max_points, seed)
        _, out = self._forward(src.points, ref.points, {"preprocess": 0.0, "network": 0.0})
        return out, src.points, ref.points

    def _network_pass(self, src_points: np.ndarray, ref_points: np.ndarray, motion: np.ndarray,
                      timings: dict) -> _Pass:
        """One network pass on the source moved by `motion` (model units): correspondences
        and transform mapped back to the unmoved source, and the pass's point counts."""
        moved = apply_motion(src_points, motion).astype(np.float32)
        pyramid, out = self._forward(moved, ref_points, timings)
        back = np.linalg.inv(motion)
        src_pts = apply_motion(out["src_corr_points"].double().cpu().numpy(), back)
        transform = out["estimated_transform"].double().cpu().numpy() @ motion
        counts = {"source_points": len(src_points), "target_points": len(ref_points),
                  "source_superpoints": int(pyramid.lengths[-1][1]),
                  "target_superpoints": int(pyramid.lengths[-1][0])}
        return _Pass(src_pts, out["ref_corr_points"].double().cpu().numpy(),
                     out["corr_scores"].double().cpu().numpy(), transform, counts)

    def register(self, source, target, voxel_size: float | str | None = MODEL_VOXEL,
                 max_correspondence_distance: float | None = None, **kwargs) -> reg.RegistrationResult:
        """`RegistrationResult` (source -> target) evaluated on the caller's clouds."""
        voxel_size = self.input_voxel_size(voxel_size)
        corr = self.match(source, target, voxel_size=voxel_size, **kwargs)
        scale = kwargs.get("scale") or 1.0
        if max_correspondence_distance is None:
            max_correspondence_distance = 1.5 * (voxel_size or self.cfg.voxel_size) / scale
        return evaluate(source, target, corr.transformation, max_correspondence_distance)


def _best_pass(passes: list[_Pass], radius: float) -> _Pass:
    """The pass whose transform maps most of all passes' correspondences within `radius`
    (the first on ties, so the unrotated pass wins when passes agree)."""
    source = np.concatenate([p.source_points for p in passes])
    target = np.concatenate([p.target_points for p in passes])
    counts = pooled_inlier_counts([p.transformation for p in passes], source, target, radius)
    return passes[int(np.argmax(counts))]


def _nearest_rows(prepared: _Prepared, points: np.ndarray) -> np.ndarray:
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    _, rows = cKDTree(prepared.original).query(points)
    return prepared.kept[rows].astype(np.int64)


def _estimate(src: np.ndarray, ref: np.ndarray, scores: np.ndarray, estimation: str,
              distance: float, seed: int) -> np.ndarray:
    """Weighted SVD on all correspondences, or RANSAC on them (paper Table 1)."""
    src_t, ref_t = torch.from_numpy(src), torch.from_numpy(ref)
    if estimation == "svd":
        return weighted_procrustes(src_t, ref_t, torch.from_numpy(scores)).numpy()
    return ransac_correspondences(src_t, ref_t, distance, seed=seed).numpy()


def _legacy(cloud, name: str) -> o3d.geometry.PointCloud:
    if isinstance(cloud, o3d.geometry.PointCloud):
        return cloud
    points = as_points(cloud, name)
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[np.isfinite(points).all(1)]))


def evaluate(source, target, transformation: np.ndarray, max_correspondence_distance: float
             ) -> reg.RegistrationResult:
    """Open3D's `evaluate_registration` (fitness, inlier_rmse, correspondence_set) for a transform."""
    result = reg.evaluate_registration(_legacy(source, "source"), _legacy(target, "target"),
                                       max_correspondence_distance, np.asarray(transformation))
    result.transformation = np.asarray(transformation, dtype=np.float64)
    return result


def get_information_matrix(source, target, transformation: np.ndarray,
                           max_correspondence_distance: float) -> np.ndarray:
    """6x6 information matrix of a pairwise edge, Open3D's
    `get_information_matrix_from_point_clouds` semantics (for pose graphs)."""
    return np.asarray(reg.get_information_matrix_from_point_clouds(
        _legacy(source, "source"), _legacy(target, "target"), max_correspondence_distance,
        np.asarray(transformation)))


def load_model(weights=None, config: str | GeoTransformerConfig = "3dmatch", device: str = "cpu",
               neighbor_limits: list[int] | None = None) -> GeoTransformerRegistration:
    """Build a GeoTransformer and load weights (path or state_dict; None: the bundled weights).

    Project checkpoints carry their own config and neighbour limits; released reference
    checkpoints need the matching `config` name. Loads with strict key and shape checking.
    On CPU it also keeps freed memory for reuse (`allocator.tune_malloc`, process-wide).
    """
    if weights is None:
        if not DEFAULT_WEIGHTS.is_file():
            raise ValueError(f"the bundled weights {DEFAULT_WEIGHTS} are missing (reinstall "
                             "o3d_geotr): or pass weights=PATH to a GeoTransformer checkpoint (e.g. "
                             "the released geotransformer-3dmatch.pth.tar with config='3dmatch') "
                             "or one trained with `o3d-geotr train`")
        weights = DEFAULT_WEIGHTS
    checkpoint = read_checkpoint(weights)
    saved = checkpoint.get("config")
    cfg = config_from_dict(saved) if isinstance(saved, dict) else get_config(config)
    try:
        torch_device = torch.device(device)
    except RuntimeError as err:
        raise ValueError(f"unknown device {device!r}: {err}") from None
    if torch_device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device='cuda' asked for, but torch sees no CUDA GPU; use device='cpu'")
    model = GeoTransformer(cfg)
    check_state_dict(model, checkpoint["model"], cfg.name)
    model.load_state_dict(checkpoint["model"], strict=True)
    limits = neighbor_limits or checkpoint.get("neighbor_limits") or cfg.neighbor_limits
    if torch_device.type == "cpu":
        tune_malloc()
    return GeoTransformerRegistration(model.to(torch_device), limits)


def registration_geotransformer(source, target, model: GeoTransformerRegistration | None = None,
                                voxel_size: float | str | None = MODEL_VOXEL,
                                max_correspondence_distance: float | None = None,
                                **kwargs) -> reg.RegistrationResult:
    """Drop-in for Open3D's global registration: `RegistrationResult` mapping source -> target.

    voxel_size: input voxelisation in metres ("auto": the model's own voxel, 2.5 cm for the
    3DMatch checkpoints; None: use the points as given, already voxelised).
    Other keyword arguments go to `GeoTransformerRegistration.match` (scale, max_points,
    estimation, seed).
    """
    model = model if model is not None else default_model()
    return model.register(source, target, voxel_size=voxel_size,
                          max_correspondence_distance=max_correspondence_distance, **kwargs)


_DEFAULT: GeoTransformerRegistration | None = None


def default_model() -> GeoTransformerRegistration:
    """The bundled model, loaded once per process."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_model()
    return _DEFAULT
