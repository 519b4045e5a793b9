"""Reader for the RGB-D Scenes Dataset v2 download (and generated data in its layout).

Layout: ``<root>/imgs/scene_XX/NNNNN-color.png`` and ``NNNNN-depth.png``; ``<root>/pc/XX.ply`` (the
scene's fused cloud, world frame) and ``<root>/pc/XX.pose`` (line ``i`` = frame ``i``:
``qw qx qy qz tx ty tz``, camera-to-world). Intrinsics f = 570.3, c = (320, 240).

The depth unit is disputed (1/1000 vs 1/10000 m), so it is a parameter: :func:`check_depth_scale`
back-projects a few frames with each candidate scale and measures how far they land from ``pc/XX.ply``.

Official split (2D3D-MATR, B2-3Dnet): scenes 1-8 train, 9-10 val, 11-14 test.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from b23d.data.raw.common import (
    BadFrameError,
    CameraIntrinsics,
    FrameRef,
    RawSequence,
    depth_to_metres,
    load_intrinsics,
    read_depth_raw,
)
from b23d.geometry import (
    NotRigidError,
    apply_transform,
    check_rigid,
    depth_to_points,
    make_transform,
    quaternion_to_rotation,
)

DEFAULT_INTRINSICS = CameraIntrinsics(width=640, height=480, fx=570.3, fy=570.3, cx=320.0, cy=240.0)
DEFAULT_DEPTH_SCALE = 1000.0
CANDIDATE_DEPTH_SCALES = (1000.0, 10000.0)
OFFICIAL_SPLITS = {"train": range(1, 9), "val": range(9, 11), "test": range(11, 15)}

_SCENE = re.compile(r"^scene_(\d+)$")
_FRAME = re.compile(r"^(\d+)-(?:color|depth)\.png$")


def scene_number(scene: str) -> int:
    """``scene_07`` -> 7."""
    match = _SCENE.match(scene)
    if match is None:
        raise ValueError(f"RGB-D Scenes V2 scene folders are named scene_XX, got {scene!r}")
    return int(match.group(1))


def official_split(scene: str) -> str:
    """``train`` / ``val`` / ``test`` for scenes 1-14 by the official rule."""
    number = scene_number(scene)
    for split, numbers in OFFICIAL_SPLITS.items():
        if number in numbers:
            return split
    raise ValueError(f"{scene}: the official RGB-D Scenes V2 split covers scenes 1-14 only")


def list_scenes(root: Path) -> list[str]:
    """``scene_XX`` folders under ``<root>/imgs``, in scene-number order."""
    imgs = Path(root) / "imgs"
    if not imgs.is_dir():
        raise FileNotFoundError(f"{imgs}: RGB-D Scenes V2 image folder not found")
    scenes = sorted((p.name for p in imgs.iterdir() if p.is_dir() and _SCENE.match(p.name)), key=scene_number)
    if not scenes:
        raise ValueError(f"{imgs}: no scene_XX folders")
    return scenes


def _pc_path(root: Path, scene: str, suffix: str) -> Path:
    return Path(root) / "pc" / f"{scene_number(scene):02d}{suffix}"


def read_pose_file(path: Path) -> list[np.ndarray | str]:
    """One entry per line: the (4, 4) camera-to-world pose, or an error line for a bad line."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pose file not found")
    lines = path.read_text().rstrip().splitlines()
    poses: list[np.ndarray | str] = []
    for number, line in enumerate(lines, start=1):
        try:
            values = [float(v) for v in line.split()]
            if len(values) != 7:
                raise ValueError(f"expected 7 numbers (qw qx qy qz tx ty tz), got {len(values)}")
            pose = make_transform(quaternion_to_rotation(*values[:4]), np.array(values[4:]))
            poses.append(check_rigid(pose, name=f"{path} line {number}"))
        except NotRigidError as error:
            poses.append(str(error))
        except ValueError as error:
            poses.append(f"{path} line {number}: {error}")
    return poses


