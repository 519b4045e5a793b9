"""``generate``: rooms -> trajectories -> rendered, sensor-corrupted frames -> files in a real raw layout.

Seeds: every scene's seed is a hash of (run seed, scene folder name), and every sequence and frame draws
from a generator seeded by (scene seed, sequence[, frame]); adding scenes, or rendering frames in another
order, changes nothing that was already there.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from b23d import __version__
from b23d.data.synth.config import SceneSummary, SynthConfig, SynthSummary
from b23d.data.synth.point_cloud import sample_scene_cloud
from b23d.data.synth.render import Renderer
from b23d.data.synth.scene import Scene, build_scene
from b23d.data.synth.sensor_noise import KinectModel, colour_camera, kinect_depth
from b23d.data.synth.textures import texture_library
from b23d.data.synth.trajectory import ROOM, TABLETOP, handheld_trajectory
from b23d.data.synth.writers import RGBDV2Writer, SevenScenesWriter, atomic_write_text, clear

FORMAT_VERSION = 1
CLOUD_POINTS = 300_000  # rgbdv2 pc/XX.ply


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
    library = texture_library()
    style = ROOM if seven else TABLETOP
    kinect = KinectModel()
    total = cfg.scenes * cfg.sequences * cfg.frames
    summaries = []
    start = time.perf_counter()
    with tqdm(total=total, unit="frame", desc="b23d synth", disable=None if cfg.progress else True) as bar:
        for name, index, seed in plan:
            scene = rebuild_scene(cfg.layout, seed)
            renderer = Renderer(scene, library, camera)
            if cfg.overwrite:
                for path in writer.scene_paths(name):
                    clear(path)
            folder = writer.begin_scene(name, cfg.sequences)
            trajectories = []
            for sequence in range(1, cfg.sequences + 1):
                poses = handheld_trajectory(
                    scene, np.random.default_rng([seed, 1, sequence]), cfg.frames, style
                )
                trajectories.append(poses)
                for frame, pose in enumerate(poses):
                    rng = np.random.default_rng([seed, 2, sequence, frame])
                    noisy = cfg.depth_noise == "kinect"
                    view = renderer.render(pose, projector_baseline=kinect.baseline if noisy else None)
                    depth = view.depth
                    if noisy:
                        depth = kinect_depth(
                            depth, view.incidence, view.projector_visible, camera.fx, rng, kinect
                        )
                    writer.write_frame(name, sequence, frame, colour_camera(view.colour, rng), depth, pose)
                    bar.update(1)
            if seven:
                writer.finish_scene(name, cfg.sequences, cfg.role)
                sequences = tuple(f"seq-{s:02d}" for s in range(1, cfg.sequences + 1))
            else:
                points, colours = sample_scene_cloud(
                    scene, library, CLOUD_POINTS, np.random.default_rng([seed, 3])
                )
                writer.finish_scene(name, trajectories[0], points, colours)
                sequences = (name,)
            summaries.append(SceneSummary(name, index, seed, folder, sequences, tuple(trajectories)))
    return SynthSummary(cfg, camera, tuple(summaries), total, time.perf_counter() - start)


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
    settings = {k: v for k, v in cfg.as_dict().items() if k not in ("out", "progress", "overwrite")}
    record["runs"].append(
        {
            "config": settings,
            "camera": camera,
            "scenes": [{"name": name, "index": index, "seed": seed} for name, index, seed in plan],
        }
    )
    atomic_write_text(path, json.dumps(record, indent=2) + "\n")
