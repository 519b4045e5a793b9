"""Triangle soups for the procedural rooms: textured quads, boxes and cylinders into one :class:`SceneMesh`.

World frame: metres, z up. The mesh is a triangle soup with, per triangle, three corners, three shading
normals, three texture coordinates (finest-level texels), a texture id, a tint and its texel density (for
the renderer's mip selection). :mod:`b23d.data.synth.scene` lays out the rooms with these primitives;
this module knows nothing of rooms and imports only :mod:`b23d.data.synth.textures`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from b23d.data.synth.textures import TEXTURE_SIZE


@dataclass(frozen=True)
class SceneMesh:
    corners: np.ndarray  # (T, 3, 3) float32 triangle corners, world frame
    normals: np.ndarray  # (T, 3, 3) float32 unit shading normals per corner (outward)
    texcoords: np.ndarray  # (T, 3, 2) float32 texture coordinates per corner, finest-level texels
    texture: np.ndarray  # (T,) int32 texture id
    tint: np.ndarray  # (T, 3) float32 colour multiplier
    texel_density: np.ndarray  # (T,) float32 texels per metre

    def __len__(self) -> int:
        return len(self.texture)

    @property
    def areas(self) -> np.ndarray:
        """(T,) triangle areas in m^2."""
        c = self.corners.astype(np.float64)
        return 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)


@dataclass(frozen=True)
class Material:
    texture: int
    density: float  # texels per metre
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


class MeshBuilder:
    """Accumulates textured quads, boxes and cylinders into a :class:`SceneMesh`."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self._parts: list[tuple[np.ndarray, ...]] = []

    def quad(
        self,
        origin: np.ndarray,
        right: np.ndarray,
        down: np.ndarray,
        material: Material,
        picture_size: int | None = None,
    ) -> None:
        """A parallelogram seen from its front: ``origin`` is its top-left corner, ``right`` / ``down`` its
        edges as a viewer in front sees them, so the front normal is ``-(right x down)``.

        Surface textures tile at ``material.density`` from a random offset; with ``picture_size`` the
        picture is stretched once over the quad.
        """
        origin, right, down = (np.asarray(a, np.float64) for a in (origin, right, down))
        corners = np.stack([origin, origin + right, origin + right + down, origin + down])  # (4, 3)
        normal = -np.cross(right, down)
        normal /= np.linalg.norm(normal)
        if picture_size is None:
            start = self.rng.uniform(0, 4096, 2)
            size = np.array([np.linalg.norm(right), np.linalg.norm(down)]) * material.density
            density = material.density
        else:
            start = np.zeros(2)
            size = np.array([picture_size - 1.0, picture_size - 1.0])
            density = picture_size / max(np.linalg.norm(right), np.linalg.norm(down))
        uv = start + np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * size  # (4, 2)
        # Counter-clockwise seen from the front, so the geometric normal agrees with the shading one.
        self._add(corners, np.repeat(normal[None], 4, 0), uv, material, density, [(0, 2, 1), (0, 3, 2)])

    def box(
        self,
        centre: np.ndarray,
        size: np.ndarray,
        material: Material,
        yaw: float = 0.0,
        front: Material | None = None,
        picture_size: int = TEXTURE_SIZE,
    ) -> None:
        """Axis-aligned box (before ``yaw`` about z) centred at ``centre``; ``front`` pictures its -y face."""
        sx, sy, sz = np.asarray(size, np.float64) / 2
        rot = yaw_matrix(yaw)
        c = np.asarray(centre, np.float64)

        def world(p):
            return c + rot @ np.asarray(p, np.float64)

        def edge(v):
            return rot @ np.asarray(v, np.float64)

        # (top-left corner, right, down) per face as seen from outside.
        faces = {
            "+x": ((sx, -sy, sz), (0, 2 * sy, 0), (0, 0, -2 * sz)),
            "-x": ((-sx, sy, sz), (0, -2 * sy, 0), (0, 0, -2 * sz)),
            "+y": ((sx, sy, sz), (-2 * sx, 0, 0), (0, 0, -2 * sz)),
            "-y": ((-sx, -sy, sz), (2 * sx, 0, 0), (0, 0, -2 * sz)),
            "+z": ((-sx, sy, sz), (2 * sx, 0, 0), (0, -2 * sy, 0)),
            "-z": ((-sx, -sy, -sz), (2 * sx, 0, 0), (0, 2 * sy, 0)),
        }
        for name, (corner, right, down) in faces.items():
            if name == "-y" and front is not None:
                self.quad(world(corner), edge(right), edge(down), front, picture_size=picture_size)
            else:
                self.quad(world(corner), edge(right), edge(down), material)

    def cylinder(
        self, base: np.ndarray, radius: float, height: float, material: Material, cap: Material | None = None
    ) -> None:
        """Upright cylinder standing on ``base`` with smooth side normals and a flat top."""
        segments = max(12, int(2 * np.pi * radius / 0.02))
        segments = min(segments, 48)
        angles = np.linspace(0, 2 * np.pi, segments + 1)
        ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], 1)  # (S+1, 3)
        b = np.asarray(base, np.float64)
        bottom, top = b + radius * ring, b + radius * ring + [0, 0, height]
        start = self.rng.uniform(0, 4096, 2)
        u = start[0] + angles * radius * material.density
        v_top, v_bottom = start[1], start[1] + height * material.density
        for i in range(segments):
            corners = np.stack([top[i], top[i + 1], bottom[i + 1], bottom[i]])  # a quad seen from outside
            normals = np.stack([ring[i], ring[i + 1], ring[i + 1], ring[i]])
            uv = np.array([[u[i], v_top], [u[i + 1], v_top], [u[i + 1], v_bottom], [u[i], v_bottom]])
            self._add(corners, normals, uv, material, material.density, [(0, 2, 1), (0, 3, 2)])
        cap = cap or material
        centre = b + [0, 0, height]
        uv_ring = ring[:, :2] * radius * cap.density + 2048
        for i in range(segments):
            corners = np.stack([centre, top[i], top[i + 1]])
            uv = np.stack([np.full(2, 2048.0), uv_ring[i], uv_ring[i + 1]])
            self._add(corners, np.repeat([[0.0, 0.0, 1.0]], 3, 0), uv, cap, cap.density, [(0, 1, 2)])

    def _add(self, corners, normals, uv, material: Material, density: float, triangles) -> None:
        idx = np.asarray(triangles)
        n = len(idx)
        self._parts.append(
            (
                corners[idx],
                normals[idx],
                uv[idx],
                np.full(n, material.texture),
                np.repeat([material.tint], n, 0),
                np.full(n, density),
            )
        )

    def build(self) -> SceneMesh:
        columns = [np.concatenate(c) for c in zip(*self._parts, strict=True)]
        return SceneMesh(
            corners=columns[0].astype(np.float32),
            normals=columns[1].astype(np.float32),
            texcoords=columns[2].astype(np.float32),
            texture=columns[3].astype(np.int32),
            tint=columns[4].astype(np.float32),
            texel_density=columns[5].astype(np.float32),
        )


def yaw_matrix(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


__all__ = ["Material", "MeshBuilder", "SceneMesh", "yaw_matrix"]