def read_sequence(root: Path, scene: str, depth_scale: float = DEFAULT_DEPTH_SCALE) -> RawSequence:
    """List the frames of ``imgs/<scene>`` with their poses from ``pc/XX.pose``.

    A frame is listed when its colour or depth PNG exists (a missing one surfaces on load). Frame
    ``NNNNN`` takes pose line ``NNNNN`` (0-based); a missing or bad pose line is reported on load.
    """
    scene_dir = Path(root) / "imgs" / scene
    if not scene_dir.is_dir():
        raise FileNotFoundError(f"{scene_dir}: scene folder not found")
    pose_path = _pc_path(root, scene, ".pose")
    poses = read_pose_file(pose_path)
    numbered = sorted(
        {(int(m.group(1)), m.group(1)) for p in scene_dir.iterdir() if (m := _FRAME.match(p.name))}
    )
    if not numbered:
        raise ValueError(f"{scene_dir}: no NNNNN-color.png / NNNNN-depth.png files")
    frames = []
    for number, digits in numbered:
        entry = poses[number] if number < len(poses) else f"{pose_path}: no pose line for frame {digits}"
        frames.append(
            FrameRef(
                index=number,
                color_path=scene_dir / f"{digits}-color.png",
                depth_path=scene_dir / f"{digits}-depth.png",
                pose_file=pose_path,
                camera_to_world=entry if isinstance(entry, np.ndarray) else None,
                pose_error=entry if isinstance(entry, str) else None,
            )
        )
    return RawSequence(
        dataset="rgbdv2",
        scene=scene,
        name=scene,
        intrinsics=load_intrinsics(scene_dir, DEFAULT_INTRINSICS),
        depth_scale=depth_scale,
        frames=tuple(frames),
    )


def read_scene_cloud(root: Path, scene: str) -> np.ndarray:
    """(M, 3) float64 world-frame points of ``pc/XX.ply``."""
    import open3d as o3d

    path = _pc_path(root, scene, ".ply")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: scene cloud not found")
    points = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    if points.ndim != 2 or len(points) == 0:
        raise ValueError(f"{path}: no points could be read")
    return points


@dataclass(frozen=True)
class DepthScaleCheck:
    """How well each candidate depth scale puts back-projected frames onto the scene cloud."""

    scene: str
    median_distance: dict[float, float]  # scale (units per metre) -> median NN distance in metres
    best: float

    def fits_worse(self, scale: float, margin: float = 1.5) -> bool:
        """Whether ``scale`` lands ``margin`` times farther from the cloud than the best candidate."""
        if scale not in self.median_distance:
            raise ValueError(f"depth scale {scale:g} was not among the checked candidates")
        return self.median_distance[scale] > margin * self.median_distance[self.best] + 1e-9

    def describe(self) -> str:
        parts = ", ".join(f"{s:g}: {d * 100:.1f} cm" for s, d in sorted(self.median_distance.items()))
        return f"{self.scene}: median distance to the scene cloud by depth scale: {parts}; best {self.best:g}"


def check_depth_scale(
    root: Path,
    scene: str,
    candidates: tuple[float, ...] = CANDIDATE_DEPTH_SCALES,
    num_frames: int = 3,
    points_per_frame: int = 2000,
    seed: int = 0,
) -> DepthScaleCheck:
    """Back-project ``num_frames`` evenly spaced frames with each candidate scale and compare them to
    ``pc/XX.ply`` (median nearest-neighbour distance, scipy cKDTree). The right scale gives about the
    depth noise; a wrong one is off by the whole 10x factor."""
    from scipy.spatial import cKDTree

    tree = cKDTree(read_scene_cloud(root, scene))
    sequence = read_sequence(root, scene)
    rng = np.random.default_rng(seed)
    picks = np.unique(np.linspace(0, len(sequence.frames) - 1, num_frames).round().astype(int))
    samples = []  # (camera points in raw depth units, camera_to_world)
    for i in picks:
        ref = sequence.frames[i]
        if ref.camera_to_world is None:
            continue
        try:
            raw = read_depth_raw(ref.depth_path)
        except BadFrameError:
            continue
        points, _ = depth_to_points(depth_to_metres(raw, 1.0), sequence.intrinsics.matrix)
        if len(points):
            keep = rng.choice(len(points), min(points_per_frame, len(points)), replace=False)
            samples.append((points[keep], ref.camera_to_world))
    if not samples:
        raise ValueError(f"{scene}: no frame with depth and pose to check the depth scale on")
    distances = {}
    for scale in candidates:
        world = np.concatenate([apply_transform(pose, points / scale) for points, pose in samples])
        distances[float(scale)] = float(np.median(tree.query(world)[0]))
    best = min(distances, key=distances.__getitem__)
    return DepthScaleCheck(scene=scene, median_distance=distances, best=best)
