"""Structured-light depth noise: two sensor models.

`icl-nuim`, the Augmented ICL-NUIM Kinect model (Handa et al. 2014; Choi et al., CVPR 2015):
1. lateral jitter: each pixel reads the depth of a neighbour shifted by N(0, 0.5 px);
2. disparity noise and quantisation: z' = 35130 / round(35130 / z_cm + N(0, 1/6)) cm, so the
   error grows with z^2 and depth comes in steps (about 1 cm at 2 m, 4.5 cm at 4 m);
3. missing pixels: grazing angles (dropout rising from 70 to 85 degrees of incidence),
   depth edges (the sensor's shadow band: pixels next to a jump), and the range limit.

`kinect-v1`, the measured Kinect v1 model of Nguyen et al. (3DIMPVT 2012), the sensor family
of 3DMatch's SUN3D / 7-Scenes / Analysis-by-Synthesis scenes, on top of the same steps:
- axial noise sigma_z = 1.2 mm + 1.9 mm (z - 0.4 m)^2 + 0.1 mm theta^2 / (sqrt(z) (pi/2 -
  theta)^2) (theta: incidence angle), drawn before the disparity quantisation;
- lateral jitter of 0.8 px (Nguyen's sigma_L at 0-60 degrees);
- flying pixels: an edge pixel that is not dropped reads a depth between the near and the
  far side of the jump;
- holes: a few blobs per frame without depth (dark, shiny or absorbing surfaces).
Colour noise is i.i.d. Gaussian (sigma 2.5/255) per channel in both.
"""
from __future__ import annotations

import functools

import numpy as np
from scipy import ndimage

DISPARITY_CONSTANT = 35130.0   # ICL-NUIM's Kinect constant, for z in centimetres
DISPARITY_SIGMA = 1.0 / 6.0
LATERAL_SIGMA_PX = 0.5
GRAZING_START, GRAZING_END = np.cos(np.radians(70)), np.cos(np.radians(85))
EDGE_JUMP = 0.06               # relative depth jump that makes an edge
EDGE_DROP_PROBABILITY = 0.7
COLOR_SIGMA = 2.5 / 255
SENSORS = ("icl-nuim", "kinect-v1")
KINECT_LATERAL_SIGMA_PX = 0.8
FLYING_PIXEL_PROBABILITY = 0.5    # of an edge pixel that the shadow band left
HOLES_PER_FRAME = 2.0             # Poisson mean
HOLE_RADIUS_PX = (4.0, 20.0)


@functools.lru_cache(maxsize=4)
def _pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    return v, u


def _lateral_jitter(shape: tuple[int, int], rng: np.random.Generator,
                    sigma_px: float = LATERAL_SIGMA_PX) -> np.ndarray:
    """Flat index of the pixel each pixel reads: its nearest pixel after a Gaussian shift."""
    h, w = shape
    v, u = _pixel_grid(shape)
    shift = rng.standard_normal((2,) + shape, dtype=np.float32) * np.float32(sigma_px)
    rows = np.clip(np.rint(v + shift[0]), 0, h - 1).astype(np.intp)
    cols = np.clip(np.rint(u + shift[1]), 0, w - 1).astype(np.intp)
    return rows * w + cols


def _edge_mask(depth: np.ndarray) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood spans a relative depth jump (misses count as far)."""
    far = np.where(np.isfinite(depth), depth, np.float32(1e3))
    high = ndimage.maximum_filter(far, size=3, mode="nearest")
    low = ndimage.minimum_filter(far, size=3, mode="nearest")
    return high - low > EDGE_JUMP * low


def nguyen_axial_sigma(z: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
    """Kinect v1 axial noise (metres) at depth z (metres) and incidence cos (Nguyen 2012)."""
    theta = np.arccos(np.clip(cos_incidence, 0.0, 1.0))
    grazing = theta ** 2 / np.maximum(np.pi / 2 - theta, 1e-3) ** 2
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 * grazing / np.sqrt(np.maximum(z, 1e-3))


def _hole_mask(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Random elliptic blobs without depth."""
    v, u = _pixel_grid(shape)
    mask = np.zeros(shape, dtype=bool)
    for _ in range(rng.poisson(HOLES_PER_FRAME)):
        cv, cu = rng.uniform(0, shape[0]), rng.uniform(0, shape[1])
        rv, ru = rng.uniform(*HOLE_RADIUS_PX, size=2)
        mask |= ((v - cv) / rv) ** 2 + ((u - cu) / ru) ** 2 < 1.0
    return mask


def _flying_depth(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each pixel's depth moved a random share of the way to the far side of its 3x3
    neighbourhood (used only at edges; pixels without a surface stay 0, and are invalid)."""
    finite = np.where(np.isfinite(depth), depth, np.float32(0))
    high = ndimage.maximum_filter(finite, size=3, mode="nearest")
    return finite + rng.random(depth.shape, dtype=np.float32) * (high - finite)


def noisy_depth(depth: np.ndarray, incidence: np.ndarray, rng: np.random.Generator,
                depth_min: float, depth_max: float, sensor: str = "icl-nuim") -> np.ndarray:
    """Depth in metres as a structured-light sensor would report it; 0 where missing."""
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor model {sensor!r}; choose one of {', '.join(SENSORS)}")
    kinect = sensor == "kinect-v1"
    source = _lateral_jitter(depth.shape, rng, KINECT_LATERAL_SIGMA_PX if kinect else LATERAL_SIGMA_PX)
    z, cos_incidence = depth.ravel()[source], incidence.ravel()[source]
    valid = np.isfinite(z) & (z >= depth_min) & (z <= depth_max)
    z = np.where(valid, z, np.float32(1.0))
    edges = _edge_mask(depth).ravel()[source]
    if kinect:
        flying = edges & (rng.random(z.shape, dtype=np.float32) < FLYING_PIXEL_PROBABILITY)
        z = np.where(flying, _flying_depth(depth, rng).ravel()[source], z)
        z = z + nguyen_axial_sigma(z, cos_incidence).astype(np.float32) * rng.standard_normal(
            z.shape, dtype=np.float32)
        edges &= ~flying
        disparity = DISPARITY_CONSTANT / (np.maximum(z, np.float32(0.1)) * np.float32(100.0))
    else:
        disparity = DISPARITY_CONSTANT / (z * np.float32(100.0)) + DISPARITY_SIGMA * rng.standard_normal(
            z.shape, dtype=np.float32)
    quantised = np.maximum(np.round(disparity), 1.0)
    out = DISPARITY_CONSTANT / quantised / 100.0
    grazing = np.clip((GRAZING_START - cos_incidence) / (GRAZING_START - GRAZING_END), 0, 1)
    chance = rng.random((2,) + z.shape, dtype=np.float32)
    valid &= chance[0] >= grazing
    valid &= ~(edges & (chance[1] < EDGE_DROP_PROBABILITY))
    if kinect:
        valid &= ~_hole_mask(depth.shape, rng)
    return np.where(valid, out, 0.0).astype(np.float32).reshape(depth.shape)


def noisy_color(color: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    noise = rng.standard_normal(color.shape, dtype=np.float32) * np.float32(COLOR_SIGMA)
    return np.clip(color + noise, 0, 1)
