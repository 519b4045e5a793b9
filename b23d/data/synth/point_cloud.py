"""The scene's coloured point cloud (RGB-D Scenes V2's ``pc/XX.ply``): area-uniform samples on the mesh."""

from __future__ import annotations

import numpy as np

from b23d.data.synth.scene import Scene
from b23d.data.synth.shading import irradiance, shade
from b23d.data.synth.textures import TextureLibrary

VIEW_FOOTPRINT = 0.003  # metres per pixel the colours are filtered for (a view from ~1.7 m)


def sample_scene_cloud(
    scene: Scene, library: TextureLibrary, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniformly distributed over the surface area, shaded as the renderer shades them.

    Returns (count, 3) float32 world points and (count, 3) uint8 RGB colours.
    """
    mesh = scene.mesh
    area = mesh.areas
    tri = rng.choice(len(area), size=count, p=area / area.sum())  # (P,)
    # Uniform barycentric coordinates: fold the unit square onto the triangle.
    a, b = rng.random(count), rng.random(count)
    fold = a + b > 1
    a[fold], b[fold] = 1 - a[fold], 1 - b[fold]
    weights = np.stack([1 - a - b, a, b], axis=1)[:, :, None].astype(np.float32)  # (P, 3, 1)
    points = (mesh.corners[tri] * weights).sum(1)  # (P, 3)
    normals = (mesh.normals[tri] * weights).sum(1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    texcoords = (mesh.texcoords[tri] * weights).sum(1)
    level = np.log2(np.maximum(VIEW_FOOTPRINT * mesh.texel_density[tri], 1e-3))
    albedo = library.sample(mesh.texture[tri], texcoords.T, level)
    colour = shade(albedo, mesh.tint[tri].T, irradiance(points.T, normals.T, scene.lighting))
    return points.astype(np.float32), np.rint(colour).astype(np.uint8)
