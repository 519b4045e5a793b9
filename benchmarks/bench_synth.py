"""Frames per second of ``b23d synth`` at 640x480, end to end, plus a per-stage breakdown.

    .venv/bin/python benchmarks/bench_synth.py [--frames 60] [--layout 7scenes]

Prints wall-clock frames/s (what a user sees; depends on what else runs on the machine), CPU seconds per
frame (all threads of this process; less sensitive to other load) and the load average, so numbers from
a shared machine can be read honestly.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np


def stage_breakdown(layout: str, frames: int) -> dict[str, tuple[float, float]]:
    """Median (wall, cpu) seconds per frame of each stage of one scene's frame loop."""
    from b23d.data.synth import rebuild_scene, scene_seed
    from b23d.data.synth.config import layout_camera
    from b23d.data.synth.render import Renderer
    from b23d.data.synth.sensor_noise import colour_camera, kinect_depth
    from b23d.data.synth.textures import texture_library
    from b23d.data.synth.trajectory import ROOM, TABLETOP, handheld_trajectory
    from b23d.data.synth.writers import encode_depth, png_bytes

    seed = scene_seed(0, "bench")
    scene = rebuild_scene(layout, seed)
    camera = layout_camera(layout)
    renderer = Renderer(scene, texture_library(), camera)
    poses = handheld_trajectory(
        scene, np.random.default_rng(seed), frames, ROOM if layout == "7scenes" else TABLETOP
    )
    times: dict[str, list[tuple[float, float]]] = {}

    def clock() -> tuple[float, float]:
        return time.perf_counter(), time.process_time()

    for f, pose in enumerate(poses):
        rng = np.random.default_rng(f)
        t0 = clock()
        view = renderer.render(pose, projector_baseline=0.075)
        t1 = clock()
        depth = kinect_depth(view.depth, view.incidence, view.projector_visible, camera.fx, rng)
        t2 = clock()
        rgb = colour_camera(view.colour, rng)
        t3 = clock()
        png_bytes(np.ascontiguousarray(rgb[:, :, ::-1]), Path("colour.png"))
        png_bytes(encode_depth(depth, 1000.0, 65535), Path("depth.png"))
        t4 = clock()
        for name, a, b in (
            ("render", t0, t1),
            ("depth noise", t1, t2),
            ("colour camera", t2, t3),
            ("png", t3, t4),
        ):
            times.setdefault(name, []).append((b[0] - a[0], b[1] - a[1]))
    return {name: tuple(np.median(np.array(v), axis=0)) for name, v in times.items()}


def _cpu_seconds() -> float:
    """CPU time of this process and of its finished children (the --workers pool), all threads."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="frames per run (default 60)")
    parser.add_argument("--layout", default="7scenes", choices=["7scenes", "rgbdv2"])
    parser.add_argument(
        "--workers", type=int, default=1, help="processes (default 1: the single-process figure)"
    )
    args = parser.parse_args()
    from b23d.data.synth import SynthConfig, generate
    from b23d.data.synth.textures import texture_library

    texture_library()  # built once per process; not part of the per-frame cost
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as out:
        config = SynthConfig(
            layout=args.layout,
            out=Path(out),
            frames=args.frames,
            sequences=1,
            progress=False,
            workers=args.workers,
        )
        wall, cpu = time.perf_counter(), _cpu_seconds()
        summary = generate(config)
        wall, cpu = time.perf_counter() - wall, _cpu_seconds() - cpu
    print(
        f"b23d synth {args.layout} 640x480, {summary.frames_written} frames, {args.workers} process(es), "
        f"{os.cpu_count()} cores"
    )
    print(
        f"  end to end: {summary.frames_written / wall:.2f} frames/s wall, "
        f"{cpu / summary.frames_written:.3f} CPU s/frame"
    )
    print(f"  load average (1 min) before / after: {load_before:.2f} / {os.getloadavg()[0]:.2f}")
    print("  per stage, median per frame (wall s / CPU s):")
    for name, (w, c) in stage_breakdown(args.layout, min(args.frames, 20)).items():
        print(f"    {name:14s} {w:.3f} / {c:.3f}")


if __name__ == "__main__":
    main()
