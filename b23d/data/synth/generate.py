"""``generate``: rooms -> trajectories -> rendered, sensor-corrupted frames -> files in a real raw layout.

Seeds: every scene's seed is a hash of (run seed, scene folder name), and every sequence and frame draws
from a generator seeded by (scene seed, sequence[, frame]); adding scenes, or rendering frames in another
order or in a pool of worker processes, changes nothing that was already there.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import time
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from b23d import __version__
from b23d.data.synth.config import CameraIntrinsics, SceneSummary, SynthConfig, SynthSummary
from b23d.data.synth.point_cloud import sample_scene_cloud
from b23d.data.synth.render import Renderer
from b23d.data.synth.scene import Scene, build_scene
from b23d.data.synth.sensor_noise import KinectModel, colour_camera, kinect_depth
from b23d.data.synth.textures import texture_library
from b23d.data.synth.trajectory import ROOM, TABLETOP, handheld_trajectory
from b23d.data.synth.writers import RGBDV2Writer, SevenScenesWriter, atomic_write_text, clear

FORMAT_VERSION = 1
CLOUD_POINTS = 300_000  # rgbdv2 pc/XX.ply
TASK_FRAMES = 8  # frames per unit of work (one process renders them in order)


def scene_seed(seed: int, name: str) -> int:
    """63-bit seed of one scene, from the run seed and the scene's folder name."""
    digest = hashlib.sha256(f"b23d-synth:{seed}:{name}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def scene_names(config: SynthConfig) -> list[tuple[str, int]]:
    """(folder name, index) of each scene of a resolved config."""
    indices = range(config.first_scene, config.first_scene + config.scenes)
    if config.layout == "7scenes":
        return [(f"{config.scene_prefix}-{i:02d}", i) for i in indices]
    return [(f"scene_{i:02d}", i) for i in indices]


def rebuild_scene(layout: str, seed: int) -> Scene:
    """The room of the scene with per-scene ``seed`` (see :class:`SceneSummary`), e.g. to check geometry."""
    style = "room" if layout == "7scenes" else "tabletop"
    return build_scene(texture_library(), np.random.default_rng([seed, 0]), style)


def generate(config: SynthConfig) -> SynthSummary:
    """Generate ``config.scenes`` scenes into ``config.out``; see :class:`SynthConfig`.

    Raises ValueError (bad settings), NotADirectoryError (``out`` is a file) or FileExistsError (a scene
    folder is already there and ``overwrite`` is off) before anything is written.
    """
    cfg = config.resolved()
    out = cfg.out
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    camera = cfg.camera
    seven = cfg.layout == "7scenes"
    if seven:
        writer = SevenScenesWriter(out, camera, write_camera=not cfg.default_size)
    else:
        writer = RGBDV2Writer(out, camera, write_camera=not cfg.default_size, depth_scale=cfg.depth_scale)
    plan = [(name, index, scene_seed(cfg.seed, name)) for name, index in scene_names(cfg)]
    for name, _, _ in plan:
        for path in writer.scene_paths(name):
            if path.exists() and not cfg.overwrite:
                raise FileExistsError(f"{path}: already exists; pass --overwrite or pick another scene range")

    out.mkdir(parents=True, exist_ok=True)
    _record_run(out, cfg, camera.as_dict(), plan)
    total = cfg.scenes * cfg.sequences * cfg.frames
    start = time.perf_counter()
    pool = None
    if cfg.workers > 1:  # spawn: forking a process that already runs open3d / OpenCV threads can hang
        context = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(cfg.workers, mp_context=context, initializer=_single_threaded_worker)
    try:
        with tqdm(
            total=total, unit="frame", desc="b23d synth", disable=None if cfg.progress else True
        ) as bar:
            summaries = tuple(
                _write_scene(cfg, writer, name, index, seed, pool, bar) for name, index, seed in plan
            )
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return SynthSummary(cfg, camera, summaries, total, time.perf_counter() - start)


def _write_scene(
    cfg: SynthConfig,
    writer: SevenScenesWriter | RGBDV2Writer,
    name: str,
    index: int,
    seed: int,
    pool: ProcessPoolExecutor | None,
    bar: tqdm,
) -> SceneSummary:
    """Build one scene, plan its trajectories, render all frames (here or in ``pool``), finish its files."""
    seven = cfg.layout == "7scenes"
    scene = rebuild_scene(cfg.layout, seed)
    if cfg.overwrite:
        for path in writer.scene_paths(name):
            clear(path)
    folder = writer.begin_scene(name, cfg.sequences)
    style = ROOM if seven else TABLETOP
    trajectories = tuple(
        handheld_trajectory(scene, np.random.default_rng([seed, 1, sequence]), cfg.frames, style)
        for sequence in range(1, cfg.sequences + 1)
    )
    tasks = [
        _FrameTask(
            layout=cfg.layout,
            scene=name,
            seed=seed,
            camera=cfg.camera,
            depth_noise=cfg.depth_noise,
            writer=writer,
            sequence=sequence,
            first=first,
            poses=poses[first : first + TASK_FRAMES],
        )
        for sequence, poses in enumerate(trajectories, start=1)
        for first in range(0, cfg.frames, TASK_FRAMES)
    ]
    if pool is None:
        for task in tasks:
            bar.update(render_frames(task, scene))
    else:
        for done in as_completed([pool.submit(render_frames, task) for task in tasks]):
            bar.update(done.result())
    if seven:
        writer.finish_scene(name, cfg.sequences, cfg.role)
        sequences = tuple(f"seq-{s:02d}" for s in range(1, cfg.sequences + 1))
    else:
        cloud_rng = np.random.default_rng([seed, 3])
        points, colours = sample_scene_cloud(scene, texture_library(), CLOUD_POINTS, cloud_rng)
        writer.finish_scene(name, trajectories[0], points, colours)
        sequences = (name,)
    return SceneSummary(name, index, seed, folder, sequences, trajectories)


@dataclass(frozen=True)
class _FrameTask:
    """A run of consecutive frames of one sequence: everything a (worker) process needs to write them."""

    layout: str
    scene: str
    seed: int
    camera: CameraIntrinsics
    depth_noise: str
    writer: SevenScenesWriter | RGBDV2Writer
    sequence: int
    first: int  # index of the first frame
    poses: np.ndarray  # (K, 4, 4) camera-to-world


_renderers: dict[tuple[str, int, CameraIntrinsics], Renderer] = {}  # per process: the current scene's
_threads = 0  # ray-casting threads per process (0 = all cores)


def _single_threaded_worker() -> None:
    """Pool workers share the cores between them rather than each spawning a thread per core."""
    global _threads
    _threads = 1
    cv2.setNumThreads(1)


def render_frames(task: _FrameTask, scene: Scene | None = None) -> int:
    """Render, corrupt and write the task's frames; returns how many. Output depends only on the task."""
    key = (task.layout, task.seed, task.camera)
    if key not in _renderers:
        _renderers.clear()
        scene = scene or rebuild_scene(task.layout, task.seed)
        _renderers[key] = Renderer(scene, texture_library(), task.camera, threads=_threads)
    renderer = _renderers[key]
    kinect = KinectModel()
    noisy = task.depth_noise == "kinect"
    # PNG encoding and file writes (which release the GIL) overlap the next frame's rendering.
    with ThreadPoolExecutor(max_workers=1) as io:
        pending: list[Future] = []
        for offset, pose in enumerate(task.poses):
            frame = task.first + offset
            rng = np.random.default_rng([task.seed, 2, task.sequence, frame])
            view = renderer.render(pose, projector_baseline=kinect.baseline if noisy else None)
            depth = view.depth
            if noisy:
                depth = kinect_depth(
                    depth, view.incidence, view.projector_visible, task.camera.fx, rng, kinect
                )
            colour = colour_camera(view.colour, rng)
            pending.append(
                io.submit(task.writer.write_frame, task.scene, task.sequence, frame, colour, depth, pose)
            )
            if len(pending) > 1:
                pending.pop(0).result()  # raises a failed write here; bounds the frames held in memory
        for done in pending:
            done.result()
    return len(task.poses)


def _record_run(out: Path, cfg: SynthConfig, camera: dict, plan: list[tuple[str, int, int]]) -> None:
    """Append this run to ``<out>/synth.json`` (runs into one folder accumulate)."""
    path = out / "synth.json"
    record = {
        "generator": "b23d synth",
        "format_version": FORMAT_VERSION,
        "b23d_version": __version__,
        "runs": [],
    }
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except (OSError, ValueError) as error:
            raise ValueError(f"{path}: not a readable synth.json ({error}); move it away first") from None
        if isinstance(existing, dict) and isinstance(existing.get("runs"), list):
            record["runs"] = existing["runs"]
    # Only what decides the files' contents: two runs that write the same bytes record the same settings.
    settings = {
        k: v for k, v in cfg.as_dict().items() if k not in ("out", "progress", "overwrite", "workers")
    }
    record["runs"].append(
        {
            "config": settings,
            "camera": camera,
            "scenes": [{"name": name, "index": index, "seed": seed} for name, index, seed in plan],
        }
    )
    atomic_write_text(path, json.dumps(record, indent=2) + "\n")
