"""A user's own pair: a photo, a scan and the camera's intrinsics, ground truth optional.

:func:`read_user_pair` turns the files into the :class:`PairSample` the model and the viewers consume,
prepared exactly as :class:`b23d.data.PairDataset` prepares a pair (the same grayscale, resize and point
subsampling code): the image is resized to the model's input with the intrinsics scaled to match, the
cloud is randomly subsampled to the model's ``max_points``. Without ``depth`` / ``gt`` the sample's
``depth`` / ``cloud_to_image`` are None. :func:`read_user_files` is its first half, the files read and
checked with nothing that depends on a model (what the viewers check at launch).

Inputs:

- image: any format OpenCV decodes. 8- or 16-bit, grayscale, RGB or RGBA; converted as 2D3D-MATR reads
  images (skimage's ``imread(as_gray=True)``): alpha composited over white, then grayscale in [0, 1].
  The stored pixel grid is used as it is (EXIF orientation is ignored: calibrated intrinsics describe
  the sensor's grid). Images over :data:`MAX_IMAGE_PIXELS` are refused before decoding.
- cloud: ``.ply`` / ``.pcd`` / ``.xyz`` / ``.pts`` (open3d's readers) or an (N, 3) ``.npy``, in metres.
  Points with NaN or infinite coordinates are dropped and counted.
- intrinsics: a 3x3 text matrix or a JSON object with ``fx``, ``fy``, ``cx``, ``cy`` (OpenCV's pixel
  convention, as :mod:`b23d.geometry`), or a COLMAP camera line ``[ID] PINHOLE W H fx fy cx cy`` /
  ``SIMPLE_PINHOLE W H f cx cy`` (COLMAP puts the first pixel's centre at 0.5: shifted by half a pixel).
- depth (optional): a 16-bit PNG in millimetres, the image's size (as the prepared layout stores it).
- gt (optional): the 4x4 cloud -> camera transform as a text matrix.

Every problem raises ``ValueError`` / ``FileNotFoundError`` with one line naming the file.
"""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from b23d.config import ModelConfig
from b23d.data.dataset import model_image, read_depth, resize_view, subsample_points
from b23d.data.ply_header import check_ply
from b23d.data.sample import PairSample
from b23d.geometry import NotRigidError, check_rigid, intrinsics_matrix

# Larger images are refused before decoding: 100 megapixels hold 0.3 GB as 8-bit RGB, 1.6 GB as float RGBA,
# while the model sees a few hundred thousand pixels.
MAX_IMAGE_PIXELS = 100_000_000
# Smaller images are refused: an image upscaled more than this per side to the model's input (a 1x1 photo
# "stretched to 320x240") has no texture at the model's scale.
MAX_UPSCALE = 4
OPEN3D_SUFFIXES = (".ply", ".pcd", ".xyz", ".pts")
CLOUD_SUFFIXES = (*OPEN3D_SUFFIXES, ".npy")
_CAMERA_MODEL = re.compile(r"[A-Z][A-Z_]+")  # COLMAP's model names: PINHOLE, SIMPLE_RADIAL, OPENCV, ...
ASPECT_TOLERANCE = 0.01  # relative aspect-ratio change above which a note says the image was stretched

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class UserPair:
    """A user's pair ready for the model, with what was done to the files on the way."""

    sample: PairSample
    original_size: tuple[int, int]  # (H, W) of the image file
    original_intrinsics: np.ndarray  # (3, 3) float64 of the image file, in the project's pixel convention
    cloud_points: int  # finite points in the cloud file (before subsampling)
    dropped_points: int  # points with NaN / infinite coordinates, dropped
    notes: tuple[str, ...]  # one line each: conversions, dropped points, stretching, subsampling


def required_points(config: ModelConfig) -> int:
    """Fewest points the model can match: one node patch needs more than ``node_min_points`` points."""
    return max(config.matching.node_min_points + 1, config.pose.min_correspondences)


