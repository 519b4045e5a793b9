"""``PairDataset``: image / point-cloud pairs from a prepared root (ours or 2D3D-MATR's).

The root holds ``metadata/<split>.pkl`` (or ``<split>-full.pkl``, 7-Scenes' ``test-full.pkl``) and
``data/`` with the files the metadata names, see docs/DATA.md. Items are :class:`PairSample`:
grayscale mean-subtracted image, metric depth cut at 6 m, the fragment in its own frame and the
ground-truth ``cloud_to_image``, as 2D3D-MATR feeds its model.

Randomness (point subsampling, augmentation) is drawn from ``numpy.random.default_rng((seed, epoch,
index))``: an item is reproducible, and :meth:`PairDataset.set_epoch` gives training fresh draws per
epoch. Call it before iterating (DataLoader workers copy the dataset at the start of an epoch).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from b23d.data.safe_pickle import safe_load_pickle
from b23d.data.sample import PairSample
from b23d.geometry import apply_transform, invert_transform, scale_intrinsics

DEPTH_SCALE = 1000.0  # prepared depth PNGs are millimetres
MAX_DEPTH = 6.0  # metres; the reference zeroes depth beyond
GRAY_WEIGHTS = np.array([0.2125, 0.7154, 0.0721])  # skimage's rgb2gray, what the reference reads with
# 2D3D-MATR's weak augmentation: rotation angle ~ U(0, 0.1 * pi / sqrt(3)) (10.4 deg) about a random
# axis through the centroid, translation ~ N(0, 0.1 / sqrt(3)) m per axis, jitter ~ U(-2.5, 2.5) mm.
AUG_MAX_ANGLE = 0.1 * np.pi / np.sqrt(3.0)
AUG_TRANSLATION_STD = 0.1 / np.sqrt(3.0)
AUG_JITTER = 0.0025
REQUIRED_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")


def metadata_path(root: Path, split: str) -> Path:
    """``<root>/metadata/<split>.pkl``, else ``<split>-full.pkl`` (7-Scenes names its test list so)."""
    folder = Path(root) / "metadata"
    candidates = [folder / f"{split}.pkl", folder / f"{split}-full.pkl"]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"{candidates[0]}: no metadata for split {split!r} (nor {candidates[1].name})")


def model_image(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 model input of an (H, W, 3) RGB image: grayscale in [0, 1], minus its mean.

    The grayscale is skimage's ``rgb2gray`` (what 2D3D-MATR reads images with). ``rgb`` is uint8 or
    uint16 (scaled by the type's maximum) or floating point already in [0, 1].
    """
    full_scale = np.iinfo(rgb.dtype).max if np.issubdtype(rgb.dtype, np.integer) else 1.0
    image = (rgb.astype(np.float32) * (GRAY_WEIGHTS / full_scale).astype(np.float32)).sum(axis=-1)  # (H, W)
    image -= image.mean()
    return image


