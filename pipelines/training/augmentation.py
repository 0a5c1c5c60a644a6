"""Training augmentation of the reference (PREDATOR's): a random rotation of one of the two
clouds, folded into the gt transform, uniform noise, and a random point limit; optionally,
for real scans, partial-view crops, a global scale jitter and Gaussian surface thickness (all
off by default, as in the reference)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class AugmentConfig:
    rotation: bool = True            # rotate ref or src (coin flip) by a random rotation
    rotation_degrees: float | None = None   # None: the reference's full random Euler angles;
    #   x: a uniformly random axis and an angle uniform in [0, x] degrees (milder, e.g. for
    #   sensor-frame data whose fragments are roughly upright)
    noise: float = 0.005             # per-coordinate uniform noise in [-noise/2, noise/2], metres
    point_limit: int | None = 30000  # random subset of at most this many points per cloud
    crop: float = 0.0                # chance per cloud of a partial-view crop (0: never)
    crop_keep: float = 0.7           # a crop cuts a slab off one side, keeping >= this fraction
    scale: float = 0.0               # both clouds scaled by a factor uniform in [1 - x, 1 + x]
    thickness: float = 0.0           # Gaussian noise of this sigma (metres) per coordinate: the
    #   surface thickness of real fused fragments (about 1 cm at 5 cm voxels against 1 mm for
    #   synthetic ones, bench/fragment_resemblance.py)

    def __post_init__(self) -> None:
        if not (0.0 <= self.crop <= 1.0 and 0.0 < self.crop_keep <= 1.0 and 0.0 <= self.scale < 1.0
                and 0.0 <= self.thickness < 0.1):
            raise ValueError("augment: crop must be in [0, 1], crop_keep in (0, 1], scale in [0, 1), "
                             f"thickness in [0, 0.1) m; got crop={self.crop}, crop_keep={self.crop_keep}, "
                             f"scale={self.scale}, thickness={self.thickness}")


def limit_points(points: np.ndarray, limit: int | None, rng: np.random.Generator) -> np.ndarray:
    """At most `limit` random rows (the reference's permutation subset)."""
    if limit is None or len(points) <= limit:
        return points
    return points[rng.permutation(len(points))[:limit]]


def random_rotation(rng: np.random.Generator, max_degrees: float | None = None) -> np.ndarray:
    """The reference's `random_sample_rotation` (zyx Euler angles uniform in [0, 2 pi)), or
    with `max_degrees` a random axis turned by an angle uniform in [0, max_degrees]."""
    if max_degrees is None:
        return Rotation.from_euler("zyx", rng.random(3) * 2 * np.pi).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * np.radians(max_degrees) * rng.random()).as_matrix()


def crop_view(points: np.ndarray, keep: float, rng: np.random.Generator) -> np.ndarray:
    """The points on one side of a plane with a random normal, placed so that a random
    fraction in [keep, 1] of them stays: a partial view of the same surface."""
    direction = rng.normal(size=3)
    heights = points @ (direction / np.linalg.norm(direction))
    cut = np.quantile(heights, rng.uniform(0.0, 1.0 - keep))
    return points[heights >= cut]


def augment_pair(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, cfg: AugmentConfig,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ref, src, transform src -> ref) after augmentation; the transform stays exact."""
    ref = limit_points(ref, cfg.point_limit, rng)
    src = limit_points(src, cfg.point_limit, rng)
    rotation, translation = transform[:3, :3], transform[:3, 3]
    if cfg.rotation:
        turn = random_rotation(rng, cfg.rotation_degrees)
        if rng.random() > 0.5:
            ref, rotation, translation = ref @ turn.T, turn @ rotation, turn @ translation
        else:
            src, rotation = src @ turn.T, rotation @ turn.T
    if cfg.noise > 0:
        ref = ref + (rng.random(ref.shape) - 0.5) * cfg.noise
        src = src + (rng.random(src.shape) - 0.5) * cfg.noise
    # The options below draw only when on, so runs without them keep the reference's stream.
    if cfg.crop > 0:
        ref = crop_view(ref, cfg.crop_keep, rng) if rng.random() < cfg.crop else ref
        src = crop_view(src, cfg.crop_keep, rng) if rng.random() < cfg.crop else src
    if cfg.scale > 0:
        factor = rng.uniform(1.0 - cfg.scale, 1.0 + cfg.scale)
        ref, src, translation = ref * factor, src * factor, translation * factor
    if cfg.thickness > 0:
        ref = ref + rng.normal(0.0, cfg.thickness, ref.shape)
        src = src + rng.normal(0.0, cfg.thickness, src.shape)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return ref, src, out
