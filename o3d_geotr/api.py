"""Open3D-style registration API: `load_model`, `registration_geotransformer`.

Conventions follow `open3d.pipelines.registration`: the returned transformation maps the
*source* cloud onto the *target* cloud (GeoTransformer's src -> ref), fitness / inlier_rmse /
correspondence_set are Open3D's own evaluation at `max_correspondence_distance`.
"""
from __future__ import annotations

import functools
import numbers
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import open3d as o3d
import torch
from scipy.spatial import cKDTree

from .allocator import tune_malloc
from .checkpoint import check_state_dict, read_checkpoint
from .config import GeoTransformerConfig, config_from_dict, get_config
from .inputs import (NetworkClouds, as_points, budget_notice, check_not_empty, drop_non_finite,
                     extent, finite_cloud, fit_budgets, scale_notice, warn_if_wrong_units)
from .model import GeoTransformer
from .ops.pyramid import calibrate_neighbor_limits
from .registration.lgr import inliers
from .registration.orientations import apply_motion, motions_about_centroid, overlap_shares
from .registration.procrustes import weighted_procrustes
from .registration.ransac import ransac_correspondences
from .threads import AUTO, call_threads, check_threads, thread_limit

reg = o3d.pipelines.registration

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "geotransformer_indoor_5cm.pth"
ESTIMATIONS = ("lgr", "svd", "ransac")
MODEL_VOXEL = "auto"      # voxel_size default: the voxel the loaded model was trained at
MODEL_BUDGET = "auto"     # max_points / max_superpoints default: the loaded model's budgets
MIN_INPUT_POINTS = 16


@dataclass
class Correspondences:
    """Point correspondences found by GeoTransformer, for users who run their own solver.

    Points are in the caller's units and frames; `source_indices` / `target_indices` point
    into the clouds the caller passed (nearest input point of each matched fine-level point),
    found when first read: a nearest-neighbour search over both input clouds that `register`
    does not need.
    """
    source_points: np.ndarray          # (C, 3)
    target_points: np.ndarray          # (C, 3)
    scores: np.ndarray                 # (C,) matching confidence
    transformation: np.ndarray         # (4, 4) source -> target, from the chosen estimation
    timings: dict = field(default_factory=dict)   # seconds per step
    # points / superpoints seen, network passes run, and the correspondences within LGR's
    # acceptance radius under the answer (lgr_inliers; lgr_inlier_score: their scores' sum)
    counts: dict = field(default_factory=dict)
    network_voxel_size: float | None = None       # caller units; None: points as given
    threads: int | None = None                    # torch threads the call ran with
    # The verification's doubt about the answer (`registration.verification.ambiguity`): the
    # best distinct rival alignment's near share over the answer's; 0 = unique, 1 = as good
    # a rival; None where the model's LGR runs without the verification.
    ambiguity: float | None = None
    clouds: tuple[_Cloud, _Cloud] | None = field(default=None, repr=False, compare=False)

    @functools.cached_property
    def source_indices(self) -> np.ndarray:
        """(C,) int64: the caller's source row nearest each of `source_points`."""
        return _nearest_rows(self.clouds[0], self.source_points)

    @functools.cached_property
    def target_indices(self) -> np.ndarray:
        """(C,) int64: the caller's target row nearest each of `target_points`."""
        return _nearest_rows(self.clouds[1], self.target_points)

    def as_vector2i(self) -> o3d.utility.Vector2iVector:
        """(source, target) index pairs, as Open3D's `correspondence_set` holds them."""
        return o3d.utility.Vector2iVector(np.stack([self.source_indices, self.target_indices], 1)
                                          .astype(np.int32))


@dataclass
class _Cloud:
    """A caller's cloud, cleaned: its finite rows in caller units and in metres."""
    original: np.ndarray     # caller's finite points (caller units)
    kept: np.ndarray         # caller row index of each `original` row
    metres: np.ndarray       # original x scale


