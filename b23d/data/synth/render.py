"""CPU ray-cast renderer: open3d's ``RaycastingScene`` on rays built with the project's pixel convention.

Rays are ``R @ K^-1 (u, v, 1)`` for integer pixel centres ``(u, v)`` (not open3d's ``create_rays_pinhole``,
which shoots through ``u + 0.5``). The direction's camera-frame z component is 1, so the hit distance
``t_hit`` is directly the z-depth a depth camera reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from b23d.data.synth.config import CameraIntrinsics
from b23d.data.synth.scene import Scene
from b23d.data.synth.shading import irradiance, shade
from b23d.data.synth.textures import TextureLibrary
from b23d.geometry import backproject, pixel_grid

SURFACE_OFFSET = 2e-3  # metres: secondary rays start this far off the surface to miss it
SHADOW_BLOCK = 3  # shadow rays for one pixel in SHADOW_BLOCK x SHADOW_BLOCK


@dataclass(frozen=True)
class RenderedFrame:
    """One noise-free view; pixels without a surface have depth 0."""

    colour: np.ndarray  # (H, W, 3) float32 sRGB in [0, 255]
    depth: np.ndarray  # (H, W) float32 z-depth in metres, 0 where the ray hit nothing
    incidence: np.ndarray  # (H, W) float32 |cos| of the angle between the ray and the surface normal
    projector_visible: np.ndarray | None  # (H, W) bool: the surface point sees the IR projector


class Renderer:
    """Renders colour and depth of one scene for a fixed camera."""

    def __init__(
        self,
        scene: Scene,
        library: TextureLibrary,
        camera: CameraIntrinsics,
        shadows: bool = True,
        threads: int = 0,
    ):
        """``threads``: ray-casting threads (0: one per core)."""
        self.scene = scene
        self.threads = threads
        self.library = library
        self.camera = camera
        self.shadows = shadows
        mesh = scene.mesh
        self._raycaster = o3d.t.geometry.RaycastingScene()
        vertices = mesh.corners.reshape(-1, 3)
        triangles = np.arange(len(vertices), dtype=np.uint32).reshape(-1, 3)
        self._raycaster.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
        uv = pixel_grid(camera.height, camera.width)  # (H*W, 2) pixel centres
        # Camera-frame ray directions (x, y, 1), kept as contiguous rows for per-pixel maths.
        directions = backproject(uv, np.ones(len(uv)), camera.matrix).astype(np.float32)  # (H*W, 3)
        self._ray_x = np.ascontiguousarray(directions[:, 0])  # (H*W,)
        self._ray_y = np.ascontiguousarray(directions[:, 1])
        # One gather per pixel fetches everything a hit needs: corner-0 attributes and the two edge
        # differences for barycentric interpolation (normal xyz, texture uv), then tint, density, texture.
        corner = np.concatenate([mesh.normals, mesh.texcoords], axis=2)  # (T, 3, 5)
        table = [corner[:, 0], corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0], mesh.tint,
                 mesh.texel_density[:, None], mesh.texture[:, None].astype(np.float32)]  # fmt: skip
        self._table = np.ascontiguousarray(np.concatenate(table, axis=1).T, np.float32)  # (20, T)

    def render(self, camera_to_world: np.ndarray, projector_baseline: float | None = None) -> RenderedFrame:
        """Render the view of a (4, 4) camera-to-world pose (OpenCV axes: x right, y down, z forward).

        ``projector_baseline`` (metres along the camera's x axis) also finds the surface points that the
        structured-light projector of a Kinect-like sensor cannot see (its shadows become depth holes).
        """
        h, w = self.camera.height, self.camera.width
        rotation = camera_to_world[:3, :3].astype(np.float32)
        origin = camera_to_world[:3, 3].astype(np.float32)
        ray = rotation[:, :1] * self._ray_x + rotation[:, 1:2] * self._ray_y + rotation[:, 2:]  # (3, N) world
        rays = np.empty((h * w, 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = ray.T
        hits = self._raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.threads)
        depth = hits["t_hit"].numpy()  # (N,) z-depth, inf where nothing was hit
        miss = ~np.isfinite(depth)
        # Closed rooms leave (almost) no misses: compute on every pixel, blank the misses at the end.
        depth[miss] = 0.0
        tri = hits["primitive_ids"].numpy()  # (N,)
        tri[miss] = 0
        bary = hits["primitive_uvs"].numpy().T  # (2, N) weights of corners 1 and 2
        points = origin[:, None] + depth * ray  # (3, N)

        # 1. Interpolate the triangle attributes at the hits.
        row = np.take(self._table, tri, axis=1)  # (20, N)
        attributes = row[0:5] + bary[0] * row[5:10] + bary[1] * row[10:15]  # (5, N)
        normals = attributes[:3]  # (3, N)
        ray_length = np.sqrt((ray * ray).sum(0))  # (N,)
        cos = (normals * ray).sum(0)
        # Unit length, on the side the camera sees.
        normals *= np.where(cos > 0, -1.0, 1.0).astype(np.float32) / np.sqrt((normals * normals).sum(0))
        geometric = hits["primitive_normals"].numpy().T  # (3, N) unit, 0 for misses
        incidence = np.abs((geometric * ray).sum(0)) / ray_length  # (N,)

        # 2. Texture at the mip level log2(texels per pixel footprint); footprint ~ z / f, wider when grazing.
        footprint = depth / self.camera.fx / np.maximum(incidence, 0.3)
        level = np.log2(np.maximum(footprint * row[18], 1e-3))
        albedo = self.library.sample(row[19].astype(np.int32), attributes[3:5], level)  # (N, 3)

        # 3. Lambertian shading with point-light shadows.
        lighting = self.scene.lighting
        lit = None
        if self.shadows and len(lighting.light_positions):
            lit = self._light_visibility(points, normals)
        colour = shade(albedo, row[15:18], irradiance(points, normals, lighting, lit))  # (N, 3)
        colour[miss] = 0.0

        depth_image = depth.reshape(h, w)
        visible = None
        if projector_baseline is not None:
            visible = projector_visibility(depth_image, self.camera.fx, projector_baseline)
        return RenderedFrame(
            colour=colour.reshape(h, w, 3),
            depth=depth_image,
            incidence=incidence.reshape(h, w),
            projector_visible=visible,
        )

    def _light_visibility(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(L, N) float32 in [0, 1]: how much each point light reaches the points (3, N).

        Shadow rays are cast from one pixel per 3x3 block and the result interpolated bilinearly: light
        visibility varies slowly across an image, and the interpolation softens shadow edges as the
        penumbra of a real lamp does.
        """
        h, w = self.camera.height, self.camera.width
        positions = self.scene.lighting.light_positions
        rows = np.minimum(np.arange(0, h, SHADOW_BLOCK) + SHADOW_BLOCK // 2, h - 1)
        cols = np.minimum(np.arange(0, w, SHADOW_BLOCK) + SHADOW_BLOCK // 2, w - 1)
        start = (points + SURFACE_OFFSET * normals).reshape(3, h, w)[:, rows][:, :, cols]  # (3, hb, wb)
        start = start.reshape(3, -1).T  # (B, 3)
        blocked = self.occluded(start, positions[:, None, :] - start[None])  # (L, B)
        lit = (~blocked).astype(np.float32).T.reshape(len(rows), len(cols), len(positions))
        lit = cv2.resize(lit, (w, h), interpolation=cv2.INTER_LINEAR).reshape(h * w, len(positions))
        return lit.T

    def occluded(self, start: np.ndarray, towards: np.ndarray) -> np.ndarray:
        """(K, M) bool: is the segment from ``start`` (M, 3) to ``start + towards[k]`` (K, M, 3) blocked?"""
        k, m = towards.shape[:2]
        rays = np.empty((k, m, 6), np.float32)
        rays[:, :, :3] = start
        rays[:, :, 3:] = towards
        tensor = o3d.core.Tensor.from_numpy(rays.reshape(-1, 6))
        blocked = self._raycaster.test_occlusions(tensor, tfar=1.0, nthreads=self.threads)
        return blocked.numpy().reshape(k, m)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance from (N, 3) world points to the nearest triangle."""
        query = o3d.core.Tensor(np.asarray(points, np.float32))
        return self._raycaster.compute_distance(query).numpy()


def projector_visibility(depth: np.ndarray, focal: float, baseline: float) -> np.ndarray:
    """(H, W) bool: which pixels' surface points a projector ``baseline`` metres to the camera's right sees.

    Camera and projector form a rectified pair, so a point's projector column is ``u - f b / z``. Along a
    row, visible surfaces keep that column increasing; a pixel whose projector column is not below every
    projector column to its right lies behind a nearer surface as the projector sees it: its shadow.
    """
    h, w = depth.shape
    u = np.arange(w, dtype=np.float32)
    with np.errstate(divide="ignore"):
        column = np.where(depth > 0, u - focal * baseline / depth, np.inf).astype(np.float32)  # (H, W)
    right_min = np.minimum.accumulate(column[:, ::-1], axis=1)[:, ::-1]  # min over u' >= u
    right_min = np.concatenate([right_min[:, 1:], np.full((h, 1), np.inf, np.float32)], axis=1)  # u' > u
    return (column < right_min) & (depth > 0)
