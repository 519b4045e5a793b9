"""Writers for the two real raw layouts (7-Scenes, RGB-D Scenes V2); every file is written atomically."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from b23d.data.synth.config import CameraIntrinsics
from b23d.fileio import atomic_write_bytes, atomic_write_text
from b23d.geometry import rotation_to_quaternion

SEVEN_SCENES_INVALID = 65535  # 7-Scenes marks missing depth with 65535 (millimetres otherwise)
# Huffman-only deflate: lossless, the fastest to encode here, and smaller than level 1 on noisy images.
PNG_FLAGS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]


def png_bytes(image: np.ndarray, path: Path) -> bytes:
    ok, buffer = cv2.imencode(".png", image, PNG_FLAGS)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    return buffer.tobytes()


def write_colour(path: Path, rgb: np.ndarray) -> None:
    """(H, W, 3) uint8 RGB -> 8-bit PNG (OpenCV writes BGR)."""
    atomic_write_bytes(path, png_bytes(np.ascontiguousarray(rgb[:, :, ::-1]), path))


def encode_depth(depth: np.ndarray, units_per_metre: float, invalid: int) -> np.ndarray:
    """(H, W) float metres (0 = invalid) -> (H, W) uint16 dataset units; unrepresentable values -> invalid."""
    units = np.rint(depth.astype(np.float64) * units_per_metre)
    # 65535 is reserved when it is the invalid value; 0 stays invalid in both conventions.
    top = 65534 if invalid == 65535 else 65535
    ok = (depth > 0) & np.isfinite(depth) & (units >= 1) & (units <= top)
    return np.where(ok, units, invalid).astype(np.uint16)


def write_depth(path: Path, depth: np.ndarray, units_per_metre: float, invalid: int) -> None:
    atomic_write_bytes(path, png_bytes(encode_depth(depth, units_per_metre, invalid), path))


def write_intrinsics(folder: Path, camera: CameraIntrinsics) -> None:
    atomic_write_text(folder / "intrinsics.json", json.dumps(camera.as_dict(), indent=2) + "\n")


def pose_text(camera_to_world: np.ndarray) -> str:
    """4 rows of 4 floats, as 7-Scenes' frame-XXXXXX.pose.txt."""
    return "".join("\t".join(f"{x:.9e}" for x in row) + "\n" for row in camera_to_world)


def write_ply(path: Path, points: np.ndarray, colours: np.ndarray) -> None:
    """Binary little-endian PLY with float x, y, z and uchar red, green, blue (readable by open3d)."""
    records = np.empty(len(points), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    records["xyz"] = points
    records["rgb"] = colours
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment b23d synth: points sampled on the scene mesh\n"
        f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    atomic_write_bytes(path, header.encode("ascii") + records.tobytes())


def clear(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


class SevenScenesWriter:
    """``<out>/<scene>/seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}`` and the split files."""

    def __init__(self, out: Path, camera: CameraIntrinsics, write_camera: bool):
        self.out, self.camera, self.write_camera = out, camera, write_camera

    def scene_paths(self, name: str) -> list[Path]:
        return [self.out / name]

    def begin_scene(self, name: str, sequences: int) -> Path:
        folder = self.out / name
        for s in range(1, sequences + 1):
            (folder / f"seq-{s:02d}").mkdir(parents=True, exist_ok=True)
        if self.write_camera:
            write_intrinsics(folder, self.camera)
        return folder

    def write_frame(self, name: str, sequence: int, frame: int, rgb, depth, camera_to_world) -> None:
        stem = self.out / name / f"seq-{sequence:02d}" / f"frame-{frame:06d}"
        write_colour(stem.with_name(stem.name + ".color.png"), rgb)
        write_depth(stem.with_name(stem.name + ".depth.png"), depth, 1000.0, SEVEN_SCENES_INVALID)
        atomic_write_text(stem.with_name(stem.name + ".pose.txt"), pose_text(camera_to_world))

    def finish_scene(self, name: str, sequences: int, role: str) -> None:
        """Split files list ``sequenceN`` names, one per line, as the real ones do."""
        listed = [f"sequence{s}" for s in range(1, sequences + 1)]
        train, test, val = {
            "mixed": (listed[:-1], listed[-1:], None),
            "train": (listed, [], None),
            "test": ([], listed, None),
            "val": ([], [], listed),
        }[role]
        folder = self.out / name
        for file, names in (("TrainSplit.txt", train), ("TestSplit.txt", test), ("ValSplit.txt", val)):
            if names is not None:
                atomic_write_text(folder / file, "".join(f"{n}\n" for n in names))


class RGBDV2Writer:
    """``<out>/imgs/scene_XX/NNNNN-{color,depth}.png``, ``<out>/pc/XX.ply`` and ``<out>/pc/XX.pose``."""

    def __init__(self, out: Path, camera: CameraIntrinsics, write_camera: bool, depth_scale: float):
        self.out, self.camera, self.write_camera, self.depth_scale = out, camera, write_camera, depth_scale

    @staticmethod
    def number(name: str) -> str:
        return name.removeprefix("scene_")

    def scene_paths(self, name: str) -> list[Path]:
        n = self.number(name)
        return [self.out / "imgs" / name, self.out / "pc" / f"{n}.ply", self.out / "pc" / f"{n}.pose"]

    def begin_scene(self, name: str, sequences: int) -> Path:
        folder = self.out / "imgs" / name
        folder.mkdir(parents=True, exist_ok=True)
        (self.out / "pc").mkdir(parents=True, exist_ok=True)
        if self.write_camera:
            write_intrinsics(folder, self.camera)
        return folder

    def write_frame(self, name: str, sequence: int, frame: int, rgb, depth, camera_to_world) -> None:
        folder = self.out / "imgs" / name
        write_colour(folder / f"{frame:05d}-color.png", rgb)
        write_depth(folder / f"{frame:05d}-depth.png", depth, self.depth_scale, 0)

    def finish_scene(self, name: str, poses: np.ndarray, points: np.ndarray, colours: np.ndarray) -> None:
        """One ``qw qx qy qz tx ty tz`` line per frame (camera-to-world), and the scene's point cloud."""
        n = self.number(name)
        lines = []
        for pose in poses:
            q = rotation_to_quaternion(pose[:3, :3])
            lines.append(" ".join(f"{x:.9g}" for x in (*q, *pose[:3, 3])) + "\n")
        atomic_write_text(self.out / "pc" / f"{n}.pose", "".join(lines))
        write_ply(self.out / "pc" / f"{n}.ply", points, colours)
