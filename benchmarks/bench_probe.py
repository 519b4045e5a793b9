"""Overhead of the viz probe on B2-3Dnet's forward pass: plain vs probe attached vs probe detached.

    .venv/bin/python benchmarks/bench_probe.py [--preset synth-small] [--rounds 10] [--device cpu]

Each round times ``model.predict`` three ways, in rotating order so that drift in machine load hits all
three alike: on the model with no probe ever attached ("plain"), inside ``with Probe(model)``
("attached"), and after a probe was attached and removed ("detached"). Medians are reported; the target
is attached <= 5 % over plain and detached indistinguishable from plain. Building the trace from the
captures (``probe.trace()``: the output as NumPy, ground-truth correctness, metrics, PCA colours) happens
after the forward pass and is reported on its own, and so is saving it (``Trace.save``). The pair is a
synthetic room corner (three textured planes); PnP runs with ``--pose-iterations`` (default 1000) so
that RANSAC's random stopping point does not drown the comparison.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from b23d.data.sample import PairSample
from b23d.device import pick_device
from b23d.geometry import (
    apply_transform,
    backproject,
    intrinsics_matrix,
    invert_transform,
    make_transform,
    pixel_grid,
)
from b23d.model.b23dnet import build_model
from b23d.options import add_device_argument
from viz.trace.probe import Probe


def corner_pair(height: int, width: int, num_points: int, seed: int = 0) -> PairSample:
    """A camera looking into a room corner (floor, back wall, left wall) with a checker texture."""
    rng = np.random.default_rng(seed)
    focal = 0.9 * width
    intrinsics = intrinsics_matrix(focal, focal, (width - 1) / 2, (height - 1) / 2)
    uv = pixel_grid(height, width)
    x = (uv[:, 0] - intrinsics[0, 2]) / focal
    y = (uv[:, 1] - intrinsics[1, 2]) / focal
    with np.errstate(divide="ignore"):
        floor = np.where(y > 0, 1.2 / y, np.inf)  # plane y = 1.2 m
        wall = np.where(x < 0, -1.5 / x, np.inf)  # plane x = -1.5 m
    depth = np.minimum(3.5, np.minimum(floor, wall))  # back wall at z = 3.5 m
    camera_points = backproject(uv, depth, intrinsics)
    texture = (np.floor(camera_points / 0.3).sum(axis=1) % 2).reshape(height, width)
    chosen = rng.choice(len(camera_points), num_points, replace=False)
    camera_to_cloud = make_transform(np.eye(3), rng.normal(0.0, 0.2, 3))
    return PairSample(
        image=torch.from_numpy(texture - texture.mean()).float(),
        depth=torch.from_numpy(depth.reshape(height, width)).float(),
        points=torch.from_numpy(apply_transform(camera_to_cloud, camera_points[chosen])).float(),
        intrinsics=torch.from_numpy(intrinsics).float(),
        cloud_to_image=torch.from_numpy(invert_transform(camera_to_cloud)).float(),
        scene_name="corner",
        image_file="corner/frame-000000.color.png",
    )


def _timer(device: torch.device):
    """CPU: process CPU time (time spent waiting for a core on a busy machine is not the model's);
    CUDA: wall-clock time with the device synchronised."""
    if device.type != "cuda":
        return time.process_time

    def wall() -> float:
        torch.cuda.synchronize(device)
        return time.perf_counter()

    return wall


def _timed(fn, clock) -> float:
    start = clock()
    fn()
    return clock() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="synth-small")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    add_device_argument(parser)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--pose-iterations", type=int, default=1000)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    clock = _timer(device)

    torch.manual_seed(0)
    plain_model = build_model(args.preset, pose__iterations=args.pose_iterations).to(device).eval()
    probed_model = build_model(args.preset, pose__iterations=args.pose_iterations).to(device).eval()
    probed_model.load_state_dict(plain_model.state_dict())
    height, width = plain_model.config.image_size
    sample = corner_pair(height, width, plain_model.config.point_backbone.max_points)
    probe = Probe(probed_model)

    def plain() -> None:
        plain_model.predict(sample)

    def attached() -> None:
        with probe:
            probe.run(sample)

    def detached() -> None:
        probed_model.predict(sample)

    runs = {"plain": plain, "attached": attached, "detached": detached}
    for _ in range(args.warmup):
        for fn in runs.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in runs}
    order = list(runs)
    for round_index in range(args.rounds):
        for name in order[round_index % 3 :] + order[: round_index % 3]:
            times[name].append(_timed(runs[name], clock))

    with probe:
        probe.run(sample)
        trace_seconds = [_timed(lambda: probe.trace(), clock) for _ in range(3)]
        trace = probe.trace()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "trace.npz"
        save_seconds = [_timed(lambda: trace.save(path), time.perf_counter) for _ in range(3)]
        size = path.stat().st_size

    clock_name = "CPU" if device.type != "cuda" else "wall-clock"
    print(
        f"{args.preset} on {device} ({torch.get_num_threads()} threads), {height}x{width} image, "
        f"{len(sample.points)} points, {args.rounds} rounds; median {clock_name} seconds per forward pass, "
        "and the median over rounds of each round's ratio to plain (rounds are interleaved, so the ratio "
        "cancels slow drift in machine load):"
    )
    for name, values in times.items():
        ratio = statistics.median(v / p for v, p in zip(values, times["plain"], strict=True))
        print(
            f"  {name:9s} {statistics.median(values):.4f} s  ({100.0 * (ratio - 1.0):+.1f} % vs plain; "
            f"min {min(values):.4f} max {max(values):.4f})"
        )
    print(
        f"  trace building after the pass: {statistics.median(trace_seconds):.4f} s (not part of the forward)"
    )
    print(f"  saving the trace: {statistics.median(save_seconds):.4f} s wall-clock, {size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
