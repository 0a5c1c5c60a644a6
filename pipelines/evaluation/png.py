"""A dependency-free PNG writer and a per-frame error plot rendered with numpy.

Enough for an at-a-glance figure: axes, grid, tick labels in a 3x5 pixel font, the error
curve and its RMSE as a horizontal line. Exact bytes for exact inputs (zlib level 9).
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from pipelines.reconstruction.atomic import write_bytes_atomic

GLYPHS = {  # 3x5 bitmaps, rows top to bottom
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111",
    "3": "111001111001111", "4": "101101111001001", "5": "111100111001111",
    "6": "111100111101111", "7": "111001010010010", "8": "111101111101111",
    "9": "111101111001111", ".": "000000000000010", "-": "000000111000000",
}
WHITE, BLACK, GREY = (255, 255, 255), (0, 0, 0), (220, 220, 220)
BLUE, RED = (31, 90, 180), (200, 40, 40)


def encode_png(image: np.ndarray) -> bytes:
    """8-bit RGB (H, W, 3) array -> PNG bytes."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width = image.shape[:2]
    raw = b"".join(b"\x00" + row.tobytes() for row in image)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def _text(image: np.ndarray, text: str, x: int, y: int, scale: int = 2) -> None:
    """Draw `text` with its top-left corner at (x, y)."""
    for k, char in enumerate(text):
        bits = np.array([int(b) for b in GLYPHS[char]], dtype=bool).reshape(5, 3)
        block = np.kron(bits, np.ones((scale, scale), dtype=bool))
        x0 = x + k * 4 * scale
        region = image[y:y + block.shape[0], x0:x0 + block.shape[1]]
        region[block[:region.shape[0], :region.shape[1]]] = BLACK


def _polyline(image: np.ndarray, xs: np.ndarray, ys: np.ndarray, color: tuple) -> None:
    """Draw connected segments by dense sampling (2-pixel wide)."""
    for (x0, y0), (x1, y1) in zip(zip(xs[:-1], ys[:-1]), zip(xs[1:], ys[1:])):
        steps = int(max(abs(x1 - x0), abs(y1 - y0))) + 2
        for dx in (0, 1):
            px = np.round(np.linspace(x0, x1, steps)).astype(int) + dx
            py = np.round(np.linspace(y0, y1, steps)).astype(int)
            keep = (px >= 0) & (px < image.shape[1]) & (py >= 0) & (py < image.shape[0])
            image[py[keep], px[keep]] = color


def _nice_step(span: float, ticks: int = 5) -> float:
    raw = max(span, 1e-12) / ticks
    power = 10 ** np.floor(np.log10(raw))
    return float(min((m * power for m in (1, 2, 5, 10) if m * power >= raw)))


def _label(value: float, step: float) -> str:
    decimals = max(0, int(-np.floor(np.log10(step)))) if step < 1 else 0
    return f"{value:.{decimals}f}"


def render_error_plot(frames: np.ndarray, errors: np.ndarray, rmse: float,
                      width: int = 640, height: int = 360) -> np.ndarray:
    """Per-frame error (y, metres) against frame index (x), RMSE in red; an RGB array."""
    image = np.full((height, width, 3), WHITE, dtype=np.uint8)
    left, right, top, bottom = 70, width - 20, 20, height - 40
    x_max = max(float(frames.max()), 1.0)
    y_step = _nice_step(max(float(errors.max()), rmse))
    y_max = y_step * np.ceil(max(float(errors.max()), rmse) / y_step + 1e-9)

    def to_x(value: object) -> np.ndarray:
        return left + (right - left) * np.asarray(value, float) / x_max

    def to_y(value: object) -> np.ndarray:
        return bottom - (bottom - top) * np.asarray(value, float) / y_max
    for value in np.arange(0, y_max + y_step / 2, y_step):
        row = int(round(float(to_y(value))))
        image[row, left:right] = GREY
        label = _label(value, y_step)
        _text(image, label, left - 8 - len(label) * 8, row - 5)
    x_step = _nice_step(x_max)
    for value in np.arange(0, x_max + x_step / 2, x_step):
        column = int(round(float(to_x(value))))
        image[top:bottom, column] = GREY
        label = _label(value, x_step)
        _text(image, label, column - len(label) * 4, bottom + 10)
    image[top:bottom + 1, left] = BLACK
    image[bottom, left:right + 1] = BLACK
    _polyline(image, to_x([0, x_max]), to_y([rmse, rmse]), RED)
    _polyline(image, to_x(frames), to_y(errors), BLUE)
    return image


def write_error_plot(path: str | Path, frames: np.ndarray, errors: np.ndarray,
                     rmse: float) -> None:
    """Render the per-frame error plot and write it as PNG, atomically."""
    write_bytes_atomic(path, encode_png(render_error_plot(np.asarray(frames, float),
                                                          np.asarray(errors, float), rmse)))
