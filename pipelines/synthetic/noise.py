"""Structured-light depth noise in the spirit of Augmented ICL-NUIM (Choi et al., CVPR 2015).

Following the ICL-NUIM / Augmented ICL-NUIM Kinect model (Handa et al. 2014):
1. lateral jitter: each pixel reads the depth of a neighbour shifted by N(0, 0.5 px);
2. disparity noise and quantisation: z' = 35130 / round(35130 / z_cm + N(0, 1/6)) cm, so the
   error grows with z^2 and depth comes in steps (about 1 cm at 2 m, 4.5 cm at 4 m);
3. missing pixels: grazing angles (dropout rising from 70 to 85 degrees of incidence),
   depth edges (the sensor's shadow band: pixels next to a jump), and the range limit.
Colour noise is i.i.d. Gaussian (sigma 2.5/255) per channel.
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


@functools.lru_cache(maxsize=4)
def _pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    return v, u


def _lateral_jitter(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Flat index of the pixel each pixel reads: its nearest pixel after a Gaussian shift."""
    h, w = shape
    v, u = _pixel_grid(shape)
    shift = rng.standard_normal((2,) + shape, dtype=np.float32) * np.float32(LATERAL_SIGMA_PX)
    rows = np.clip(np.rint(v + shift[0]), 0, h - 1).astype(np.intp)
    cols = np.clip(np.rint(u + shift[1]), 0, w - 1).astype(np.intp)
    return rows * w + cols


def _edge_mask(depth: np.ndarray) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood spans a relative depth jump (misses count as far)."""
    far = np.where(np.isfinite(depth), depth, np.float32(1e3))
    high = ndimage.maximum_filter(far, size=3, mode="nearest")
    low = ndimage.minimum_filter(far, size=3, mode="nearest")
    return high - low > EDGE_JUMP * low


def noisy_depth(depth: np.ndarray, incidence: np.ndarray, rng: np.random.Generator,
                depth_min: float, depth_max: float) -> np.ndarray:
    """Depth in metres as a structured-light sensor would report it; 0 where missing."""
    source = _lateral_jitter(depth.shape, rng)
    z, cos_incidence = depth.ravel()[source], incidence.ravel()[source]
    valid = np.isfinite(z) & (z >= depth_min) & (z <= depth_max)
    z_cm = np.where(valid, z, np.float32(1.0)) * np.float32(100.0)
    disparity = DISPARITY_CONSTANT / z_cm + DISPARITY_SIGMA * rng.standard_normal(
        z.shape, dtype=np.float32)
    quantised = np.maximum(np.round(disparity), 1.0)
    out = DISPARITY_CONSTANT / quantised / 100.0
    grazing = np.clip((GRAZING_START - cos_incidence) / (GRAZING_START - GRAZING_END), 0, 1)
    chance = rng.random((2,) + z.shape, dtype=np.float32)
    valid &= chance[0] >= grazing
    valid &= ~(_edge_mask(depth).ravel()[source] & (chance[1] < EDGE_DROP_PROBABILITY))
    return np.where(valid, out, 0.0).astype(np.float32).reshape(depth.shape)


def noisy_color(color: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    noise = rng.standard_normal(color.shape, dtype=np.float32) * np.float32(COLOR_SIGMA)
    return np.clip(color + noise, 0, 1)
