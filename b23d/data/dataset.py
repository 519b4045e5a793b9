"""``PairDataset``: image / point-cloud pairs from a prepared root (ours or 2D3D-MATR's).

The root holds ``metadata/<split>.pkl`` (or ``<split>-full.pkl``, 7-Scenes' ``test-full.pkl``) and
``data/`` with the files the metadata names, see docs/DATA.md. Items are :class:`PairSample`:
grayscale mean-subtracted image, metric depth cut at 6 m, the fragment in its own frame and the
ground-truth ``cloud_to_image``, as 2D3D-MATR feeds its model.

Randomness (point subsampling, augmentation) is drawn from ``numpy.random.default_rng((seed, epoch,
index))``: an item is reproducible, and :meth:`PairDataset.set_epoch` gives training fresh draws per
epoch. Call it before iterating (DataLoader workers copy the dataset at the start of an epoch).

Metadata is untrusted input: pickles are read by the restricted unpickler, the manifest of a root
written by ``b23d prepare`` must match its data (:mod:`b23d.data.manifest`), and every entry is checked
when the dataset is made (:func:`check_entries`): file fields are relative paths inside ``data/``,
``cloud_to_image`` a finite rigid 4x4 transform, ``overlap`` a number in [0, 1]. Intrinsics need finite,
positive focal lengths. Images are measured from their header before they are decoded, and refused
beyond :data:`MAX_IMAGE_PIXELS` (or :data:`MAX_IMAGE_SIDE` a side); clouds beyond
:data:`MAX_CLOUD_POINTS` points. Each refusal is one :class:`MetadataError` line naming the file and
the field.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from b23d.data.manifest import MetadataError, check_manifest, refuse_interrupted_commit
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
PATH_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file")  # relative to data/
# Input limits, far above the datasets' 640 x 480 images and ~30k-point fragments: a larger file is
# refused before it is decoded rather than allowed to take the memory it claims.
MAX_IMAGE_PIXELS = 4096 * 4096
MAX_IMAGE_SIDE = 8192
MAX_CLOUD_POINTS = 5_000_000
RIGID_TOLERANCE = 1e-3  # |R^T R - I| and |bottom row - (0, 0, 0, 1)|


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
        refuse_interrupted_commit(self.root)
        self.metadata_file = metadata_path(self.root, split)
        check_manifest(self.root, self.metadata_file)
        self.entries: list[dict] = check_entries(safe_load_pickle(self.metadata_file), self.metadata_file)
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
            self._intrinsics[scene] = read_intrinsics(path)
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
            raise MetadataError(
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


def check_entries(entries: object, path: Path) -> list[dict]:
    """The metadata list, each entry checked (see the module docstring); raises :class:`MetadataError`
    naming ``path``, the entry and the field."""
    if not isinstance(entries, list):
        raise MetadataError(f"{path}: expected a list of pair dicts, got {type(entries).__name__}")
    if not entries:
        raise MetadataError(f"{path}: the split has no pairs")
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise MetadataError(f"{path}: entry {i} is a {type(entry).__name__}, not a dict")
        missing = [key for key in REQUIRED_KEYS if key not in entry]
        if missing:
            raise MetadataError(f"{path}: entry {i} lacks {', '.join(missing)}")
        for key in PATH_KEYS:
            problem = _path_problem(entry[key])
            if problem:
                raise MetadataError(f"{path}: entry {i} {key}: {problem}")
        overlap = entry["overlap"]
        if (
            isinstance(overlap, bool)
            or not isinstance(overlap, int | float | np.integer | np.floating)
            or not 0.0 <= float(overlap) <= 1.0
        ):
            raise MetadataError(
                f"{path}: entry {i} overlap: expected a number in [0, 1], got {_describe(overlap)}"
            )
        problem = _transform_problem(entry["cloud_to_image"])
        if problem:
            raise MetadataError(f"{path}: entry {i} cloud_to_image: {problem}")
    return entries


def _describe(value: object) -> str:
    """A short one-line description of a metadata value for an error message."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    text = repr(value).replace("\n", " ")
    return text if len(text) <= 60 else text[:57] + "..."


def _path_problem(value: object) -> str | None:
    """Why ``value`` is not a relative path that stays inside the data folder (None when it is)."""
    if not isinstance(value, str):
        return f"expected a relative path string, got {type(value).__name__}"
    if not value or "\x00" in value:
        return "empty or holds a NUL character"
    if os.path.isabs(value) or value.startswith("~"):
        return f"{_describe(value)} is absolute; paths are relative to data/"
    if ".." in Path(value).parts:
        return f"{_describe(value)} leaves the data folder through '..'"
    return None


