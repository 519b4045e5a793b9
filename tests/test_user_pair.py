"""A user's own pair read into a PairSample: formats, conversions, the resize, and every bad input.

The pair is one the procedural generator made (``tiny_prepared``, 160x120, noise-free depth), written out
as a user would have it: PNG + PLY + an intrinsics file (+ depth PNG and ground-truth pose).
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.io
import torch

from b23d.config import get_config
from b23d.data import PairDataset
from b23d.data.dataset import model_image
from b23d.data.sample import MissingGroundTruthError
from b23d.data.user_pair import read_cloud, read_image, read_intrinsics, read_user_pair, required_points
from b23d.geometry import apply_transform, project
from b23d.metrics import inlier_ratio, pose_errors
from b23d.model.pose import PnPRansac
from tests.support.user_files import write_ply, write_user_files

CONFIG = get_config("synth-small")  # 240x320 input: the 160x120 pair is upscaled, intrinsics with it


@pytest.fixture(scope="module")
def generated(tiny_prepared, tmp_path_factory) -> dict:
    """Test pair 0 of the generated dataset as user files, with its prepared-layout truth."""
    files = write_user_files(tiny_prepared, "test", 0, tmp_path_factory.mktemp("user_pair"))
    return {**files, "K": np.loadtxt(files["intrinsics"]), "root": tiny_prepared}


def test_generated_pair_reads_as_the_prepared_dataset_reads_it(generated):
    pair = read_user_pair(
        generated["image"], generated["cloud"], generated["intrinsics"], CONFIG,
        depth=generated["depth"], gt=generated["gt"],
    )  # fmt: skip
    prepared = PairDataset(generated["root"], "test", image_size=CONFIG.image_size)[0]
    sample = pair.sample
    assert tuple(sample.image.shape) == CONFIG.image_size and pair.original_size == (120, 160)
    torch.testing.assert_close(sample.image, prepared.image)
    torch.testing.assert_close(sample.intrinsics, prepared.intrinsics)
    torch.testing.assert_close(sample.depth, prepared.depth)
    torch.testing.assert_close(sample.cloud_to_image, prepared.cloud_to_image)
    assert torch.equal(sample.rgb, prepared.rgb)
    assert pair.cloud_points == len(prepared.points) and pair.dropped_points == 0
    if len(prepared.points) <= CONFIG.point_backbone.max_points:
        torch.testing.assert_close(sample.points, prepared.points)
    else:
        assert len(sample.points) == CONFIG.point_backbone.max_points
    assert sample.has_ground_truth


def test_exact_correspondences_agree_with_the_resized_depth_and_give_back_the_pose(generated):
    """Project the cloud with the ground truth and the scaled intrinsics: the matches agree with the
    resized depth (IR), and PnP + RANSAC on them returns the ground truth. With the file's unscaled
    intrinsics the same check fails, so it does test the scaling."""
    pair = read_user_pair(
        generated["image"], generated["cloud"], generated["intrinsics"], CONFIG,
        depth=generated["depth"], gt=generated["gt"],
    )  # fmt: skip
    sample = pair.sample
    height, width = CONFIG.image_size

    def exact_matches(intrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        uv, z = project(apply_transform(sample.cloud_to_image, sample.points), intrinsics)
        keep = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < width - 1) & (uv[:, 1] > 0) & (uv[:, 1] < height - 1)
        return uv[keep], sample.points[keep]

    pixels, points = exact_matches(sample.intrinsics)
    assert len(pixels) > 500
    visible = inlier_ratio(pixels, points, sample.depth, sample.intrinsics, sample.cloud_to_image, 0.05)
    assert visible > 0.6  # the rest are hidden behind other surfaces
    wrong = torch.from_numpy(generated["K"]).float()  # the 160x120 file's intrinsics
    wrong_pixels, wrong_points = exact_matches(wrong)
    assert inlier_ratio(wrong_pixels, wrong_points, sample.depth, wrong, sample.cloud_to_image) < visible / 2

    estimate = PnPRansac(reprojection_error=CONFIG.pose.reprojection_error)(pixels, points, sample.intrinsics)
    assert estimate.success and estimate.num_inliers > 0.95 * len(pixels)
    rmse, rre, rte = pose_errors(sample.points, sample.cloud_to_image, estimate.transform)
    assert rmse < 1e-3 and rre < 0.05 and rte < 1e-3


def test_without_ground_truth_the_sample_has_none_and_refuses_the_consumers_that_need_it(generated):
    sample = read_user_pair(generated["image"], generated["cloud"], generated["intrinsics"], CONFIG).sample
    assert sample.depth is None and sample.cloud_to_image is None and not sample.has_ground_truth
    assert sample.to("cpu").cloud_to_image is None
    with pytest.raises(MissingGroundTruthError, match="build_patch_targets: pair .*photo.png has no ground"):
        sample.require_ground_truth("build_patch_targets")
    with_pose = read_user_pair(
        generated["image"], generated["cloud"], generated["intrinsics"], CONFIG, gt=generated["gt"]
    ).sample
    with pytest.raises(MissingGroundTruthError, match=r"\(depth unknown\)"):
        with_pose.require_ground_truth("evaluate_output")


def test_subsampling_is_seeded_and_capped_by_the_model(generated):
    def points(**kwargs) -> torch.Tensor:
        return read_user_pair(
            generated["image"], generated["cloud"], generated["intrinsics"], CONFIG, **kwargs
        ).sample.points

    assert len(points(max_points=500)) == 500
    assert torch.equal(points(max_points=500, seed=1), points(max_points=500, seed=1))
    assert not torch.equal(points(max_points=500, seed=1), points(max_points=500, seed=2))
    with pytest.raises(ValueError, match=r"max_points: must be in 1\.\.8000"):
        points(max_points=CONFIG.point_backbone.max_points + 1)


# ----------------------------------------------------------------------------- intrinsics formats


def test_intrinsics_formats_give_one_matrix(tmp_path):
    fx, fy, cx, cy = 290.0, 292.5, 159.75, 119.25
    expected = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    files = {
        "K.txt": "\n".join(" ".join(f"{v:g}" for v in row) for row in expected),
        "K.json": json.dumps({"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": 320, "height": 240}),
        # COLMAP's first pixel centre is 0.5: the same camera reads 0.5 px larger there.
        "pinhole.txt": f"PINHOLE 320 240 {fx} {fy} {cx + 0.5} {cy + 0.5}",
        "cameras.txt": "# Camera list\n# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 PINHOLE 320 240 {fx} {fy} {cx + 0.5} {cy + 0.5}\n",
    }
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        np.testing.assert_allclose(read_intrinsics(tmp_path / name, (240, 320)), expected, err_msg=name)
    (tmp_path / "simple.txt").write_text(f"SIMPLE_PINHOLE 320 240 {fx} {cx + 0.5} {cy + 0.5}")
    assert read_intrinsics(tmp_path / "simple.txt", (240, 320))[1, 1] == fx


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("290 0 400\n0 290 120\n0 0 1", r"principal point \(400, 120\) lies outside the 320x240 image"),
        ("290 0 160\n0 290 -3\n0 0 1", "principal point .* lies outside"),
        ("0 0 160\n0 290 120\n0 0 1", "focal lengths must be positive, got fx=0"),
        ("-290 0 160\n0 290 120\n0 0 1", "focal lengths must be positive"),
        ("290 0 160\n0 290 120\n0 0 2", "not a pinhole matrix"),
        ("290 1 160\n0 290 120\n0 0 1", "skew"),
        ("290 0 160\n0 nan 120\n0 0 1", "NaN or infinite"),
        ("290 0 160 0 290", "expected a 3x3 matrix, a JSON object"),
        ("PINHOLE 640 480 290 290 160 120", "intrinsics are for a 640x480 image, the image is 320x240"),
        (
            "OPENCV 320 240 290 290 160 120 0.1 0 0 0",
            "camera model OPENCV is not a pinhole without distortion",
        ),
        ("PINHOLE 320 240 290 290 160", r"expected '\[ID\] PINHOLE W H fx fy cx cy'"),
        ("", "the intrinsics file is empty"),
    ],
)
def test_intrinsics_that_do_not_fit_are_one_line_errors(tmp_path, text, message):
    path = tmp_path / "K.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as error:
        read_intrinsics(path, (240, 320))
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)


def test_json_intrinsics_missing_keys(tmp_path):
    path = tmp_path / "K.json"
    path.write_text(json.dumps({"fx": 290, "fy": 290}))
    with pytest.raises(ValueError, match="K.json: JSON intrinsics lack cx, cy"):
        read_intrinsics(path, (240, 320))


# ----------------------------------------------------------------------------- images


def _reference_gray(path: Path) -> np.ndarray:
    """What 2D3D-MATR feeds its model: skimage's as_gray, mean subtracted."""
    gray = skimage.io.imread(path, as_gray=True).astype(np.float64)
    if np.issubdtype(skimage.io.imread(path).dtype, np.integer) and gray.max() > 1:
        # skimage leaves a grayscale file's integers as they are; the model needs [0, 1].
        gray = gray / np.iinfo(skimage.io.imread(path).dtype).max
    return gray - gray.mean()


