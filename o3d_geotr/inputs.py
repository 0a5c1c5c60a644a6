"""Turning what users pass (Open3D clouds, tensor clouds, arrays) into clean float arrays.

Every problem is a `ValueError` that names the argument, what is wrong and how to fix it.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .config import GeoTransformerConfig
from .ops.pyramid import stage_points

# Extent (bounding-box diagonal) beyond which a cloud is taken to be in other units than
# metres, in multiples of the widest scene the model was trained on (20 m indoor -> 1 km: a
# room in millimetres is a thousand times wider than in metres, a street in metres is not).
UNIT_WARNING_EXTENT_RATIO = 50


def as_points(cloud, name: str) -> np.ndarray:
    """(N, 3) float64 coordinates of an Open3D legacy / tensor point cloud or an array."""
    if isinstance(cloud, o3d.geometry.PointCloud):
        points = np.asarray(cloud.points)
    elif isinstance(cloud, o3d.t.geometry.PointCloud):
        if "positions" not in cloud.point:
            raise ValueError(f"{name}: the tensor point cloud has no 'positions' attribute")
        points = cloud.point.positions.cpu().numpy()
    elif isinstance(cloud, (np.ndarray, list, tuple)):
        try:
            points = np.asarray(cloud)
        except ValueError as err:
            raise ValueError(f"{name}: cannot read as an (N, 3) array ({err})") from None
    else:
        raise ValueError(f"{name}: expected open3d.geometry.PointCloud, open3d.t.geometry.PointCloud "
                         f"or an (N, 3) numpy array, got {type(cloud).__name__}")
    if points.dtype.kind not in "fiu":
        raise ValueError(f"{name}: coordinates must be numbers, got dtype {points.dtype}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of xyz coordinates, got shape "
                         f"{points.shape}")
    return points.astype(np.float64, copy=False)


def finite_rows(points: np.ndarray, name: str, min_points: int, notify: bool = True,
                stacklevel: int = 3) -> np.ndarray:
    """Indices of the rows without NaN/inf; a warning names how many were dropped (organised
    depth-camera scans mark missing depth with NaN), a ValueError when too few remain."""
    kept = np.nonzero(np.isfinite(points).all(axis=1))[0]
    if len(kept) < len(points):
        if len(kept) < min_points:
            raise ValueError(f"{name}: only {len(kept)} of {len(points)} points have finite "
                             f"coordinates (NaN/inf elsewhere); at least {min_points} are needed")
        if notify:
            warnings.warn(f"{name}: dropped {len(points) - len(kept)} points with NaN/inf "
                          f"coordinates", stacklevel=stacklevel)
    return kept


def drop_non_finite(points: np.ndarray, name: str, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Remove rows with NaN/inf (warning); returns (points, kept row indices)."""
    kept = finite_rows(points, name, min_points, stacklevel=4)
    return points[kept], kept


def finite_cloud(cloud: o3d.geometry.PointCloud, name: str, min_points: int = 1,
                 notify: bool = True) -> tuple[o3d.geometry.PointCloud, np.ndarray | None]:
    """A legacy cloud without its NaN/inf points (colours and normals kept) and the kept row
    indices; the cloud itself and None when every point is finite. Open3D's KD-trees, voxel
    grids and features return nothing useful for clouds with NaN points."""
    kept = finite_rows(np.asarray(cloud.points), name, min_points, notify, stacklevel=4)
    if len(kept) == len(cloud.points):
        return cloud, None
    return cloud.select_by_index(kept), kept


def check_not_empty(points: np.ndarray, name: str, min_points: int) -> None:
    if len(points) < min_points:
        what = "is empty" if len(points) == 0 else f"has only {len(points)} points"
        raise ValueError(f"{name} {what}; registration needs at least {min_points} points")


def extent(points: np.ndarray) -> float:
    """Bounding-box diagonal of a cloud (0 for none)."""
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0


def warn_if_wrong_units(points: np.ndarray, name: str, training_extent_m: float) -> bool:
    """Warn when a cloud is so much wider than the model's training scenes that it must be in
    other units than metres; True when it warned."""
    width = extent(points)
    if width <= UNIT_WARNING_EXTENT_RATIO * training_extent_m:
        return False
    warnings.warn(
        f"{name} spans {width:.4g} units, over {UNIT_WARNING_EXTENT_RATIO} x the "
        f"{training_extent_m:g} m scenes the model was trained on: it looks like millimetres or "
        f"another unit than metres; pass scale=0.001 (millimetres) or the factor to metres",
        stacklevel=3)
    return True


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Open3D voxel-mean downsampling (the 3DMatch / PREDATOR pre-processing)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pcd.voxel_down_sample(voxel_size).points)


def limit_points(points: np.ndarray, max_points: int | None, seed: int) -> np.ndarray:
    """A seeded random subset of at most `max_points` rows (row order kept)."""
    if max_points is None or len(points) <= max_points:
        return points
    rng = np.random.default_rng(seed)
    return points[np.sort(rng.choice(len(points), max_points, replace=False))]


# Coarsening steps tried before the superpoint budget gives up (each shrinks the pair by the
# square root of budget / superpoints, as for surfaces, times a margin).
MAX_COARSENINGS = 12
COARSENING_MARGIN = 0.95


