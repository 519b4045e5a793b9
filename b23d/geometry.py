"""Rigid transforms and the pinhole camera, with one pixel convention for the whole project.

Pixel convention (OpenCV's): the pixel in column ``u`` and row ``v`` of an image array covers
``[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)``, so its centre sits at the integer coordinate ``(u, v)``.
A 3D point ``(x, y, z)`` in the camera frame (x right, y down, z forward) projects to
``u = fx * x / z + cx``, ``v = fy * y / z + cy``. ``cv2.solvePnPRansac`` uses the same convention, so
no half-pixel shift is needed anywhere. (open3d's ``create_rays_pinhole`` uses ``u + 0.5``: the
renderer therefore builds its own rays.)

Resizing an image by a factor ``s`` (``cv2.resize`` / ``align_corners=False``) maps a coordinate ``u`` to
``(u + 0.5) * s - 0.5``; :func:`scale_intrinsics` applies exactly that to ``K``.

Every function here works on NumPy arrays and on torch tensors alike (only operators and methods the two
share are used), so data code and model code share one implementation.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

Array = TypeVar("Array")  # np.ndarray or torch.Tensor


class NotRigidError(ValueError):
    """A 4x4 matrix that is not a rigid transform (rotation not orthonormal or det != 1, bad last row)."""


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Stack a (3, 3) rotation and a (3,) translation into a (4, 4) float64 transform."""
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = np.asarray(translation).reshape(3)
    return transform


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, using R^T rather than a general matrix inverse."""
    transform = np.asarray(transform, dtype=np.float64)
    rotation_t = transform[:3, :3].T
    return make_transform(rotation_t, -rotation_t @ transform[:3, 3])


def apply_transform(transform: Array, points: Array) -> Array:
    """Apply a (4, 4) transform to (N, 3) points; NumPy or torch, result has the points' type."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def check_rigid(transform: np.ndarray, name: str = "transform", atol: float = 1e-4) -> np.ndarray:
    """Return ``transform`` as float64 (4, 4) or raise :class:`NotRigidError` naming ``name``."""
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4):
        raise NotRigidError(f"{name}: expected a 4x4 matrix, got shape {transform.shape}")
    if not np.all(np.isfinite(transform)):
        raise NotRigidError(f"{name}: contains NaN or infinite values")
    rotation = transform[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=atol):
        raise NotRigidError(f"{name}: rotation part is not orthonormal")
    if abs(np.linalg.det(rotation) - 1.0) > atol:
        raise NotRigidError(f"{name}: rotation determinant is {np.linalg.det(rotation):.4f}, not 1")
    if not np.allclose(transform[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
        raise NotRigidError(f"{name}: last row is {transform[3].tolist()}, not [0, 0, 0, 1]")
    return transform


def project(points: Array, intrinsics: Array) -> tuple[Array, Array]:
    """Project camera-frame points (N, 3) to pixels.

    Returns ``(uv, z)``: (N, 2) pixel coordinates in the project's convention and (N,) depths. Points at
    or behind the camera (z <= 0) get meaningless ``uv``; callers mask them with ``z > 0``.
    """
    z = points[:, 2]
    safe_z = z + (z == 0) * 1e-12  # avoid a division by zero without branching on the array type
    u = intrinsics[0, 0] * points[:, 0] / safe_z + intrinsics[0, 2]
    v = intrinsics[1, 1] * points[:, 1] / safe_z + intrinsics[1, 2]
    if isinstance(points, np.ndarray):
        return np.stack([u, v], axis=-1), z
    import torch

    return torch.stack([u, v], dim=-1), z


def backproject(uv: Array, depth: Array, intrinsics: Array) -> Array:
    """Lift (N, 2) pixel coordinates with (N,) depths to (N, 3) camera-frame points."""
    x = (uv[:, 0] - intrinsics[0, 2]) / intrinsics[0, 0] * depth
    y = (uv[:, 1] - intrinsics[1, 2]) / intrinsics[1, 1] * depth
    if isinstance(uv, np.ndarray):
        return np.stack([x, y, depth], axis=-1)
    import torch

    return torch.stack([x, y, depth], dim=-1)


def pixel_grid(height: int, width: int) -> np.ndarray:
    """(H * W, 2) float64 pixel-centre coordinates (u, v) in row-major order."""
    v, u = np.mgrid[0:height, 0:width]
    return np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.float64)


def depth_to_points(
    depth: np.ndarray, intrinsics: np.ndarray, min_depth: float = 1e-6, max_depth: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a (H, W) metric depth image to camera-frame points.

    Pixels with depth outside ``(min_depth, max_depth]`` (0 = invalid) are skipped. Returns
    ``(points (M, 3), uv (M, 2))`` with ``uv`` the pixel coordinates each point came from.
    """
    height, width = depth.shape
    uv = pixel_grid(height, width)
    z = depth.reshape(-1).astype(np.float64)
    valid = (z > min_depth) & (z <= max_depth)
    return backproject(uv[valid], z[valid], intrinsics), uv[valid]


def scale_intrinsics(intrinsics: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """Intrinsics of an image resized by (scale_x, scale_y) under the pixel-centre convention."""
    scaled = np.array(intrinsics, dtype=np.float64, copy=True)
    scaled[0, 0] *= scale_x
    scaled[1, 1] *= scale_y
    scaled[0, 2] = (scaled[0, 2] + 0.5) * scale_x - 0.5
    scaled[1, 2] = (scaled[1, 2] + 0.5) * scale_y - 0.5
    return scaled


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) pinhole matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def quaternion_to_rotation(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """(3, 3) rotation from a unit quaternion in (w, x, y, z) order (normalised first)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has zero or non-finite norm")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) with w >= 0 for a (3, 3) rotation."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()  # scipy orders (x, y, z, w)
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def rotation_error_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    """Geodesic angle in degrees between two rotations (the RRE metric)."""
    cos = (np.trace(rotation_a.T @ rotation_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