@dataclass
class _Inputs:
    """Both clouds cleaned and as the network sees them."""
    source: _Cloud
    target: _Cloud
    fit: NetworkClouds
    to_network: float        # network frame = caller units x to_network

    @property
    def voxel_size(self) -> float | None:
        """The voxel (caller units) the network's points were voxelised at (None: as given)."""
        return None if self.fit.voxel_size is None else self.fit.voxel_size / self.to_network


class _Pass(NamedTuple):
    """One network pass, in network units, mapped back to the unmoved source."""
    source_points: np.ndarray
    target_points: np.ndarray
    scores: np.ndarray
    transformation: np.ndarray
    counts: dict
    ambiguity: float | None


def _budget(value, model_value: int | None, name: str) -> int | None:
    """A per-call budget: "auto" -> the model's, None -> no limit, else a whole number >= 1."""
    if value == MODEL_BUDGET:
        return model_value
    if value is not None and (isinstance(value, bool) or not isinstance(value, numbers.Integral)
                              or value < 1):
        raise ValueError(f"{name} must be a whole number >= 1, None (no limit) or "
                         f"'{MODEL_BUDGET}' (the model's {model_value}), got {value!r}")
    return None if value is None else int(value)


def _unit_factor(scale: float | None) -> float:
    """The factor from the caller's units to metres."""
    factor = 1.0 if scale is None else float(scale)
    if not factor > 0 or not np.isfinite(factor):
        raise ValueError(f"scale must be a positive number (e.g. 0.001 for millimetres), got {scale}")
    return factor


def _no_progress(stage: str) -> None:
    """The default progress callback: says nothing."""


