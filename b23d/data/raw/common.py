"""What both raw RGB-D layouts share: intrinsics, frame references, and reading one frame safely.

A reader lists a sequence as :class:`RawSequence` (cheap: paths and parsed poses only); the frames are
decoded one at a time by :meth:`RawSequence.load`, which raises :class:`BadFrameError` naming the file
for anything that makes the frame unusable, so ``prepare`` can skip it with a one-line warning.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np

from b23d.geometry import NotRigidError, check_rigid, intrinsics_matrix, scale_intrinsics


class BadFrameError(ValueError):
    """One frame cannot be used (missing file, size mismatch, no valid depth, bad pose)."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth camera, in pixels (pixel-centre convention, see geometry)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 pinhole matrix."""
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

    def resized(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera for an image resized to ``width`` x ``height`` (see scale_intrinsics)."""
        k = scale_intrinsics(self.matrix, width / self.width, height / self.height)
        return CameraIntrinsics(width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))

    def as_dict(self) -> dict[str, float | int]:
        """``{"width", "height", "fx", "fy", "cx", "cy"}``, the ``intrinsics.json`` format."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_json(cls, path: Path) -> CameraIntrinsics:
        """Read ``{"width", "height", "fx", "fy", "cx", "cy"}`` (as our generator writes it)."""
        try:
            values = json.loads(Path(path).read_text())
            intrinsics = cls(
                width=int(values["width"]),
                height=int(values["height"]),
                fx=float(values["fx"]),
                fy=float(values["fy"]),
                cx=float(values["cx"]),
                cy=float(values["cy"]),
            )
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path}: bad intrinsics file ({type(error).__name__}: {error})") from None
        if intrinsics.width <= 0 or intrinsics.height <= 0 or intrinsics.fx <= 0 or intrinsics.fy <= 0:
            raise ValueError(f"{path}: image size and focal lengths must be positive")
        return intrinsics


def load_intrinsics(scene_dir: Path, default: CameraIntrinsics) -> CameraIntrinsics:
    """``<scene_dir>/intrinsics.json`` when present (generated data at other sizes), else ``default``."""
    path = Path(scene_dir) / "intrinsics.json"
    return CameraIntrinsics.from_json(path) if path.is_file() else default


@dataclass(frozen=True)
class FrameRef:
    """Where one frame lives. ``camera_to_world`` is pre-parsed when the layout keeps all poses in one
    file; otherwise it is read from ``pose_file`` on load. ``pose_error`` records a bad pose line."""

    index: int
    color_path: Path
    depth_path: Path
    pose_file: Path
    camera_to_world: np.ndarray | None = field(default=None, repr=False)
    pose_error: str | None = None


@dataclass(frozen=True)
class RawFrame:
    """One decoded frame."""

    index: int
    color: np.ndarray | None  # (H, W, 3) uint8 RGB; None when loaded without colour
    depth: np.ndarray  # (H, W) float32 metres, 0 where invalid
    camera_to_world: np.ndarray  # (4, 4) float64
    color_path: Path
    depth_path: Path


@dataclass(frozen=True)
class RawSequence:
    """One recorded sequence: a 7-Scenes ``seq-XX`` or an RGB-D Scenes V2 ``scene_XX``."""

    dataset: str  # "7scenes" | "rgbdv2"
    scene: str  # scene name used in the prepared layout ("chess", "scene_01")
    name: str  # sequence name ("seq-01"; equal to `scene` for RGB-D Scenes V2)
    intrinsics: CameraIntrinsics
    depth_scale: float  # raw depth units per metre
    frames: tuple[FrameRef, ...]
    invalid_depth: int | None = None  # raw value that marks a missing measurement besides 0

    def load(self, ref: FrameRef, with_color: bool = True) -> RawFrame:
        """Decode ``ref``; raise :class:`BadFrameError` naming the file if the frame is unusable.

        ``with_color=False`` checks the colour file's size from its header without decoding it.
        """
        color = read_color(ref.color_path) if with_color else None
        color_size = color.shape[:2] if color is not None else read_image_size(ref.color_path)
        raw_depth = read_depth_raw(ref.depth_path)
        if color_size != raw_depth.shape:
            raise BadFrameError(
                f"{ref.color_path} is {color_size[1]}x{color_size[0]} but {ref.depth_path} is "
                f"{raw_depth.shape[1]}x{raw_depth.shape[0]}: colour and depth must be the same size"
            )
        if raw_depth.shape != (self.intrinsics.height, self.intrinsics.width):
            raise BadFrameError(
                f"{ref.depth_path} is {raw_depth.shape[1]}x{raw_depth.shape[0]}, the intrinsics say "
                f"{self.intrinsics.width}x{self.intrinsics.height}"
            )
        depth = depth_to_metres(raw_depth, self.depth_scale, self.invalid_depth)
        if not np.any(depth > 0):
            raise BadFrameError(f"{ref.depth_path}: no valid depth pixel")
        if ref.pose_error is not None:
            raise BadFrameError(ref.pose_error)
        pose = ref.camera_to_world if ref.camera_to_world is not None else read_matrix_pose(ref.pose_file)
        return RawFrame(ref.index, color, depth, pose, ref.color_path, ref.depth_path)


def read_color(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; grayscale files are expanded to three channels."""
    if not Path(path).is_file():
        raise BadFrameError(f"{path}: colour image not found")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise BadFrameError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_image_size(path: Path) -> tuple[int, int]:
    """(H, W) of an image file, read from its header only."""
    from PIL import Image, UnidentifiedImageError

    if not Path(path).is_file():
        raise BadFrameError(f"{path}: colour image not found")
    try:
        with Image.open(path) as image:
            width, height = image.size
    except (UnidentifiedImageError, OSError):
        raise BadFrameError(f"{path}: not a readable image") from None
    return height, width


def read_depth_raw(path: Path) -> np.ndarray:
    """(H, W) raw depth as stored (uint16 for Kinect-style PNGs)."""
    if not Path(path).is_file():
        raise BadFrameError(f"{path}: depth image not found")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise BadFrameError(f"{path}: not a readable image")
    if depth.ndim != 2 or depth.dtype not in (np.uint16, np.uint8):
        raise BadFrameError(
            f"{path}: expected a single-channel 16-bit depth image, got {depth.dtype} {depth.shape}"
        )
    return depth


def depth_to_metres(raw: np.ndarray, depth_scale: float, invalid_value: int | None = None) -> np.ndarray:
    """Raw depth units -> float32 metres; 0 and ``invalid_value`` become 0."""
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    if invalid_value is not None:
        depth[raw == invalid_value] = 0.0
    return depth


def read_matrix_pose(path: Path) -> np.ndarray:
    """A 4x4 camera-to-world text matrix (7-Scenes ``.pose.txt``), checked to be rigid."""
    if not Path(path).is_file():
        raise BadFrameError(f"{path}: pose file not found")
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
        return check_rigid(matrix, name=str(path))
    except NotRigidError as error:
        raise BadFrameError(str(error)) from None
    except ValueError as error:
        raise BadFrameError(f"{path}: not a 4x4 text matrix ({error})") from None
