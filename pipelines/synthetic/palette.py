"""Colours and materials of indoor surfaces, drawn per scene so that no two scenes look alike.

Each kind of surface is a mixture of styles: (probability, hue, saturation, value ranges,
material). Colours are RGB in [0, 1].
"""
from __future__ import annotations

import colorsys

import numpy as np

from .primitives import FABRIC, PLAIN, STRIPES, TILES, WOOD

Range = tuple[float, float]
Style = tuple[float, Range, Range, Range, int]

ANY_HUE = (0.0, 1.0)
WALLS: tuple[Style, ...] = ((0.2, ANY_HUE, (0.25, 0.5), (0.55, 0.85), PLAIN),       # accent
                            (0.24, ANY_HUE, (0.0, 0.18), (0.75, 0.97), STRIPES),   # wallpaper
                            (0.56, ANY_HUE, (0.0, 0.18), (0.75, 0.97), PLAIN))     # light paint
FLOORS: tuple[Style, ...] = ((0.45, (0.05, 0.11), (0.35, 0.7), (0.35, 0.75), WOOD),
                             (0.35, ANY_HUE, (0.0, 0.15), (0.45, 0.9), TILES),
                             (0.2, ANY_HUE, (0.1, 0.5), (0.25, 0.6), FABRIC))      # carpet
CEILINGS: tuple[Style, ...] = ((1.0, ANY_HUE, (0.0, 0.05), (0.88, 0.98), PLAIN),)
DOORS: tuple[Style, ...] = ((0.5, (0.05, 0.1), (0.4, 0.7), (0.3, 0.6), PLAIN),
                            (0.5, ANY_HUE, (0.0, 0.08), (0.8, 0.95), PLAIN))
WOODS: tuple[Style, ...] = ((1.0, (0.04, 0.12), (0.3, 0.75), (0.25, 0.8), WOOD),)
FURNITURE: tuple[Style, ...] = ((0.45, (0.04, 0.12), (0.3, 0.75), (0.25, 0.8), WOOD),
                                (0.35, ANY_HUE, (0.0, 0.1), (0.1, 0.95), PLAIN),   # painted
                                (0.2, ANY_HUE, (0.3, 0.8), (0.3, 0.85), PLAIN))    # coloured
FABRICS: tuple[Style, ...] = ((1.0, ANY_HUE, (0.15, 0.75), (0.2, 0.85), FABRIC),)
OBJECTS: tuple[Style, ...] = ((0.3, (0.07, 0.1), (0.4, 0.6), (0.55, 0.75), PLAIN),  # cardboard
                              (0.7, ANY_HUE, (0.3, 0.95), (0.25, 0.95), PLAIN))


def hsv(rng: np.random.Generator, hue: Range, saturation: Range, value: Range) -> np.ndarray:
    """An RGB colour from uniform HSV ranges (hue wraps around 1)."""
    return np.array(colorsys.hsv_to_rgb(rng.uniform(*hue) % 1.0, rng.uniform(*saturation),
                                        rng.uniform(*value)))


def draw(rng: np.random.Generator, styles: tuple[Style, ...]) -> tuple[np.ndarray, int]:
    """(colour, material) from a mixture of styles."""
    weights = np.array([style[0] for style in styles])
    _, hue, saturation, value, material = styles[rng.choice(len(styles),
                                                            p=weights / weights.sum())]
    return hsv(rng, hue, saturation, value), material


def pick_color(rng: np.random.Generator, styles: tuple[Style, ...]) -> np.ndarray:
    return draw(rng, styles)[0]