@dataclass
class NetworkClouds:
    """The points a network pass sees for each cloud of a pair, and how the budgets got there.

    Network frame = metres x `coarsening` (1: the model's own voxel; below 1 the pair is seen
    at a voxel of model voxel / coarsening metres)."""
    points: list[np.ndarray]             # float32, network frame
    sampled_from: list[int]              # points before the seeded sampling (= len when none)
    superpoints: list[int | None]        # coarsest-level superpoints (None: not budgeted)
    first_superpoints: list[int | None]  # the same at the model's own voxel
    coarsening: float
    voxel_size: float | None             # network frame; None: points as given


def superpoint_count(points: np.ndarray, num_stages: int, voxel_size: float) -> int:
    """Superpoints the pyramid gives `points`: its coarsest grid, built the same way."""
    _, lengths = stage_points(np.ascontiguousarray(points, dtype=np.float32),
                              np.array([len(points)]), num_stages, voxel_size)
    return int(lengths[-1][0])


def network_voxel(voxel_size: float | None, coarsening: float, model_voxel: float) -> float | None:
    """The voxel (network frame) a cloud is voxelised at: the caller's (None: points as given)
    and, once coarsened, never finer than the model's own."""
    if coarsening == 1.0:
        return voxel_size
    return max(model_voxel, (voxel_size or 0.0) * coarsening)


def network_points(metres: np.ndarray, coarsening: float, voxel: float | None,
                   max_points: int | None, seed: int) -> tuple[np.ndarray, int]:
    """(float32 network-frame points, their count before sampling) of one cloud: scaled by
    `coarsening`, voxelised at `voxel` (network frame; None: as given), then a seeded sample
    of at most `max_points`."""
    if coarsening != 1.0:
        metres = metres * coarsening
    points = metres if voxel is None else voxel_downsample(metres, voxel)
    return limit_points(points, max_points, seed).astype(np.float32), len(points)


def fit_budgets(clouds: list[np.ndarray], cfg: GeoTransformerConfig, voxel_size: float | None,
                max_points: int | None, max_superpoints: int | None, seed: int) -> NetworkClouds:
    """The clouds (metres) as the network sees them within the budgets: at most `max_points`
    points each (seeded sample) and, by one coarsening shared by the pair (both must be seen at
    the same scale), at most `max_superpoints` superpoints each where it can be reached."""
    coarsening, counts, first = 1.0, [None] * len(clouds), None
    for attempt in range(MAX_COARSENINGS + 1):
        if attempt:
            coarsening *= COARSENING_MARGIN * math.sqrt(max_superpoints / max(counts))
        voxel = network_voxel(voxel_size, coarsening, cfg.voxel_size)
        prepared = [network_points(c, coarsening, voxel, max_points, seed) for c in clouds]
        if max_superpoints is None:
            break
        counts = [superpoint_count(p, cfg.num_stages, cfg.voxel_size) for p, _ in prepared]
        first = first or counts
        if max(counts) <= max_superpoints:
            break
    return NetworkClouds([p for p, _ in prepared], [n for _, n in prepared], counts,
                         first or counts, coarsening, voxel)


def _pair(values: list) -> str:
    """'a and b' for a pair, 'a' for one value."""
    return " and ".join(str(v) for v in values)


def budget_notice(fit: NetworkClouds, names: list[str], cfg: GeoTransformerConfig,
                  max_points: int | None, max_superpoints: int | None) -> str | None:
    """What the budgets did to a pair and how to change them, in one line (None: nothing)."""
    parts = []
    if fit.coarsening != 1.0:
        coarse = cfg.voxel_size * 2 ** (cfg.num_stages - 1)
        parts.append(
            f"the pair gives {_pair(fit.first_superpoints)} superpoints at the model's {coarse:g} m "
            f"level, over max_superpoints={max_superpoints}: the network sees the pair "
            f"{1 / fit.coarsening:.3g} x smaller, as {coarse / fit.coarsening:.3g} m superpoints "
            f"from a {fit.voxel_size / fit.coarsening:.3g} m voxel ({_pair(fit.superpoints)} "
            f"superpoints)")
    sampled = [(name, n) for name, n, p in zip(names, fit.sampled_from, fit.points) if n > len(p)]
    if sampled:
        parts.append(f"{_pair([name for name, _ in sampled])} sampled to {max_points} points "
                     f"(from {_pair([n for _, n in sampled])}; max_points={max_points}, seeded)")
    if not parts:
        return None
    return ("; ".join(parts) + "; set max_superpoints= / max_points= (None: no limit, slower and "
            "more memory) or a coarser voxel_size=")


def scale_notice(spans: list[tuple[str, float]], cfg: GeoTransformerConfig) -> str | None:
    """A note naming better-suited tools when clouds (name, extent in metres) are wider than the
    model's training scenes (None when none is)."""
    wide = [(name, width) for name, width in spans if width > cfg.training_extent_m]
    if not wide:
        return None
    spans = ", ".join(f"{name} spans {width:.0f} m" for name, width in wide)
    voxel = float(f"{max(w for _, w in wide) / 400:.1g}")
    return (f"{spans}, wider than the {cfg.training_extent_m:g} m scenes the '{cfg.name}' model "
            f"was trained on: for outdoor scans use config='kitti' with a released KITTI "
            f"checkpoint, or FPFH + RANSAC at a voxel suited to the scene "
            f"(o3d_geotr.baselines.registration_fpfh_ransac, voxel_size={voxel:g})")
