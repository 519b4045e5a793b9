"""Time the KPConv-FPN point backbone, its pyramid and the point-to-node partition, and size the pyramid.

The cloud is a ray-cast depth frame (640x480, pinhole f = 585) of a room with a table, randomly subsampled
like the data code does, so its density falls off with depth as real RGB-D fragments do; or, with
``--clouds``, prepared ``cloud_*.npy`` fragments (the first is timed, all are sized). Neighbour limits are
calibrated (``calibrate_neighbor_limits``) on three other fragments unless given. Prints the pyramid
(points per level, neighbour table widths), the point patches (nodes, share with more than 5 points,
median and largest size) and best / median wall and CPU times:

    .venv/bin/python benchmarks/bench_point_backbone.py --threads 1                      # 8k, init 32
    .venv/bin/python benchmarks/bench_point_backbone.py --threads 1 --init-dim 64 --output-dim 128
    .venv/bin/python benchmarks/bench_point_backbone.py --threads 1 --points 30000 --init-dim 64 \
        --output-dim 128 --forward-only                                                   # paper scale
    .venv/bin/python benchmarks/bench_point_backbone.py --threads 1 --voxel-size 0.1 --init-radius 0.125 \
        --init-sigma 0.1 --clouds assets/demo/data/*/seq-01/cloud_*.npy --sizes-only       # voxels only

On a shared machine the wall time depends on the other load; the CPU time of one thread
(``--threads 1``) is the steadier figure. The script only uses arguments the earlier (pre-reference)
backbone also took, so ``PYTHONPATH=<older checkout>`` times that code on the same clouds.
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


def _times(fn, repeats: int) -> str:
    """Wall time and this process's CPU time per call (best and median of ``repeats``), formatted."""
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return (
        f"wall best {min(wall) * 1e3:7.1f} ms, median {statistics.median(wall) * 1e3:7.1f} ms | "
        f"cpu best {min(cpu) * 1e3:7.1f} ms"
    )


def _load_cloud(path: str, num_points: int, seed: int) -> torch.Tensor:
    """A prepared fragment, randomly subsampled to ``num_points`` as the data code does."""
    points = np.load(path).astype(np.float32)
    rng = np.random.default_rng(seed)
    if len(points) > num_points:
        points = points[np.sort(rng.choice(len(points), num_points, replace=False))]
    return torch.from_numpy(points)


def _patch_sizes(points: torch.Tensor, voxel: float, radius: float, limits: list[int]) -> tuple:
    pyramid = build_point_pyramid(points, 4, voxel, radius, limits)
    sizes = point_to_node_partition(points, pyramid.points[-1]).node_sizes.float()
    return pyramid, sizes


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--points", type=int, default=8000)
    parser.add_argument("--init-dim", type=int, default=32)
    parser.add_argument("--stage-dims", type=int, nargs="+", help="default: init_dim * 2^(l+1)")
    parser.add_argument("--output-dim", type=int, default=32)
    parser.add_argument("--neighbor-limits", type=int, nargs=4, help="default: calibrated")
    parser.add_argument("--voxel-size", type=float, default=0.05, help="level-1 voxel (m)")
    parser.add_argument("--init-radius", type=float, default=0.0625, help="level-0 conv radius (m)")
    parser.add_argument("--init-sigma", type=float, default=0.05, help="level-0 kernel influence (m)")
    parser.add_argument("--clouds", nargs="+", help="prepared cloud_*.npy files instead of the ray-cast room")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--forward-only", action="store_true")
    parser.add_argument("--sizes-only", action="store_true", help="pyramid and patch sizes, no timing")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    voxel, radius = args.voxel_size, args.init_radius
    if args.clouds:
        clouds = [_load_cloud(path, args.points, seed) for seed, path in enumerate(args.clouds)]
    else:
        clouds = [synthetic_fragment(args.points, seed) for seed in range(4)]
    points, others = clouds[0], clouds[1:] or clouds
    limits = args.neighbor_limits or calibrate_neighbor_limits(others, 4, voxel, radius)
    pyramid, sizes = _patch_sizes(points, voxel, radius, limits)
    all_sizes = torch.cat([_patch_sizes(c, voxel, radius, limits)[1] for c in clouds])
    print(f"points per level {pyramid.lengths}, neighbour limits {limits}, threads {torch.get_num_threads()}")
    widths = {
        name: [t.shape[1] for t in getattr(pyramid, name)]
        for name in ("neighbors", "subsampling", "upsampling")
    }
    print("table widths: " + ", ".join(f"{name} {w}" for name, w in widths.items()))
    valid, empty = float((all_sizes > 5).float().mean()), float((all_sizes == 0).float().mean())
    print(
        f"point patches over {len(clouds)} clouds: {len(all_sizes) / len(clouds):.0f} nodes per cloud, "
        f"{valid:.0%} with > 5 points, {empty:.1%} empty, median {float(all_sizes.median()):.0f}, "
        f"largest {int(all_sizes.max())} points"
    )
    if args.sizes_only:
        return
    print(f"pyramid build      {_times(lambda: build_point_pyramid(points, 4, voxel, radius, limits), 3)}")
    print(f"partition          {_times(lambda: point_to_node_partition(points, pyramid.points[-1]), 3)}")

    model = KPConvFPN(
        output_dim=args.output_dim,
        init_dim=args.init_dim,
        init_radius=radius,
        init_sigma=args.init_sigma,
        stage_dims=args.stage_dims,
    )
    features = torch.ones(len(points), 1)
    num_params = sum(p.numel() for p in model.parameters())
    print(
        f"KPConvFPN stage dims {model.stage_dims}, output {args.output_dim}: {num_params / 1e6:.2f} M params"
    )

    def forward() -> None:
        with torch.no_grad():
            model(features, pyramid)

    def step() -> None:
        out = model(features, pyramid)
        (out.coarse.square().mean() + out.fine.square().mean()).backward()

    forward()
    print(f"forward (no grad)  {_times(forward, args.repeats)}")
    if not args.forward_only:
        step()
        print(f"forward+backward   {_times(step, args.repeats)}")


if __name__ == "__main__":
    main()