def read_user_pair(
    image: PathLike,
    cloud: PathLike,
    intrinsics: PathLike,
    config: ModelConfig,
    *,
    depth: PathLike | None = None,
    gt: PathLike | None = None,
    max_points: int | None = None,
    seed: int = 0,
    max_image_pixels: int = MAX_IMAGE_PIXELS,
) -> UserPair:
    """Read a user's pair for a model built with ``config``.

    Args:
        image, cloud, intrinsics: the photo, the scan and the camera (formats: see the module docstring).
        config: the model's configuration (its ``image_size`` and ``point_backbone.max_points``).
        depth: optional depth PNG (millimetres) of the image, for the correspondence metrics.
        gt: optional 4x4 text file, the ground-truth cloud -> camera transform.
        max_points: subsample the cloud to at most this many points (default and ceiling: the model's).
        seed: seed of the random subsample (the same files and seed give the same sample).
        max_image_pixels: larger images are refused.
    """
    limit = config.point_backbone.max_points
    if max_points is not None and not 0 < max_points <= limit:
        raise ValueError(f"max_points: must be in 1..{limit} (the model's max_points), got {max_points}")
    files = read_user_files(image, cloud, intrinsics, depth=depth, gt=gt, max_image_pixels=max_image_pixels)
    image, cloud = Path(image), Path(cloud)
    rgb, camera, depth_map, points = files.rgb, files.intrinsics, files.depth, files.points
    size = rgb.shape[:2]
    height, width = config.image_size
    if size[0] * MAX_UPSCALE < height or size[1] * MAX_UPSCALE < width:
        raise ValueError(
            f"{image}: image is {size[1]}x{size[0]}, too small for the model's {width}x{height} input "
            f"(at least {-(-width // MAX_UPSCALE)}x{-(-height // MAX_UPSCALE)}: more than {MAX_UPSCALE}x "
            "upscaling per side invents the texture matching needs)"
        )
    notes: list[str] = []
    if files.conversion:
        notes.append(f"{image}: {files.conversion}")
    dropped = files.dropped
    if dropped:
        notes.append(
            f"{cloud}: dropped {dropped} of {dropped + len(points)} points with NaN or infinite coordinates"
        )
    needed = required_points(config)
    if len(points) < needed:
        raise ValueError(
            f"{cloud}: {len(points)} usable points, the model needs at least {needed} "
            f"(a point patch holds more than {config.matching.node_min_points})"
        )

    if abs((width / height) / (size[1] / size[0]) - 1.0) > ASPECT_TOLERANCE:
        notes.append(
            f"{image}: {size[1]}x{size[0]} stretched to the model's {width}x{height} "
            "(intrinsics scaled per axis)"
        )
    rgb_in, depth_in, camera_in = resize_view(rgb, depth_map, camera, config.image_size)
    cap = max_points or limit
    sampled = subsample_points(points, cap, np.random.default_rng(seed))
    if len(sampled) < len(points):
        notes.append(f"{cloud}: {len(points)} points randomly subsampled to {len(sampled)} (seed {seed})")

    sample = PairSample(
        image=torch.from_numpy(model_image(rgb_in)),
        depth=None if depth_in is None else torch.from_numpy(np.ascontiguousarray(depth_in, np.float32)),
        points=torch.from_numpy(sampled.astype(np.float32)),
        intrinsics=torch.from_numpy(camera_in.astype(np.float32)),
        cloud_to_image=None
        if files.cloud_to_image is None
        else torch.from_numpy(files.cloud_to_image.astype(np.float32)),
        scene_name="user",
        image_file=str(image),
        depth_file="" if depth is None else str(depth),
        cloud_file=str(cloud),
        rgb=torch.from_numpy(np.ascontiguousarray(display_rgb(rgb_in))),
    )
    return UserPair(sample, (int(size[0]), int(size[1])), camera, len(points), dropped, tuple(notes))


@dataclass(frozen=True)
class UserFiles:
    """The files of a user's pair as read, before anything depends on a model."""

    rgb: np.ndarray  # (H, W, 3) of the image file (read_image)
    conversion: str  # what was done to the image's pixels ("" for 8-bit RGB)
    intrinsics: np.ndarray  # (3, 3) float64 for the image's size
    depth: np.ndarray | None  # (H, W) metres, the image's size; None without a depth file
    cloud_to_image: np.ndarray | None  # (4, 4) ground-truth pose; None without a gt file
    points: np.ndarray  # (N, 3) float64 finite points of the cloud
    dropped: int  # points with NaN / infinite coordinates, left out of ``points``


