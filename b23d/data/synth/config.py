"""Typed configuration and summary of a ``b23d synth`` run, with the real cameras' defaults."""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from b23d.data.raw import rgbdv2, sevenscenes
from b23d.data.raw.common import CameraIntrinsics

LAYOUTS = ("7scenes", "rgbdv2")
ROLES = ("mixed", "train", "val", "test")
DEPTH_NOISE = ("kinect", "none")
DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 480
SCENE_PREFIX = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.]*$")


def layout_camera(layout: str, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> CameraIntrinsics:
    """The real dataset's camera (its readers' defaults), scaled to ``width`` x ``height``."""
    default = {"7scenes": sevenscenes.DEFAULT_INTRINSICS, "rgbdv2": rgbdv2.DEFAULT_INTRINSICS}[layout]
    return default if (width, height) == (default.width, default.height) else default.resized(width, height)


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. ``None`` fields take the layout's default (see :meth:`resolved`)."""

    layout: str
    out: Path
    scenes: int = 1
    frames: int = 100  # per sequence
    seed: int = 0
    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    sequences: int | None = None  # 7scenes: 2; rgbdv2 has one sequence per scene
    role: str = "mixed"  # 7scenes only: which split files list the sequences
    scene_prefix: str = "synth"  # 7scenes only: folders are "{prefix}-{index:02d}"
    first_scene: int | None = None  # 7scenes: 0; rgbdv2: 1 (scene numbers decide its split)
    depth_noise: str = "kinect"
    depth_scale: float | None = None  # rgbdv2 only: PNG units per metre (default 1000)
    overwrite: bool = False  # replace scene folders that already exist
    workers: int = 1  # processes rendering frames (outputs are identical for any number)
    progress: bool = True  # tqdm bar over frames (hidden when stderr is not a terminal)

    def resolved(self) -> SynthConfig:
        """Validated copy with the layout defaults filled in; raises ValueError naming the argument."""
        if self.layout not in LAYOUTS:
            raise ValueError(f"--layout: unknown layout {self.layout!r}; choose one of {', '.join(LAYOUTS)}")
        for name in ("scenes", "frames", "width", "height", "workers"):
            _check_int(name, getattr(self, name), minimum=1)
        _check_int("seed", self.seed, minimum=0)
        if self.role not in ROLES:
            raise ValueError(f"--role: unknown role {self.role!r}; choose one of {', '.join(ROLES)}")
        if self.depth_noise not in DEPTH_NOISE:
            raise ValueError(f"--depth-noise: unknown model {self.depth_noise!r}; choose kinect or none")
        seven = self.layout == "7scenes"
        sequences = (2 if seven else 1) if self.sequences is None else self.sequences
        _check_int("sequences", sequences, minimum=1)
        first = (0 if seven else 1) if self.first_scene is None else self.first_scene
        _check_int("first-scene", first, minimum=0)
        scale = 1000.0 if self.depth_scale is None else self.depth_scale
        if (
            isinstance(scale, bool)
            or not isinstance(scale, int | float)
            or not np.isfinite(scale)
            or scale <= 0
        ):
            raise ValueError(f"--depth-scale: expected a positive number of units per metre, got {scale!r}")
        if seven:
            if not SCENE_PREFIX.match(self.scene_prefix):
                raise ValueError(
                    f"--scene-prefix: {self.scene_prefix!r} is not a plain folder name (letters, digits, _ .)"
                )
            if sequences > 99:
                raise ValueError(f"--sequences: at most 99 per scene (seq-XX), got {sequences}")
            if self.frames > 1_000_000:
                raise ValueError(f"--frames: at most 1000000 per sequence (frame-XXXXXX), got {self.frames}")
            if scale != 1000.0:
                raise ValueError("--depth-scale: 7scenes depth is always millimetres; the flag is for rgbdv2")
        else:
            if sequences != 1:
                raise ValueError("--sequences: rgbdv2 has one sequence per scene; use --scenes for more")
            if self.role != "mixed":
                raise ValueError(
                    "--role: rgbdv2 splits by number (1-8 train, 9-10 val, 11-14 test); use --first-scene"
                )
            if first + self.scenes - 1 > 99:
                raise ValueError(
                    f"--first-scene/--scenes: rgbdv2 scene numbers stop at 99 (scene_XX), "
                    f"got up to {first + self.scenes - 1}"
                )
            if self.frames > 100_000:
                raise ValueError(f"--frames: at most 100000 per scene (NNNNN), got {self.frames}")
        return replace(
            self, out=Path(self.out), sequences=sequences, first_scene=first, depth_scale=float(scale)
        )

    @property
    def camera(self) -> CameraIntrinsics:
        return layout_camera(self.layout, self.width, self.height)

    @property
    def default_size(self) -> bool:
        return (self.width, self.height) == (DEFAULT_WIDTH, DEFAULT_HEIGHT)

    def as_dict(self) -> dict[str, object]:
        return {f.name: str(v) if isinstance(v := getattr(self, f.name), Path) else v for f in fields(self)}


@dataclass(frozen=True)
class SceneSummary:
    """One generated scene: where it went and the seed that reproduces it."""

    name: str  # "synth-00" (7scenes) or "scene_01" (rgbdv2)
    index: int  # the number in the name
    seed: int  # per-scene seed derived from (run seed, name)
    folder: Path  # the scene's image folder
    sequences: tuple[str, ...]  # "seq-01", ... (7scenes) or ("scene_01",) (rgbdv2)
    poses: tuple[np.ndarray, ...] = field(repr=False, default=())  # per sequence (F, 4, 4) camera-to-world


@dataclass(frozen=True)
class SynthSummary:
    """What :func:`b23d.data.synth.generate` wrote."""

    config: SynthConfig  # resolved
    camera: CameraIntrinsics
    scenes: tuple[SceneSummary, ...]
    frames_written: int
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.frames_written / max(self.seconds, 1e-9)


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"--{name}: expected an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"--{name}: must be >= {minimum}, got {value}")
