"""Time the ground-truth patch and fine targets on a synthetic pair (the two sizes the project trains at).

The scene is a wavy wall seen by a pinhole camera; the fragment is sampled from a wider view of the same
surface (about half of it in the image), moved to its own frame, and partitioned around 0.2 m voxel nodes.
Prints median wall and CPU times (CPU time is the figure to read on a shared machine); run it alone:

    .venv/bin/python benchmarks/bench_targets.py
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from b23d.data.sample import PairSample
from b23d.geometry import (
    apply_transform,
    backproject,
    intrinsics_matrix,
    invert_transform,
    make_transform,
    pixel_grid,
)
from b23d.losses.targets import build_fine_targets, build_patch_targets
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.point_patches import point_to_node_partition


def wall_depth(height: int, width: int, intrinsics: np.ndarray) -> np.ndarray:
    """(H, W) depth of a tilted, wavy wall about 1.5 m away."""
    uv = pixel_grid(height, width)
    rays = backproject(uv, np.ones(len(uv)), intrinsics)
    # Wall z = 1.5 + 0.3 x + 0.05 sin(4 y) intersected along each ray (a few fixed-point steps suffice).
    t = np.full(len(uv), 1.5)
    for _ in range(5):
        point = rays * t[:, None]
        t = 1.5 + 0.3 * point[:, 0] + 0.05 * np.sin(4 * point[:, 1])
    return t.reshape(height, width)


def synthetic_pair(height: int, width: int, num_points: int, seed: int = 0) -> PairSample:
    rng = np.random.default_rng(seed)
    focal = 585.0 * width / 640
    intrinsics = intrinsics_matrix(focal, focal, (width - 1) / 2, (height - 1) / 2)
    depth = wall_depth(height, width, intrinsics)
    wide = intrinsics_matrix(focal / 2, focal, (width - 1) / 2 + width / 4, (height - 1) / 2)
    wide_depth = wall_depth(height, width, wide)  # twice the horizontal field of view, shifted right
    camera_points = backproject(pixel_grid(height, width), wide_depth.ravel(), wide)
    camera_points = camera_points[rng.choice(len(camera_points), num_points, replace=False)]
    angle = rng.uniform(0, 2 * np.pi)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    cloud_to_image = make_transform(rotation, rng.normal(size=3))
    cloud_points = apply_transform(invert_transform(cloud_to_image), camera_points)
    return PairSample(
        image=torch.zeros(height, width),
        depth=torch.as_tensor(depth, dtype=torch.float32),
        points=torch.as_tensor(cloud_points, dtype=torch.float32),
        intrinsics=torch.as_tensor(intrinsics, dtype=torch.float32),
        cloud_to_image=torch.as_tensor(cloud_to_image, dtype=torch.float32),
        scene_name="bench",
        image_file="bench.png",
    )


def voxel_nodes(points: torch.Tensor, voxel: float) -> torch.Tensor:
    keys = torch.floor(points / voxel).long()
    _, inverse = torch.unique(keys, dim=0, return_inverse=True)
    sums = torch.zeros(int(inverse.max()) + 1, 3).index_add_(0, inverse, points)
    return sums / torch.bincount(inverse).unsqueeze(1)


def timed(build, repeats: int = 7):
    """(result, "median wall / CPU milliseconds") of ``repeats`` calls."""
    wall, cpu = [], []
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        result = build()
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
    return result, f"{statistics.median(wall) * 1e3:.1f} ms wall / {statistics.median(cpu) * 1e3:.1f} ms CPU"


def main() -> None:
    for height, width, num_points in ((480, 640, 30000), (240, 320, 8000)):
        sample = synthetic_pair(height, width, num_points)
        layout = ImagePatchLayout(height, width)
        patches = point_to_node_partition(sample.points, voxel_nodes(sample.points, 0.2))
        targets, patch_time = timed(lambda: build_patch_targets(sample, sample.points, patches, layout))  # noqa: B023
        fine, fine_time = timed(lambda: build_fine_targets(sample, sample.points))  # noqa: B023
        print(
            f"{height}x{width}, {num_points} points, {len(patches.node_masks)} nodes: "
            f"patch targets {patch_time} ({len(targets)} pairs, "
            f"{int((targets.overlaps > 0.3).sum())} > 0.3); "
            f"fine targets {fine_time} ({len(fine)} correspondences)"
        )


if __name__ == "__main__":
    main()