def read_user_files(
    image: PathLike,
    cloud: PathLike,
    intrinsics: PathLike,
    *,
    depth: PathLike | None = None,
    gt: PathLike | None = None,
    max_image_pixels: int = MAX_IMAGE_PIXELS,
) -> UserFiles:
    """Read every file of a user's pair once, in this order: image, intrinsics (checked against the
    image's size), depth (must be the image's size), pose, cloud. The first problem raises one line."""
    image, cloud, intrinsics = Path(image), Path(cloud), Path(intrinsics)
    rgb, conversion = read_image(image, max_image_pixels)  # (H, W, 3)
    size = rgb.shape[:2]
    camera = read_intrinsics(intrinsics, size)
    depth_map = None
    if depth is not None:
        depth_map = read_user_depth(Path(depth))
        if depth_map.shape != size:
            raise ValueError(
                f"{depth}: depth is {depth_map.shape[1]}x{depth_map.shape[0]}, the image {image} is "
                f"{size[1]}x{size[0]}"
            )
    cloud_to_image = read_pose(Path(gt)) if gt is not None else None
    points, dropped = read_cloud(cloud)  # (N, 3) finite
    return UserFiles(rgb, conversion, camera, depth_map, cloud_to_image, points, dropped)


# ----------------------------------------------------------------------------- image


def read_user_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres of a user's depth PNG; refused unless 16-bit (millimetres, as prepared)."""
    _check_file(path, "depth")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is not None and raw.dtype != np.uint16:
        raise ValueError(
            f"{path}: depth image of {8 * raw.dtype.itemsize} bits a pixel; expected a 16-bit PNG in "
            "millimetres (8 bits hold at most 255 mm)"
        )
    return read_depth(path)


