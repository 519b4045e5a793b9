"""Lambertian shading: ambient + a sky-like directional light + point lights with inverse-square falloff.

Textures are sRGB; with a 2.2 gamma, ``srgb(albedo_linear * E) = albedo_srgb * E ** (1 / 2.2)``, so the
shaded colour is the texture value times a gamma-encoded irradiance and no per-texel linearisation is needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAMMA = 2.2


@dataclass(frozen=True)
class Lighting:
    ambient: float
    light_positions: np.ndarray  # (L, 3) float32 point lights, world frame
    light_intensities: np.ndarray  # (L,) float32, irradiance at 1 m facing the light
    sun_direction: np.ndarray  # (3,) float32 unit vector towards the directional light
    sun_intensity: float


def irradiance(
    points: np.ndarray, normals: np.ndarray, lighting: Lighting, lit: np.ndarray | None = None
) -> np.ndarray:
    """Irradiance at surface points (component-major arrays: one contiguous row per coordinate).

    Args:
        points: (3, N) world positions.
        normals: (3, N) unit normals on the side being lit.
        lighting: the scene's lights.
        lit: optional (L, N) visibility of each point light in [0, 1] (0 = in its shadow).
    Returns:
        (N,) float32 irradiance (about 1 for a surface well lit from the front).
    """
    sun = lighting.sun_direction
    e = lighting.ambient + lighting.sun_intensity * np.clip(
        sun[0] * normals[0] + sun[1] * normals[1] + sun[2] * normals[2], 0.0, None
    )
    for i, (position, power) in enumerate(
        zip(lighting.light_positions, lighting.light_intensities, strict=True)
    ):
        dx, dy, dz = position[0] - points[0], position[1] - points[1], position[2] - points[2]  # (N,) each
        dist2 = dx * dx + dy * dy + dz * dz
        facing = dx * normals[0] + dy * normals[1] + dz * normals[2]  # cos * distance
        contribution = power * np.clip(facing, 0.0, None) / (np.sqrt(dist2) * np.maximum(dist2, 0.05))
        e = e + (contribution if lit is None else contribution * lit[i])
    return e.astype(np.float32)


def shade(albedo: np.ndarray, tint: np.ndarray, e: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """(N, 3) float32 sRGB in [0, 255] from (N, 3) texture values, (3, N) tints and (N,) irradiance."""
    gain = (np.maximum(e, 0.0) * exposure) ** np.float32(1.0 / GAMMA)  # (N,)
    return np.clip(albedo * (tint * gain).T, 0.0, 255.0)