def _transform_problem(value: object) -> str | None:
    """Why ``value`` is not a finite rigid (4, 4) transform (None when it is)."""
    if isinstance(value, np.ndarray) and value.dtype.kind not in "biuf":
        return f"expected numbers, got dtype {value.dtype}"
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        return f"expected a 4x4 matrix of numbers, got {type(value).__name__}"
    if matrix.shape != (4, 4):
        return f"expected shape (4, 4), got {matrix.shape}"
    if not np.all(np.isfinite(matrix)):
        return "holds NaN or infinite values"
    rotation = matrix[:3, :3]
    if (
        np.abs(matrix[3] - (0.0, 0.0, 0.0, 1.0)).max() > RIGID_TOLERANCE
        or np.abs(rotation.T @ rotation - np.eye(3)).max() > RIGID_TOLERANCE
        or np.linalg.det(rotation) < 0
    ):
        return "not a rigid transform (rotation and translation, bottom row 0 0 0 1)"
    return None


def read_intrinsics(path: Path) -> np.ndarray:
    """(3, 3) float64 camera matrix from a text file, with finite positive focal lengths."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: camera intrinsics not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": refused below
            matrix = np.loadtxt(path, dtype=np.float64)
    except (ValueError, UnicodeDecodeError) as error:
        raise MetadataError(f"{path}: not a 3x3 text matrix ({_first_line(error)})") from None
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        raise MetadataError(f"{path}: expected a finite 3x3 matrix, got shape {matrix.shape}")
    for name, value in (("fx", matrix[0, 0]), ("fy", matrix[1, 1])):
        if not value > 0:
            raise MetadataError(f"{path}: focal length {name} = {value:g} is not positive")
    if np.abs(matrix[2] - (0.0, 0.0, 1.0)).max() > 1e-9 or matrix[1, 0] != 0:
        raise MetadataError(f"{path}: not a camera matrix (expected rows [fx s cx], [0 fy cy], [0 0 1])")
    return matrix


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return (text.splitlines()[0] if text else type(error).__name__)[:200]


def _check_image_size(path: Path, what: str) -> None:
    """Refuse an image beyond the limits from its header, before it is decoded."""
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # refused below, in one line
            with Image.open(path) as image:
                width, height = image.size
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        raise FileNotFoundError(f"{path}: {what} not found or unreadable") from None
    except Image.DecompressionBombError:  # PIL's own limit, far above ours
        raise MetadataError(
            f"{path}: {what} has more than {2 * Image.MAX_IMAGE_PIXELS} pixels, beyond the limit of "
            f"{MAX_IMAGE_PIXELS} pixels ({MAX_IMAGE_SIDE} a side)"
        ) from None
    if max(width, height) > MAX_IMAGE_SIDE or width * height > MAX_IMAGE_PIXELS:
        raise MetadataError(
            f"{path}: {what} is {width}x{height}, beyond the limit of {MAX_IMAGE_PIXELS} pixels "
            f"({MAX_IMAGE_SIDE} a side)"
        )


def _read_rgb(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found or unreadable")
    _check_image_size(path, "image")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"{path}: image not found or unreadable")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres of a depth PNG in millimetres (the prepared layout), 0 beyond 6 m."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: depth image not found or unreadable")
    _check_image_size(path, "depth image")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FileNotFoundError(f"{path}: depth image not found or unreadable")
    if raw.ndim != 2:
        raise MetadataError(f"{path}: expected a single-channel depth image, got shape {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(DEPTH_SCALE)
    depth[depth > MAX_DEPTH] = 0.0  # also clears 7-Scenes' 65535 "no measurement"
    return depth


def _read_points(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: point cloud not found")
    try:
        # Mapped first: the header's shape is checked against the file and the limit before reading.
        points = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, EOFError, OSError) as error:
        raise MetadataError(f"{path}: not a plain .npy array ({_first_line(error)})") from None
    if not isinstance(points, np.ndarray) or points.dtype.kind not in "iuf":
        raise MetadataError(f"{path}: expected a numeric (N, 3) array, got {getattr(points, 'dtype', None)}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise MetadataError(f"{path}: expected an (N, 3) array, got shape {points.shape}")
    if len(points) == 0:
        raise MetadataError(f"{path}: the point cloud is empty")
    if len(points) > MAX_CLOUD_POINTS:
        raise MetadataError(f"{path}: {len(points)} points, beyond the limit of {MAX_CLOUD_POINTS}")
    points = np.array(points, dtype=np.float64)
    if not np.all(np.isfinite(points)):
        raise MetadataError(f"{path}: the point cloud has NaN or infinite coordinates")
    return points