def read_image(path: Path, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[np.ndarray, str]:
    """(H, W, 3) RGB of an image file, and a note on the conversion ("" for 8-bit RGB).

    The pixels keep the file's type (uint8, uint16, or float32 in [0, 1]) so that an 8-bit RGB file
    gives exactly what :class:`b23d.data.PairDataset` feeds the model; :func:`model_image` scales by the
    type. Grayscale is replicated to RGB (the grayscale weights sum to one: it stays the same grey);
    alpha is composited over white in float32, as skimage's ``rgba2rgb`` does.
    """
    _check_file(path, "image")
    header = _header_size(path, max_pixels)
    if header is not None and header[0] * header[1] > max_pixels:
        raise ValueError(_too_large(path, header, max_pixels))
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: unreadable image (not a format OpenCV decodes)")
    if raw.shape[0] * raw.shape[1] > max_pixels:
        raise ValueError(_too_large(path, raw.shape[:2], max_pixels))
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    if raw.ndim not in (2, 3) or (raw.ndim == 3 and raw.shape[2] not in (3, 4)):
        raise ValueError(f"{path}: expected a grayscale, RGB or RGBA image, got shape {raw.shape}")
    if raw.dtype in (np.uint8, np.uint16):
        full_scale = float(np.iinfo(raw.dtype).max)
    elif raw.dtype in (np.float32, np.float64):
        raw, full_scale = raw.astype(np.float32), 1.0
        if not (np.all(np.isfinite(raw)) and raw.min() >= 0.0 and raw.max() <= 1.0):
            raise ValueError(f"{path}: a floating-point image must hold values in [0, 1]")
    else:
        raise ValueError(f"{path}: unsupported pixel type {raw.dtype} (8- or 16-bit, or float in [0, 1])")
    bits = 8 * raw.dtype.itemsize

    if raw.ndim == 2:
        kind, rgb = "grayscale", np.repeat(raw[:, :, None], 3, axis=2)
    elif raw.shape[2] == 3:
        kind, rgb = "RGB", cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    else:
        kind = "RGBA"
        rgba = cv2.cvtColor(raw, cv2.COLOR_BGRA2RGBA).astype(np.float32) / np.float32(full_scale)
        alpha = rgba[:, :, 3:]
        rgb = rgba[:, :, :3] * alpha + (1.0 - alpha)  # over a white background
    if kind == "RGB" and bits == 8:
        return rgb, ""
    how = ", alpha composited over white" if kind == "RGBA" else ""
    return rgb, f"{bits}-bit {kind} image converted to the model's grayscale in [0, 1]{how}"


def display_rgb(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 of an RGB array of any type :func:`read_image` returns, for the viewers."""
    if rgb.dtype == np.uint8:
        return rgb
    if rgb.dtype == np.uint16:
        return np.round(rgb / 257.0).astype(np.uint8)
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def _header_size(path: Path, max_pixels: int) -> tuple[int, int] | None:
    """(H, W) from the file's header without decoding it (Pillow reads headers lazily), None if Pillow
    does not know the format."""
    from PIL import Image, UnidentifiedImageError

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(path) as handle:
                return int(handle.size[1]), int(handle.size[0])
        except Image.DecompressionBombError:
            # Pillow refuses headers above twice its own limit, before we could read the size; ours is
            # lower, so the image is too large: read the header again without Pillow's limit to say how
            # large (lazily: nothing is decoded).
            saved, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
            try:
                with Image.open(path) as handle:
                    size = int(handle.size[1]), int(handle.size[0])
            finally:
                Image.MAX_IMAGE_PIXELS = saved
            raise ValueError(_too_large(path, size, max_pixels)) from None
        except (UnidentifiedImageError, OSError, ValueError):
            return None


def _too_large(path: Path, size: tuple[int, int], max_pixels: int) -> str:
    return (
        f"{path}: image is {size[1]}x{size[0]} ({size[0] * size[1] / 1e6:.0f} megapixels), the limit is "
        f"{max_pixels / 1e6:.0f}; downscale it (and its intrinsics) first"
    )


# ----------------------------------------------------------------------------- intrinsics


def read_intrinsics(path: Path, image_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) float64 pinhole matrix in the project's pixel convention, checked against the (H, W) image.

    Accepts a 3x3 text matrix, a JSON object with fx / fy / cx / cy (optionally width / height), or a
    COLMAP ``PINHOLE`` / ``SIMPLE_PINHOLE`` camera line.
    """
    _check_file(path, "intrinsics")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: intrinsics file is not text") from None
    if path.suffix.lower() == ".json":
        matrix, size = _intrinsics_from_json(path, text)
    else:
        lines = [
            line.strip() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")
        ]
        if any(_CAMERA_MODEL.fullmatch(token) for line in lines for token in line.split()):
            matrix, size = _intrinsics_from_colmap(path, lines)
        else:
            matrix, size = _intrinsics_from_matrix(path, lines), None
    if size is not None and tuple(size) != tuple(image_size):
        raise ValueError(
            f"{path}: intrinsics are for a {size[1]}x{size[0]} image, the image is "
            f"{image_size[1]}x{image_size[0]}"
        )
    return _check_intrinsics(path, matrix, image_size)


def _intrinsics_from_json(path: Path, text: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object with fx, fy, cx, cy")
    missing = [key for key in ("fx", "fy", "cx", "cy") if key not in data]
    if missing:
        raise ValueError(f"{path}: JSON intrinsics lack {', '.join(missing)}")
    try:
        values = [float(data[key]) for key in ("fx", "fy", "cx", "cy")]
        size = (int(data["height"]), int(data["width"])) if "width" in data and "height" in data else None
    except (TypeError, ValueError):
        raise ValueError(f"{path}: fx, fy, cx, cy (and width, height) must be numbers") from None
    return intrinsics_matrix(*values), size


def _intrinsics_from_colmap(path: Path, lines: list[str]) -> tuple[np.ndarray, tuple[int, int]]:
    if len(lines) != 1:
        raise ValueError(f"{path}: a COLMAP camera file must hold one camera, found {len(lines)} lines")
    tokens = lines[0].split()
    names = [i for i, token in enumerate(tokens) if _CAMERA_MODEL.fullmatch(token)]
    model = tokens[names[0]].upper()
    values = tokens[names[0] + 1 :]
    expected = {"PINHOLE": 6, "SIMPLE_PINHOLE": 5}
    if model not in expected:
        raise ValueError(
            f"{path}: COLMAP camera model {model} is not a pinhole without distortion; undistort the image "
            "(colmap image_undistorter) and give its PINHOLE camera"
        )
    try:
        numbers = [float(value) for value in values]
    except ValueError:
        raise ValueError(f"{path}: {model} parameters must be numbers, got {' '.join(values)}") from None
    if len(numbers) != expected[model] or names[0] > 1:
        raise ValueError(
            f"{path}: expected '[ID] {model} W H {'f' if model == 'SIMPLE_PINHOLE' else 'fx fy'} cx cy'"
        )
    width, height = numbers[:2]
    if model == "PINHOLE":
        fx, fy, cx, cy = numbers[2:]
    else:
        fx, cx, cy = numbers[2:]
        fy = fx
    # COLMAP's first pixel centre is (0.5, 0.5); the project's (OpenCV's) is (0, 0).
    return intrinsics_matrix(fx, fy, cx - 0.5, cy - 0.5), (int(height), int(width))


def _intrinsics_from_matrix(path: Path, lines: list[str]) -> np.ndarray:
    try:
        values = [float(token) for line in lines for token in line.replace(",", " ").split()]
    except ValueError:
        values = []
    if len(values) != 9:
        raise ValueError(
            f"{path}: expected a 3x3 matrix, a JSON object with fx, fy, cx, cy or a COLMAP PINHOLE line"
        )
    return np.array(values, dtype=np.float64).reshape(3, 3)


def _check_intrinsics(path: Path, matrix: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    height, width = image_size
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{path}: intrinsics hold NaN or infinite values")
    if not np.allclose(matrix[2], [0.0, 0.0, 1.0]) or matrix[1, 0] != 0.0:
        raise ValueError(f"{path}: not a pinhole matrix (expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])")
    if matrix[0, 1] != 0.0:
        raise ValueError(f"{path}: intrinsics with skew ({matrix[0, 1]}) are not supported")
    fx, fy, cx, cy = matrix[0, 0], matrix[1, 1], matrix[0, 2], matrix[1, 2]
    if fx <= 0 or fy <= 0:
        raise ValueError(f"{path}: focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    # The image spans [-0.5, W - 0.5] x [-0.5, H - 0.5] in the pixel-centre convention.
    if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
        raise ValueError(
            f"{path}: principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image; "
            "are the intrinsics for another resolution?"
        )
    return matrix.astype(np.float64)


# ----------------------------------------------------------------------------- cloud and pose


def read_cloud(path: Path) -> tuple[np.ndarray, int]:
    """(N, 3) float64 finite points of a cloud file and the number of NaN / infinite points dropped."""
    _check_file(path, "point cloud")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            points = np.load(path, allow_pickle=False)
        except (ValueError, EOFError, OSError) as error:
            raise ValueError(f"{path}: not a plain .npy array ({error})") from None
        if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.number):
            raise ValueError(f"{path}: expected a numeric (N, 3) array, got {points.dtype} {points.shape}")
    elif suffix in OPEN3D_SUFFIXES:
        points = _read_open3d_cloud(path)
    else:
        raise ValueError(f"{path}: unknown point cloud format {suffix!r} (use {', '.join(CLOUD_SUFFIXES)})")
    if len(points) == 0:
        raise ValueError(f"{path}: the point cloud is empty")
    points = points.astype(np.float64)
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        raise ValueError(f"{path}: all {len(points)} points have NaN or infinite coordinates")
    return points[finite], int((~finite).sum())


def _read_open3d_cloud(path: Path) -> np.ndarray:
    import open3d as o3d

    # A PLY header is checked against the file's size first: Open3D allocates whatever it claims and
    # zero-fills the vertices a truncated file lacks.
    header = check_ply(path) if path.suffix.lower() == ".ply" else None
    with (
        o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error),
        _captured_native_stderr() as messages,
    ):
        cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points)
    if len(points) == 0:
        reason = f" ({messages[0].strip()})" if messages else ""
        raise ValueError(f"{path}: no points read: empty or not a valid {path.suffix} file{reason}")
    errors = [m.strip() for m in messages if "error" in m.lower() or "failed" in m.lower()]
    if header is not None and (errors or len(points) != header.vertex_count):
        reason = (
            errors[0] if errors else f"{len(points)} of the {header.vertex_count} vertices its header claims"
        )
        raise ValueError(f"{path}: the PLY file could not be read whole ({reason})")
    return points


@contextmanager
def _captured_native_stderr() -> Iterator[list[str]]:
    """Collect what C code writes to file descriptor 2 (open3d's PLY parser reports errors there)."""
    lines: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as buffer:
        os.dup2(buffer.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            buffer.seek(0)
            lines.extend(buffer.read().decode("utf-8", errors="replace").splitlines())


def read_pose(path: Path) -> np.ndarray:
    """(4, 4) float64 rigid cloud -> camera transform from a text matrix."""
    _check_file(path, "pose")
    try:
        matrix = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise ValueError(f"{path}: not a 4x4 text matrix ({error})") from None
    try:
        return check_rigid(matrix, name=str(path))
    except NotRigidError as error:
        raise ValueError(str(error)) from None


def _check_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: the {what} file is empty")


__all__ = [
    "CLOUD_SUFFIXES",
    "MAX_IMAGE_PIXELS",
    "UserFiles",
    "UserPair",
    "read_cloud",
    "read_image",
    "read_intrinsics",
    "read_pose",
    "read_user_files",
    "read_user_pair",
    "required_points",
]