@pytest.mark.parametrize(
    ("name", "array", "note", "tolerance"),
    [
        ("gray8", np.random.default_rng(0).integers(0, 256, (24, 32), np.uint8), "8-bit grayscale", 1e-6),
        (
            "gray16",
            np.random.default_rng(1).integers(0, 65536, (24, 32), np.uint16),
            "16-bit grayscale",
            1e-6,
        ),
        ("rgba8", np.random.default_rng(2).integers(0, 256, (24, 32, 4), np.uint8), "alpha composited", 1e-6),
        # skimage's reader (Pillow) cuts 16-bit RGB to 8 bits; ours keeps 16: they differ by < 1/255.
        ("rgb16", np.random.default_rng(3).integers(0, 65536, (24, 32, 3), np.uint16), "16-bit RGB", 1 / 255),
    ],
)
def test_image_types_are_converted_as_the_reference_reads_them(tmp_path, name, array, note, tolerance):
    path = tmp_path / f"{name}.png"
    assert cv2.imwrite(str(path), array)
    rgb, conversion = read_image(path)
    assert rgb.shape == (24, 32, 3)
    assert note in conversion
    np.testing.assert_allclose(model_image(rgb), _reference_gray(path), atol=tolerance)


def test_a_plain_8bit_rgb_image_needs_no_note(generated):
    rgb, conversion = read_image(generated["image"])
    assert conversion == "" and rgb.shape == (120, 160, 3)


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` (its pixel data is a few bytes)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(
    ("width", "height", "message"),
    [
        (12000, 10000, "12000x10000 \\(120 megapixels\\), the limit is 100"),
        (20000, 20000, "20000x20000 \\(400 megapixels\\), the limit is 100"),  # past Pillow's own limit
    ],
)
def test_a_huge_image_is_refused_from_its_header(tmp_path, width, height, message):
    path = tmp_path / "huge.png"
    path.write_bytes(_png_header(width, height))  # decoding it would take gigabytes
    with pytest.raises(ValueError, match=message):
        read_image(path)


def test_an_image_too_small_for_the_model_is_refused(generated, tmp_path):
    height, width = CONFIG.image_size
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.full((1, 1, 3), 128, np.uint8))
    intrinsics = tmp_path / "K.txt"
    intrinsics.write_text("1 0 0.5\n0 1 0.5\n0 0 1\n")
    with pytest.raises(
        ValueError, match=rf"tiny\.png: image is 1x1, too small for the model's {width}x{height}"
    ):
        read_user_pair(tiny, generated["cloud"], intrinsics, CONFIG)


def test_the_image_limit_is_a_parameter(tmp_path):
    path = tmp_path / "small.png"
    cv2.imwrite(str(path), np.zeros((40, 50, 3), np.uint8))
    with pytest.raises(ValueError, match="50x40"):
        read_image(path, max_pixels=1999)
    assert read_image(path, max_pixels=2000)[0].shape == (40, 50, 3)


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"", "the image file is empty"), (b"not an image at all", "unreadable image")],
)
def test_empty_or_unreadable_images(tmp_path, content, message):
    path = tmp_path / "photo.png"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message):
        read_image(path)
    with pytest.raises(FileNotFoundError, match="nope.png: image file not found"):
        read_image(tmp_path / "nope.png")


# ----------------------------------------------------------------------------- clouds


def test_non_finite_points_are_dropped_and_counted(generated, tmp_path):
    points = np.load(
        generated["root"] / "data" / PairDataset(generated["root"], "test").entries[0]["cloud_file"]
    )
    broken = points.astype(np.float64).copy()
    broken[[3, 50, 51]] = [[np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf]]
    for path in (tmp_path / "scan.npy", tmp_path / "scan.xyz", tmp_path / "scan.pcd"):
        if path.suffix == ".npy":
            np.save(path, broken)
        else:
            write_ply(path, broken)
        finite, dropped = read_cloud(path)
        assert dropped == 3 and len(finite) == len(points) - 3, path.suffix
        np.testing.assert_allclose(finite, np.delete(points, [3, 50, 51], axis=0), atol=1e-5)
    pair = read_user_pair(generated["image"], tmp_path / "scan.npy", generated["intrinsics"], CONFIG)
    assert pair.dropped_points == 3
    assert any(f"dropped 3 of {len(points)} points with NaN or infinite" in note for note in pair.notes)


def test_a_cloud_with_too_few_points_is_refused(generated, tmp_path):
    needed = required_points(CONFIG)
    assert needed == CONFIG.matching.node_min_points + 1
    path = tmp_path / "few.npy"
    np.save(path, np.random.default_rng(0).normal(size=(needed - 1, 3)))
    with pytest.raises(
        ValueError, match=f"few.npy: {needed - 1} usable points, the model needs at least {needed}"
    ):
        read_user_pair(generated["image"], path, generated["intrinsics"], CONFIG)
    np.save(path, np.random.default_rng(0).normal(size=(needed, 3)))
    assert (
        len(read_user_pair(generated["image"], path, generated["intrinsics"], CONFIG).sample.points) == needed
    )


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("scan.ply", b"", "the point cloud file is empty"),
        ("scan.ply", b"garbage, not a ply", r"scan\.ply: not a PLY file \(it does not start with 'ply'\)"),
        ("scan.pcd", b"garbage", r"no points read: empty or not a valid \.pcd file"),
        ("scan.xyz", b"# nothing here\n", r"no points read"),
        ("scan.npy", b"\x93NUMPY garbage", "not a plain .npy array"),
        ("scan.txt", b"0 0 0", "unknown point cloud format '.txt'"),
    ],
)
def test_empty_or_unreadable_clouds_are_one_line_errors(tmp_path, capfd, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as error:
        read_cloud(path)
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)
    captured = capfd.readouterr()
    assert captured.err == "" and captured.out == ""  # open3d's own complaints are folded into the line


def test_npy_clouds_must_be_n_by_3_and_finite_somewhere(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros(12))
    with pytest.raises(ValueError, match=r"expected a numeric \(N, 3\) array"):
        read_cloud(tmp_path / "flat.npy")
    np.save(tmp_path / "nan.npy", np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="all 10 points have NaN or infinite coordinates"):
        read_cloud(tmp_path / "nan.npy")
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    with pytest.raises(ValueError, match="the point cloud is empty"):
        read_cloud(tmp_path / "empty.npy")


# ----------------------------------------------------------------------------- depth and pose


def test_depth_of_another_size_and_a_non_rigid_pose_are_refused(generated, tmp_path):
    small = tmp_path / "depth.png"
    cv2.imwrite(str(small), np.zeros((60, 80), np.uint16))
    with pytest.raises(ValueError, match="depth.png: depth is 80x60, the image .* is 160x120"):
        read_user_pair(generated["image"], generated["cloud"], generated["intrinsics"], CONFIG, depth=small)
    pose = tmp_path / "gt.txt"
    np.savetxt(pose, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="gt.txt: rotation part is not orthonormal"):
        read_user_pair(generated["image"], generated["cloud"], generated["intrinsics"], CONFIG, gt=pose)
    np.savetxt(pose, np.eye(3))
    with pytest.raises(ValueError, match=r"gt.txt: expected a 4x4 matrix, got shape \(3, 3\)"):
        read_user_pair(generated["image"], generated["cloud"], generated["intrinsics"], CONFIG, gt=pose)