class GeoTransformerRegistration:
    """A loaded model plus its pre-processing; reuse it across calls to avoid reloading.

    threads: torch threads per call: "auto" (the cores no other process is running on, at most
    torch's setting; `threads.call_threads`), a number, or None (torch's setting as it is)."""

    def __init__(self, model: GeoTransformer, neighbor_limits: list[int] | None,
                 threads: int | str | None = AUTO):
        self.model = model.eval()
        self.cfg: GeoTransformerConfig = model.cfg
        self.neighbor_limits = list(neighbor_limits) if neighbor_limits is not None else None
        self.threads = check_threads(threads)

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

    def _clean(self, cloud, name: str, factor: float, check_units: bool) -> tuple[_Cloud, bool]:
        """The cloud's finite points, and whether it got the wrong-units warning."""
        points = as_points(cloud, name)
        check_not_empty(points, name, MIN_INPUT_POINTS)
        original, kept = drop_non_finite(points, name, MIN_INPUT_POINTS)
        metres = original * factor
        wrong_units = check_units and warn_if_wrong_units(metres, name, self.cfg.training_extent_m)
        return _Cloud(original, kept, metres), wrong_units

    def _inputs(self, source, target, voxel_size: float | None, scale: float | None,
                max_points, max_superpoints, seed: int) -> _Inputs:
        """Both clouds cleaned and brought within the budgets; one notice says what the budgets
        did and, for clouds wider than the model's training scenes, what suits them better."""
        factor = _unit_factor(scale)
        max_points = _budget(max_points, self.cfg.max_points, "max_points")
        max_superpoints = _budget(max_superpoints, self.cfg.max_superpoints, "max_superpoints")
        src, src_units = self._clean(source, "source", factor, scale is None)
        ref, ref_units = self._clean(target, "target", factor, scale is None)
        fit = fit_budgets([src.metres, ref.metres], self.cfg, voxel_size, max_points,
                          max_superpoints, seed)
        spans = [(name, extent(c.metres)) for name, c, units in
                 (("source", src, src_units), ("target", ref, ref_units)) if not units]
        notes = [budget_notice(fit, ["source", "target"], self.cfg, max_points, max_superpoints),
                 scale_notice(spans, self.cfg)]
        if any(notes):
            warnings.warn("; ".join(n for n in notes if n), stacklevel=4)
        return _Inputs(src, ref, fit, factor * fit.coarsening)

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
              max_points: int | str | None = MODEL_BUDGET, estimation: str = "lgr", seed: int = 0,
              orientations: int | None = None, max_superpoints: int | str | None = MODEL_BUDGET,
              progress: Callable[[str], None] | None = None) -> Correspondences:
        """Correspondences and transformation (source -> target) for a pair of clouds.

        max_points, max_superpoints: budgets per cloud on what the network sees ("auto": the
        model's, `GeoTransformerConfig.max_points` / `max_superpoints`; None: no limit). Beyond
        them the network sees a seeded sample of the points, and the pair at a coarser voxel;
        a warning says what was applied.
        orientations: network passes over rotated copies of the source (the identity first,
        then seeded random rotations about its centroid); the pass whose estimate puts most of
        the source within one voxel of the target wins (`registration.orientations`), and the
        passes stop at an estimate that puts the model's `orientation_stop` share there. None:
        the model's setting (`orientations` in its config; 1 is the paper's single pass).
        progress: called with a short line as each stage starts (the command line shows them)."""
        if estimation not in ESTIMATIONS:
            raise ValueError(f"estimation must be one of {', '.join(ESTIMATIONS)}, got {estimation!r}")
        orientations = self.cfg.orientations if orientations is None else orientations
        if isinstance(orientations, bool) or not (isinstance(orientations, numbers.Integral)
                                                  and orientations >= 1):
            raise ValueError(f"orientations must be a whole number >= 1 (1: one pass, as in the "
                             f"paper), got {orientations!r}")
        with thread_limit(call_threads(self.threads)):
            return self._match(source, target, self.input_voxel_size(voxel_size), scale, max_points,
                               max_superpoints, estimation, seed, int(orientations),
                               progress or _no_progress)

    def _match(self, source, target, voxel_size: float | None, scale: float | None, max_points,
               max_superpoints, estimation: str, seed: int, orientations: int,
               progress: Callable[[str], None]) -> Correspondences:
        """`match` once its arguments are checked and the threads chosen."""
        timings = {"inputs": 0.0, "pyramid": 0.0, "network": 0.0}
        t0 = time.perf_counter()
        progress("preparing the clouds")
        inputs = self._inputs(source, target, voxel_size, scale, max_points, max_superpoints, seed)
        src_points, ref_points = inputs.fit.points
        timings["inputs"] += time.perf_counter() - t0
        passes, shares = [], []
        for i, motion in enumerate(motions_about_centroid(src_points, orientations - 1, seed)):
            progress(f"network pass {i + 1}/{orientations}: {len(src_points)} + {len(ref_points)} points")
            passes.append(self._network_pass(src_points, ref_points, motion, timings))
            if orientations > 1:
                shares.append(float(overlap_shares([passes[-1].transformation], src_points, ref_points,
                                                   self.cfg.voxel_size, self.cfg.lgr.verify_points)[0]))
                if 0 < self.cfg.orientation_stop <= shares[-1]:
                    break
        best = passes[int(np.argmax(shares))] if shares else passes[0]
        factor = inputs.to_network
        src_pts, ref_pts, scores = best.source_points / factor, best.target_points / factor, best.scores
        transform = best.transformation
        transform[:3, 3] /= factor
        t0 = time.perf_counter()
        if estimation != "lgr" and len(scores) >= 3:
            progress(f"estimation: {estimation}")
            transform = _estimate(src_pts, ref_pts, scores, estimation, self.cfg.lgr.acceptance_radius / factor, seed)
        timings["estimation"] = time.perf_counter() - t0
        return Correspondences(src_pts, ref_pts, scores, transform, timings,
                               {**best.counts, "passes": len(passes)},
                               inputs.voxel_size, torch.get_num_threads(),
                               best.ambiguity if estimation == "lgr" else None,
                               (inputs.source, inputs.target))

    def _forward(self, src_points: np.ndarray, ref_points: np.ndarray, timings: dict):
        """(pyramid, raw network output) of one pass on network-frame points."""
        t0 = time.perf_counter()
        pyramid = self.model.pyramid(ref_points, src_points, self._limits(ref_points, src_points))
        self._check_superpoints(pyramid, len(ref_points), len(src_points))
        timings["pyramid"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.no_grad():
            out = self.model(pyramid)
        timings["network"] += time.perf_counter() - t0
        return pyramid, out

    def network_output(self, source, target, voxel_size: float | str | None = MODEL_VOXEL,
                       scale: float | None = None, max_points: int | str | None = MODEL_BUDGET,
                       seed: int = 0, max_superpoints: int | str | None = MODEL_BUDGET
                       ) -> tuple[dict, np.ndarray, np.ndarray]:
        """The raw output of one network pass (superpoint matches, patches, point matches,
        LGR estimate; network units) with the source and target points the network saw: the
        stage-by-stage view behind `match(orientations=1)`, for diagnostics."""
        with thread_limit(call_threads(self.threads)):
            inputs = self._inputs(source, target, self.input_voxel_size(voxel_size), scale,
                                  max_points, max_superpoints, seed)
            src_points, ref_points = inputs.fit.points
            _, out = self._forward(src_points, ref_points, {"pyramid": 0.0, "network": 0.0})
        return out, src_points, ref_points

    def _network_pass(self, src_points: np.ndarray, ref_points: np.ndarray, motion: np.ndarray,
                      timings: dict) -> _Pass:
        """One network pass on the source moved by `motion` (network units): correspondences
        and transform mapped back to the unmoved source, and the pass's point counts."""
        moved = apply_motion(src_points, motion).astype(np.float32)
        pyramid, out = self._forward(moved, ref_points, timings)
        back = np.linalg.inv(motion)
        src_pts = apply_motion(out["src_corr_points"].double().cpu().numpy(), back)
        transform = out["estimated_transform"].double().cpu().numpy() @ motion
        agree = inliers(out["ref_corr_points"], out["src_corr_points"], out["estimated_transform"],
                        self.cfg.lgr.acceptance_radius)
        counts = {"source_points": len(src_points), "target_points": len(ref_points),
                  "source_superpoints": int(pyramid.lengths[-1][1]),
                  "target_superpoints": int(pyramid.lengths[-1][0]),
                  "lgr_inliers": int(agree.sum()),
                  "lgr_inlier_score": round(float(out["corr_scores"][agree].sum()), 6)}
        return _Pass(src_pts, out["ref_corr_points"].double().cpu().numpy(),
                     out["corr_scores"].double().cpu().numpy(), transform, counts, out["ambiguity"])

    def register_with_details(self, source, target, voxel_size: float | str | None = MODEL_VOXEL,
                              max_correspondence_distance: float | None = None, **kwargs
                              ) -> tuple[reg.RegistrationResult, Correspondences]:
        """`register`'s result with the correspondences behind it (their `timings` gain the
        evaluation's seconds)."""
        voxel_size = self.input_voxel_size(voxel_size)
        corr = self.match(source, target, voxel_size=voxel_size, **kwargs)
        scale = kwargs.get("scale") or 1.0
        if max_correspondence_distance is None:
            max_correspondence_distance = 1.5 * (voxel_size or self.cfg.voxel_size) / scale
        t0 = time.perf_counter()
        (kwargs.get("progress") or _no_progress)("evaluation on the full clouds")
        result = evaluate(source, target, corr.transformation, max_correspondence_distance)
        corr.timings["evaluation"] = time.perf_counter() - t0
        return result, corr

    def register(self, source, target, voxel_size: float | str | None = MODEL_VOXEL,
                 max_correspondence_distance: float | None = None, **kwargs) -> reg.RegistrationResult:
        """`RegistrationResult` (source -> target) evaluated on the caller's clouds."""
        return self.register_with_details(source, target, voxel_size, max_correspondence_distance,
                                          **kwargs)[0]


def _nearest_rows(cloud: _Cloud, points: np.ndarray) -> np.ndarray:
    """The caller's row index of the input point nearest each of `points`."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    _, rows = cKDTree(cloud.original).query(points)
    return cloud.kept[rows].astype(np.int64)


def _estimate(src: np.ndarray, ref: np.ndarray, scores: np.ndarray, estimation: str,
              distance: float, seed: int) -> np.ndarray:
    """Weighted SVD on all correspondences, or RANSAC on them (paper Table 1)."""
    src_t, ref_t = torch.from_numpy(src), torch.from_numpy(ref)
    if estimation == "svd":
        return weighted_procrustes(src_t, ref_t, torch.from_numpy(scores)).numpy()
    return ransac_correspondences(src_t, ref_t, distance, seed=seed).numpy()


def _finite_legacy(cloud, name: str) -> tuple[o3d.geometry.PointCloud, np.ndarray | None]:
    """The cloud's finite points as a legacy cloud, and their rows in the caller's cloud (None:
    all of them); the network pass has already warned about the dropped ones."""
    if not isinstance(cloud, o3d.geometry.PointCloud):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(as_points(cloud, name)))
    return finite_cloud(cloud, name, notify=False)


def evaluate(source, target, transformation: np.ndarray, max_correspondence_distance: float
             ) -> reg.RegistrationResult:
    """Open3D's `evaluate_registration` (fitness, inlier_rmse, correspondence_set) for a
    transform, over the finite points; the correspondences index the caller's clouds."""
    (src, src_rows), (ref, ref_rows) = _finite_legacy(source, "source"), _finite_legacy(target, "target")
    result = reg.evaluate_registration(src, ref, max_correspondence_distance,
                                       np.asarray(transformation))
    if src_rows is not None or ref_rows is not None:
        pairs = np.asarray(result.correspondence_set, dtype=np.int64).reshape(-1, 2)
        if src_rows is not None:
            pairs[:, 0] = src_rows[pairs[:, 0]]
        if ref_rows is not None:
            pairs[:, 1] = ref_rows[pairs[:, 1]]
        result.correspondence_set = o3d.utility.Vector2iVector(pairs.astype(np.int32))
    result.transformation = np.asarray(transformation, dtype=np.float64)
    return result


def get_information_matrix(source, target, transformation: np.ndarray,
                           max_correspondence_distance: float) -> np.ndarray:
    """6x6 information matrix of a pairwise edge, Open3D's
    `get_information_matrix_from_point_clouds` semantics (for pose graphs)."""
    return np.asarray(reg.get_information_matrix_from_point_clouds(
        _finite_legacy(source, "source")[0], _finite_legacy(target, "target")[0],
        max_correspondence_distance, np.asarray(transformation)))


def load_model(weights=None, config: str | GeoTransformerConfig = "3dmatch", device: str = "cpu",
               neighbor_limits: list[int] | None = None,
               threads: int | str | None = AUTO) -> GeoTransformerRegistration:
    """Build a GeoTransformer and load weights (path or state_dict; None: the bundled weights).

    Project checkpoints carry their own config and neighbour limits; released reference
    checkpoints need the matching `config` name. Loads with strict key and shape checking.
    On CPU it also keeps freed memory for reuse (`allocator.tune_malloc`, process-wide).
    threads: torch threads per call ("auto": the idle cores, at most torch's setting; a
    number; None: torch's setting as it is).
    """
    check_threads(threads)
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
    return GeoTransformerRegistration(model.to(torch_device), limits, threads)


def registration_geotransformer(source, target, model: GeoTransformerRegistration | None = None,
                                voxel_size: float | str | None = MODEL_VOXEL,
                                max_correspondence_distance: float | None = None,
                                **kwargs) -> reg.RegistrationResult:
    """Drop-in for Open3D's global registration: `RegistrationResult` mapping source -> target.

    voxel_size: input voxelisation in metres ("auto": the model's own voxel, 2.5 cm for the
    3DMatch checkpoints; None: use the points as given, already voxelised).
    Other keyword arguments go to `GeoTransformerRegistration.match` (scale, max_points,
    max_superpoints, estimation, seed, orientations, progress).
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
