"""Time the KPConv-FPN point backbone, its pyramid and the point-to-node partition on a synthetic fragment.

The fragment is a ray-cast depth frame (640x480, pinhole f = 585) of a room with a table, randomly
subsampled like the data code does, so its density falls off with depth as real RGB-D fragments do.
Neighbour limits are calibrated on three such fragments. Prints median wall times; run it alone:

    .venv/bin/python benchmarks/bench_point_backbone.py [--points 8000] [--init-dim 32] [--output-dim 64]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from b23d.model.point_backbone import KPConvFPN
from b23d.model.point_patches import point_to_node_partition
from b23d.model.point_pyramid import build_point_pyramid, calibrate_neighbor_limits


def _ray_box(origins: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple:
    """Slab test: entry and exit distances of rays (origins (3,), dirs (R, 3)) through an axis-aligned box."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - origins) / dirs, (hi - origins) / dirs
    return np.minimum(t0, t1).max(axis=1), np.maximum(t0, t1).min(axis=1)


def synthetic_fragment(num_points: int, seed: int = 0) -> torch.Tensor:
    """(num_points, 3) float32 camera-frame points of one ray-cast depth frame of a furnished room."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    dirs = np.stack([(u - 320) / 585, (v - 240) / 585, np.ones_like(u)], axis=-1).reshape(-1, 3)
    angle = rng.uniform(-0.3, 0.3)  # yaw the camera a little per seed
    c, s = np.cos(angle), np.sin(angle)
    dirs = dirs @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]).T
    origin = np.zeros(3)
    _, depth = _ray_box(origin, dirs, np.array([-2.0, -1.5, -1.0]), np.array([2.0, 1.2, 4.0]))  # room walls
    for lo, hi in (([-0.8, 0.4, 1.5], [0.6, 0.45, 2.4]), ([-0.6, -0.2, 1.8], [-0.2, 0.4, 2.2])):  # table, box
        enter, leave = _ray_box(origin, dirs, np.array(lo), np.array(hi))
        hit = (enter <= leave) & (enter > 0)
        depth = np.where(hit, np.minimum(depth, enter), depth)
    points = dirs * depth[:, None]
    points = points[points[:, 2] < 6.0]  # depth cut as the data code does
    points += rng.normal(scale=0.002, size=points.shape)
    return torch.from_numpy(points[rng.choice(len(points), num_points, replace=False)]).float()


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--points", type=int, default=8000)
    parser.add_argument("--init-dim", type=int, default=32)
    parser.add_argument("--output-dim", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--forward-only", action="store_true")
    args = parser.parse_args()
    torch.manual_seed(0)

    limits = calibrate_neighbor_limits(
        [synthetic_fragment(args.points, seed) for seed in range(1, 4)], 4, 0.05, 0.0625
    )
    points = synthetic_fragment(args.points)
    pyramid = build_point_pyramid(points, 4, 0.05, 0.0625, limits)
    print(f"points per level {pyramid.lengths}, neighbour limits {limits}, threads {torch.get_num_threads()}")
    build = _median_time(lambda: build_point_pyramid(points, 4, 0.05, 0.0625, limits), 3)
    partition = _median_time(lambda: point_to_node_partition(points, pyramid.points[-1]), 3)
    print(f"pyramid build     {build * 1e3:7.1f} ms")
    print(f"partition         {partition * 1e3:7.1f} ms")

    model = KPConvFPN(init_dim=args.init_dim, output_dim=args.output_dim)
    features = torch.ones(len(points), 1)
    num_params = sum(p.numel() for p in model.parameters())
    print(f"KPConvFPN init_dim={args.init_dim}: {num_params / 1e6:.2f} M parameters")

    def forward() -> None:
        with torch.no_grad():
            model(features, pyramid)

    def step() -> None:
        out = model(features, pyramid)
        (out.coarse.square().mean() + out.fine.square().mean()).backward()

    forward()
    print(f"forward (no grad) {_median_time(forward, args.repeats) * 1e3:7.1f} ms")
    if not args.forward_only:
        step()
        print(f"forward+backward  {_median_time(step, args.repeats) * 1e3:7.1f} ms")


if __name__ == "__main__":
    main()
