"""Point-cloud fragments fused from consecutive depth frames, and their overlap with an image.

Fragment: the frames' valid depth (0 < d <= ``max_depth``) is back-projected on every
``pixel_stride``-th pixel, moved into one reference camera frame by the ground-truth poses and reduced
to one point per ``voxel_size`` voxel (the centroid of the points that fell in it). The stride only
saves time: at 2.5 cm voxels a 2-pixel step still puts several samples in every voxel up to ~6 m.

Overlap of a fragment with an image (:func:`visible_mask`): the fraction of fragment points that, moved
into the image's camera by the ground truth, project inside the image onto a pixel with valid depth
``d`` whose back-projected point lies within ``max(tolerance, relative_tolerance * d)`` of the fragment
point (defaults 3.75 cm, the radius 2D3D-MATR uses for ground-truth correspondences, and 3 %).
Counting *points* rather than pixels makes the number "how much of the cloud could be matched in this
image"; the depth test removes points the image sees occluded or outside its depth range. The
relative term is there because Kinect depth is quantised in disparity: its steps grow as d^2 (about
2.6 cm at 3 m, 4.6 cm at 4 m), so a fixed 3.75 cm would call far but correct points occluded; on
noisy synthetic frames it brings the overlap back to the noise-free value.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from b23d.geometry import apply_transform, backproject, invert_transform, project

_KEY_BITS = 21  # per axis: +-2^20 voxels, i.e. +-26 km at 2.5 cm
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def _voxel_sums(
    points: np.ndarray, voxel_size: float, weights: np.ndarray | None = None, keys: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group points by voxel: (M,) sorted keys, (M, 3) coordinate sums, (M,) counts.

    ``points`` may already be per-voxel sums with ``weights`` their counts and ``keys`` their voxels.
    """
    if keys is None:
        cells = np.floor(points / voxel_size).astype(np.int64) + _KEY_OFFSET  # (N, 3)
        if len(cells) and (cells.min() < 0 or cells.max() >= 1 << _KEY_BITS):
            raise ValueError("points span more than 2^21 voxels along an axis; use a larger voxel size")
        keys = (cells[:, 0] << (2 * _KEY_BITS)) | (cells[:, 1] << _KEY_BITS) | cells[:, 2]  # (N,)
    unique, inverse = np.unique(keys, return_inverse=True)
    sums = np.stack([np.bincount(inverse, points[:, d], len(unique)) for d in range(3)], axis=1)  # (M, 3)
    counts = np.bincount(inverse, weights, len(unique))  # (M,)
    return unique, sums, counts


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) -> (M, 3) float64: the centroid of the points in each occupied voxel, ordered by voxel."""
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    _, sums, counts = _voxel_sums(np.asarray(points, dtype=np.float64).reshape(-1, 3), voxel_size)
    return sums / counts[:, None]


def strided_pixels(height: int, width: int, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (K, 2) of every ``stride``-th pixel and their row / column indices."""
    rows, cols = np.mgrid[0:height:stride, 0:width:stride]
    rows, cols = rows.ravel(), cols.ravel()
    return np.stack([cols, rows], axis=-1).astype(np.float64), rows, cols


def fuse_fragment(
    depths: Sequence[np.ndarray],
    camera_to_world: Sequence[np.ndarray],
    intrinsics: np.ndarray,
    reference_to_world: np.ndarray,
    voxel_size: float = 0.025,
    max_depth: float = 6.0,
    pixel_stride: int = 2,
) -> np.ndarray:
    """Fuse metric depth frames into one voxel-downsampled cloud in the reference camera's frame.

    Args:
        depths: F depth images (H, W) in metres, 0 = invalid.
        camera_to_world: F (4, 4) poses of the frames.
        intrinsics: (3, 3) depth intrinsics shared by the frames.
        reference_to_world: (4, 4) pose of the camera whose frame the fragment is expressed in.

    Returns:
        (N, 3) float32 points.
    """
    if len(depths) != len(camera_to_world) or not depths:
        raise ValueError(
            f"need as many poses as depth frames (>= 1), got {len(depths)} and {len(camera_to_world)}"
        )
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    world_to_reference = invert_transform(reference_to_world)
    height, width = depths[0].shape
    uv, rows, cols = strided_pixels(height, width, pixel_stride)  # (K, 2)
    per_frame = []
    for depth, pose in zip(depths, camera_to_world, strict=True):
        z = depth[rows, cols].astype(np.float64)  # (K,)
        valid = (z > 0) & (z <= max_depth)
        camera_points = backproject(uv[valid], z[valid], intrinsics)  # (K', 3)
        # Reduce each frame first: sorting 25 small key arrays beats sorting one 25x larger one.
        per_frame.append(_voxel_sums(apply_transform(world_to_reference @ pose, camera_points), voxel_size))
    keys, sums, counts = (np.concatenate(parts) for parts in zip(*per_frame, strict=True))
    _, total, count = _voxel_sums(sums, voxel_size, weights=counts, keys=keys)  # merge the frames
    return (total / count[:, None]).astype(np.float32)  # (N, 3)


def visible_mask(
    points: np.ndarray,
    cloud_to_image: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    tolerance: float = 0.0375,
    max_depth: float = 6.0,
    relative_tolerance: float = 0.03,
) -> np.ndarray:
    """(N,) bool: which cloud points the image sees, by the definition in the module docstring.

    Args:
        points: (N, 3) cloud-frame points.
        cloud_to_image: (4, 4) ground truth, cloud frame -> camera frame.
        depth: (H, W) metres of the image, 0 = invalid.
        intrinsics: (3, 3) of the image.
    """
    camera_points = apply_transform(np.asarray(cloud_to_image, dtype=np.float64), points.astype(np.float64))
    uv, z = project(camera_points, intrinsics)  # (N, 2), (N,)
    height, width = depth.shape
    cols = np.floor(uv[:, 0] + 0.5)  # pixel (u, v) covers [u - 0.5, u + 0.5)
    rows = np.floor(uv[:, 1] + 0.5)
    inside = (z > 0) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    mask = np.zeros(len(points), dtype=bool)
    index = np.flatnonzero(inside)
    r, c = rows[index].astype(np.int64), cols[index].astype(np.int64)
    d = depth[r, c].astype(np.float64)
    has_depth = (d > 0) & (d <= max_depth)
    index, r, c, d = index[has_depth], r[has_depth], c[has_depth], d[has_depth]
    seen = backproject(np.stack([c, r], axis=-1).astype(np.float64), d, intrinsics)  # (K, 3)
    limit = np.maximum(tolerance, relative_tolerance * d)  # (K,)
    mask[index] = np.linalg.norm(seen - camera_points[index], axis=1) <= limit
    return mask


def fragment_overlap(
    points: np.ndarray,
    cloud_to_image: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    tolerance: float = 0.0375,
    max_depth: float = 6.0,
    relative_tolerance: float = 0.03,
) -> float:
    """Visible points / all points (0 for an empty cloud); see :func:`visible_mask`."""
    if len(points) == 0:
        return 0.0
    mask = visible_mask(points, cloud_to_image, depth, intrinsics, tolerance, max_depth, relative_tolerance)
    return float(mask.mean())
