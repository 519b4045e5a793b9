"""Sensor models: a Kinect-v1-like structured-light depth camera and a consumer colour camera.

Depth (after Khoshelham & Elberink 2012 and the ICL-NUIM noise model, re-derived here): the sensor measures
disparity ``d = b f / z``; Gaussian disparity noise (spatially correlated, as block matching is) gives the
axial error ``sigma_z = z^2 sigma_d / (b f)`` ~ 1.5 mm z^2 and 1/8-pixel disparity quantisation gives the
depth steps. Lateral jitter makes edges ragged. Holes: surfaces the projector cannot see (its shadow beside
foreground edges), grazing angles, depth discontinuities, random dropouts, and out-of-range depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np


@dataclass(frozen=True)
class KinectModel:
    baseline: float = 0.075  # metres, projector to IR camera
    axial_sigma: float = 0.0015  # metres of depth noise at 1 m (grows with z^2)
    subpixel: int = 8  # disparity quantisation steps per pixel
    lateral_sigma: float = 0.35  # pixels of lateral jitter
    min_depth: float = 0.45
    max_depth: float = 8.0
    grazing_cos: tuple[float, float] = (0.08, 0.25)  # always lost below, fading out up to
    edge_jump: float = 0.03  # metres (times z) of neighbour depth difference that breaks the match
    edge_drop: float = 0.6  # probability of losing an edge pixel
    dropout: float = 0.004  # fraction of pixels in random dropout blobs
    speckle: float = 0.0005  # fraction of isolated lost pixels (more at long range)


def kinect_depth(
    depth: np.ndarray,
    incidence: np.ndarray,
    projector_visible: np.ndarray | None,
    focal: float,
    rng: np.random.Generator,
    model: KinectModel = KinectModel(),
) -> np.ndarray:
    """Corrupt an exact depth map as a Kinect v1 would.

    Args:
        depth: (H, W) float32 exact z-depth in metres, 0 = no surface.
        incidence: (H, W) |cos| between ray and surface normal.
        projector_visible: (H, W) bool, surface sees the projector (None: no projector shadows).
        focal: focal length in pixels at this image size (disparity scales with it).
        rng: the frame's generator.
    Returns:
        (H, W) float32 metres, 0 = invalid.
    """
    h, w = depth.shape
    scale = focal / 585.0  # noise figures are per pixel of a 640x480 Kinect; keep them per metre

    # 1. Lateral jitter: each pixel reads depth (and incidence) from a slightly displaced position.
    jitter = rng.standard_normal((2, h, w), dtype=np.float32) * np.float32(model.lateral_sigma * scale)
    jitter[0] += np.arange(w, dtype=np.float32)
    jitter[1] += np.arange(h, dtype=np.float32)[:, None]
    sampled = cv2.remap(
        np.dstack([depth, incidence]),
        jitter[0],
        jitter[1],
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_REPLICATE,
    )
    z, incidence = sampled[:, :, 0], sampled[:, :, 1]

    # 2. Disparity noise (correlated over a few pixels, as block matching is) and quantisation.
    bf = model.baseline * focal  # pixel metres
    sigma_d = model.axial_sigma * bf  # disparity sigma that gives axial_sigma at 1 m
    coarse = rng.standard_normal((max(h // 4, 1), max(w // 4, 1)), dtype=np.float32)
    correlated = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)  # std ~2/3 after interpolation
    white = rng.standard_normal((h, w), dtype=np.float32)
    disparity = bf / np.maximum(z, 1e-3) + np.float32(sigma_d) * (1.2 * correlated + 0.6 * white)
    step = np.float32(scale / model.subpixel)  # a disparity step is 1/8 of a 640x480 pixel
    disparity = np.maximum(np.round(disparity / step), 1.0) * step
    noisy = np.float32(bf) / disparity

    # 3. Holes.
    uniform = rng.random((3, h, w), dtype=np.float32)
    keep = (z >= model.min_depth) & (z <= model.max_depth) & (noisy <= model.max_depth)
    if projector_visible is not None:
        keep &= projector_visible
    lo, hi = model.grazing_cos
    keep &= uniform[0] < (incidence - lo) / (hi - lo)
    jump = _neighbour_jump(depth)
    keep &= (jump <= model.edge_jump * np.maximum(depth, 0.5)) | (uniform[1] >= model.edge_drop)
    keep &= ~_blobs(rng, (h, w), model.dropout)
    keep &= uniform[2] >= model.speckle + 0.004 * (np.minimum(z, 8.0) / 8.0) ** 2
    return np.where(keep, noisy, 0.0).astype(np.float32)


def colour_camera(colour: np.ndarray, rng: np.random.Generator, exposure: float = 1.0) -> np.ndarray:
    """(H, W, 3) float sRGB in [0, 255] -> (H, W, 3) uint8: lens blur, vignetting, shot-like noise."""
    h, w = colour.shape[:2]
    image = cv2.GaussianBlur(colour, (0, 0), sigmaX=0.6 * max(w / 640.0, 0.25))
    image *= _vignette(h, w) * np.float32(exposure)
    noise = rng.standard_normal(image.shape, dtype=np.float32)
    image += noise * (1.0 + 0.1 * np.sqrt(image))
    return np.clip(image + 0.5, 0, 255).astype(np.uint8)


@lru_cache(maxsize=4)
def _vignette(h: int, w: int) -> np.ndarray:
    y, x = np.ogrid[0:h, 0:w]
    r2 = ((x - (w - 1) / 2) / (w / 2)) ** 2 + ((y - (h - 1) / 2) / (h / 2)) ** 2
    return (1.0 - 0.12 * r2).astype(np.float32)[..., None]


def _neighbour_jump(depth: np.ndarray) -> np.ndarray:
    """(H, W) largest absolute depth difference to a 4-neighbour."""
    padded = np.pad(depth, 1, mode="edge")
    centre = padded[1:-1, 1:-1]
    return np.max(
        np.stack(
            [
                np.abs(centre - padded[:-2, 1:-1]),
                np.abs(centre - padded[2:, 1:-1]),
                np.abs(centre - padded[1:-1, :-2]),
                np.abs(centre - padded[1:-1, 2:]),
            ]
        ),
        axis=0,
    )


def _blobs(rng: np.random.Generator, shape: tuple[int, int], fraction: float) -> np.ndarray:
    """(H, W) bool: about ``fraction`` of the image in small irregular blobs."""
    h, w = shape
    coarse = rng.random((max(h // 8, 1), max(w // 8, 1)), dtype=np.float32)
    field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    field += 0.15 * rng.random((h, w), dtype=np.float32)
    if fraction <= 0:
        return np.zeros(shape, bool)
    return field > np.quantile(field[::3, ::3], 1.0 - fraction)  # a subsample estimates the quantile