def resize_view(
    rgb: np.ndarray, depth: np.ndarray | None, intrinsics: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Resize an (H, W, 3) image and its (H, W) depth (or None) to ``size`` = (H', W'), intrinsics scaled
    to match under the project's pixel convention (:func:`b23d.geometry.scale_intrinsics`)."""
    height, width = size
    if (height, width) == rgb.shape[:2]:
        return rgb, depth, intrinsics
    scale_x, scale_y = width / rgb.shape[1], height / rgb.shape[0]
    shrink = scale_x < 1 and scale_y < 1
    rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    if depth is not None:
        # NEAREST_EXACT samples the source pixel under the target's centre (plain NEAREST is offset).
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
    return rgb, depth, scale_intrinsics(intrinsics, scale_x, scale_y)


def subsample_points(points: np.ndarray, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """A random subset of at most ``max_points`` of the (N, 3) ``points``, in their original order."""
    if max_points is None or len(points) <= max_points:
        return points
    return points[np.sort(rng.choice(len(points), max_points, replace=False))]


def augmentation_transform(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) random small rigid motion about the centroid of (N, 3) ``points`` (2D3D-MATR's)."""
    from scipy.spatial.transform import Rotation

    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis) + 1e-12
    rotation = Rotation.from_rotvec(axis * rng.uniform(0.0, AUG_MAX_ANGLE)).as_matrix()
    centre = points.mean(axis=0)
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = centre - rotation @ centre + rng.normal(0.0, AUG_TRANSLATION_STD, 3)
    return transform


class PairDataset(Dataset):
    """Registration pairs of one split of a prepared root.

    Args:
        root: the prepared root (``metadata/`` and ``data/``).
        split: ``train`` / ``val`` / ``test`` (and ``trainval`` for 7-Scenes).
        image_size: ``(H, W)`` to resize image, depth (nearest) and colour to, intrinsics scaled to
            match; ``None`` keeps the stored size.
        augment: apply the training augmentation to the points (ground truth kept exact).
        max_points: random subsample of the fragment to at most this many points.
        seed: base seed of the per-item random draws.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str,
        image_size: tuple[int, int] | None = None,
        augment: bool = False,
        max_points: int | None = None,
        seed: int = 0,
    ) -> None:
        self.root = Path(root)
        self.data_dir = self.root / "data"
        self.split = split
        if image_size is not None and (len(image_size) != 2 or min(image_size) <= 0):
            raise ValueError(f"image_size: expected (H, W) with positive sides, got {image_size}")
        if max_points is not None and max_points <= 0:
            raise ValueError(f"max_points: must be positive, got {max_points}")
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.augment = augment
        self.max_points = max_points
        self.seed = seed
        self.epoch = 0
        self.metadata_file = metadata_path(self.root, split)
        self.entries: list[dict] = _check_entries(safe_load_pickle(self.metadata_file), self.metadata_file)
        self._intrinsics: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def set_epoch(self, epoch: int) -> None:
        """Draw fresh subsamples / augmentations for ``epoch`` (items stay reproducible per epoch)."""
        self.epoch = int(epoch)

    @property
    def scenes(self) -> list[str]:
        """Scene names in order of first appearance."""
        return list(dict.fromkeys(entry["scene_name"] for entry in self.entries))

    def intrinsics(self, scene: str) -> np.ndarray:
        """(3, 3) float64 intrinsics of the stored images of ``scene``."""
        if scene not in self._intrinsics:
            path = self.data_dir / scene / "camera-intrinsics.txt"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: camera intrinsics not found")
            try:
                matrix = np.loadtxt(path, dtype=np.float64)
            except ValueError as error:
                raise ValueError(f"{path}: not a 3x3 text matrix ({error})") from None
            if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
                raise ValueError(f"{path}: expected a finite 3x3 matrix, got shape {matrix.shape}")
            self._intrinsics[scene] = matrix
        return self._intrinsics[scene]

    def __getitem__(self, index: int) -> PairSample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs in {self.metadata_file}")
        index = index % len(self)
        entry = self.entries[index]
        rng = np.random.default_rng((self.seed, self.epoch, index))

        rgb = _read_rgb(self.data_dir / entry["image_file"])  # (H, W, 3) uint8
        depth = read_depth(self.data_dir / entry["depth_file"])  # (H, W) metres
        if rgb.shape[:2] != depth.shape:
            raise ValueError(
                f"{self.data_dir / entry['image_file']} and {entry['depth_file']} differ in size "
                f"({rgb.shape[1]}x{rgb.shape[0]} vs {depth.shape[1]}x{depth.shape[0]})"
            )
        intrinsics = self.intrinsics(entry["scene_name"])
        if self.image_size is not None:
            rgb, depth, intrinsics = resize_view(rgb, depth, intrinsics, self.image_size)
        image = model_image(rgb)  # (H, W)

        points = subsample_points(_read_points(self.data_dir / entry["cloud_file"]), self.max_points, rng)
        cloud_to_image = np.asarray(entry["cloud_to_image"], dtype=np.float64)  # (4, 4)
        if self.augment:
            motion = augmentation_transform(points, rng)
            points = apply_transform(motion, points)
            cloud_to_image = cloud_to_image @ invert_transform(motion)  # GT follows the moved points
            points = points + rng.uniform(-AUG_JITTER, AUG_JITTER, points.shape)

        return PairSample(
            image=torch.from_numpy(image),
            depth=torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
            points=torch.from_numpy(points.astype(np.float32)),
            intrinsics=torch.from_numpy(intrinsics.astype(np.float32)),
            cloud_to_image=torch.from_numpy(cloud_to_image.astype(np.float32)),
            scene_name=str(entry["scene_name"]),
            image_file=str(entry["image_file"]),
            depth_file=str(entry["depth_file"]),
            cloud_file=str(entry["cloud_file"]),
            overlap=float(entry["overlap"]),
            index=index,
            rgb=torch.from_numpy(np.ascontiguousarray(rgb)),
        )


def _check_entries(entries: object, path: Path) -> list[dict]:
    if not isinstance(entries, list):
        raise ValueError(f"{path}: expected a list of pair dicts, got {type(entries).__name__}")
    if not entries:
        raise ValueError(f"{path}: the split has no pairs")
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: entry {i} is a {type(entry).__name__}, not a dict")
        missing = [key for key in REQUIRED_KEYS if key not in entry]
        if missing:
            raise ValueError(f"{path}: entry {i} lacks {', '.join(missing)}")
        if np.shape(entry["cloud_to_image"]) != (4, 4):
            raise ValueError(
                f"{path}: entry {i} cloud_to_image has shape {np.shape(entry['cloud_to_image'])}"
            )
    return entries


def _read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
    if image is None:
        raise FileNotFoundError(f"{path}: image not found or unreadable")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres of a depth PNG in millimetres (the prepared layout), 0 beyond 6 m."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if raw is None:
        raise FileNotFoundError(f"{path}: depth image not found or unreadable")
    if raw.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel depth image, got shape {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(DEPTH_SCALE)
    depth[depth > MAX_DEPTH] = 0.0  # also clears 7-Scenes' 65535 "no measurement"
    return depth


def _read_points(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: point cloud not found")
    try:
        points = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as error:
        raise ValueError(f"{path}: not a plain .npy array ({error})") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{path}: expected an (N, 3) array, got shape {points.shape}")
    if len(points) == 0:
        raise ValueError(f"{path}: the point cloud is empty")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{path}: the point cloud has NaN or infinite coordinates")
    return points.astype(np.float64)
