"""The picture as each stage draws it: upscaled, with the patch grid, per-patch colours, boxes and dots.

Textures are the image upscaled by an integer ``scale`` (see :mod:`viz.app.scene`): pixel ``u`` maps to
texel ``(u + 0.5) * scale - 0.5``. Every function returns a new array.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from viz.trace import colors

if TYPE_CHECKING:
    from viz.trace.trace import Trace

OVERLAY_ALPHA = 0.6  # of the variance and score overlays over the picture
SELECTED = np.array([255, 220, 0], dtype=np.uint8)  # the clicked patch and its best point patches
GRID = np.array([255, 255, 255], dtype=np.uint8)


def upscale(image: np.ndarray, scale: int, *, smooth: bool) -> np.ndarray:
    if scale == 1:
        return np.ascontiguousarray(image)
    height, width = image.shape[:2]
    interpolation = cv2.INTER_LINEAR if smooth else cv2.INTER_NEAREST
    return cv2.resize(image, (width * scale, height * scale), interpolation=interpolation)


def patch_colors(values: np.ndarray, layout, s: int, scale: int) -> np.ndarray:
    """(Hs, Ws, 3) uint8 Figure 1a colours of a (h_s, w_s) per-patch map, normalised per scale."""
    size = layout.patch_pixels(s) * scale
    rgb = colors.uncertainty_colors(colors.normalize(values))
    return np.repeat(np.repeat(rgb, size, axis=0), size, axis=1)


def best_score_colors(trace: Trace, scale: int) -> np.ndarray:
    """(Hs, Ws, 3) uint8: each finest patch's best final similarity over the valid nodes."""
    layout, scores = trace.layout, trace.output.uhmm.scores
    valid = trace.node_masks
    finest = scores[: layout.offsets[1], valid] if valid.any() else np.zeros((layout.offsets[1], 1))
    best = finest.max(axis=1).reshape(layout.grid_shapes[0])  # (h0, w0)
    size = layout.patch_pixels(0) * scale
    rgb = colors.similarity_colors(colors.normalize(best))
    return np.repeat(np.repeat(rgb, size, axis=0), size, axis=1)


def blend(base: np.ndarray, overlay: np.ndarray, alpha: float = OVERLAY_ALPHA) -> np.ndarray:
    return cv2.addWeighted(overlay, alpha, base, 1.0 - alpha, 0.0)


def draw_grid(texture: np.ndarray, layout, s: int, scale: int) -> np.ndarray:
    """A copy with the patch grid of scale ``s``: lines on the first texel row / column of each patch."""
    out = texture.copy()
    size = layout.patch_pixels(s) * scale
    out[::size] = (out[::size] // 2 + GRID // 2).astype(np.uint8)
    out[:, ::size] = (out[:, ::size] // 2 + GRID // 2).astype(np.uint8)
    return out


def draw_boxes(
    texture: np.ndarray,
    boxes: np.ndarray,
    correct: np.ndarray | None,
    scale: int,
    *,
    color: np.ndarray | None = None,
    thickness: int = 1,
    item_colors: np.ndarray | None = None,
) -> np.ndarray:
    """A copy with rectangle outlines around (n, 4) ``[u0, v0, u1, v1)`` pixel-centre boxes: green /
    red by ``correct``, else each box's (n, 3) ``item_colors``, else all in ``color``."""
    out = texture.copy()
    box_colors = colors.correctness_colors(correct) if correct is not None else item_colors
    for i, (u0, v0, u1, v1) in enumerate(np.asarray(boxes, dtype=np.int64)):
        rgb = color if box_colors is None else box_colors[i]
        top_left = (int(u0 * scale), int(v0 * scale))
        bottom_right = (int(u1 * scale) - 1, int(v1 * scale) - 1)
        cv2.rectangle(out, top_left, bottom_right, tuple(int(c) for c in rgb), thickness)
    return out


def draw_dots(
    texture: np.ndarray,
    pixels: np.ndarray,
    correct: np.ndarray | None,
    scale: int,
    *,
    item_colors: np.ndarray | None = None,
) -> np.ndarray:
    """A copy with a square dot per (n, 2) pixel, green where ``correct`` else red, or in each dot's
    (n, 3) ``item_colors`` when ``correct`` is None (vectorised)."""
    out = texture.copy()
    if len(pixels) == 0:
        return out
    height, width = out.shape[:2]
    centres = np.rint((np.asarray(pixels, dtype=np.float64) + 0.5) * scale - 0.5).astype(np.int64)
    radius = max(1, scale // 2 + 1)
    offsets = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(offsets, offsets)
    u = np.clip(centres[:, 0, None] + du.ravel(), 0, width - 1)  # (n, (2r+1)^2)
    v = np.clip(centres[:, 1, None] + dv.ravel(), 0, height - 1)
    dot_colors = colors.correctness_colors(correct) if correct is not None else np.asarray(item_colors)
    out[v, u] = dot_colors[:, None]
    return out


__all__ = [
    "OVERLAY_ALPHA",
    "SELECTED",
    "blend",
    "best_score_colors",
    "draw_boxes",
    "draw_dots",
    "draw_grid",
    "patch_colors",
    "upscale",
]
