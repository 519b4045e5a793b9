"""PairDataset over prepared roots, and the restricted unpickler that reads their metadata."""

from __future__ import annotations

import collections
import os
import pickle
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from b23d.data import PairDataset, PairSample, collate_single
from b23d.data.dataset import AUG_JITTER, AUG_MAX_ANGLE, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE
from b23d.data.manifest import MetadataError
from b23d.data.prepare import PrepareConfig, prepare_dataset
from b23d.data.safe_pickle import UnsafePickleError, safe_dump_pickle, safe_load_pickle
from b23d.geometry import apply_transform, project, rotation_error_deg
from tests.test_raw_readers import write_7scenes

K = np.array([[60.0, 0.0, 39.5], [0.0, 60.0, 29.5], [0.0, 0.0, 1.0]])


def gt_depth_disagreement(sample: PairSample) -> np.ndarray:
    """|projected z - image depth| for the points that land on a pixel with depth (metres)."""
    camera = apply_transform(sample.cloud_to_image.double(), sample.points.double()).numpy()
    uv, z = project(camera, sample.intrinsics.double().numpy())
    cols, rows = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    height, width = sample.depth.shape
    inside = (z > 0) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    depth = sample.depth.numpy()[rows[inside], cols[inside]]
    return np.abs(depth[depth > 0] - z[inside][depth > 0])


def write_prepared(root, depth_mm=None, cloud=None, entries=None, split="train"):
    """A one-pair prepared root written by hand (not by prepare)."""
    scene = root / "data" / "sc"
    scene.mkdir(parents=True, exist_ok=True)
    np.savetxt(scene / "camera-intrinsics.txt", K)
    rgb = np.zeros((60, 80, 3), np.uint8)
    rgb[..., 0], rgb[..., 1] = np.arange(80, dtype=np.uint8)[None] * 3, 100
    cv2.imwrite(str(scene / "color_000.png"), rgb[..., ::-1])
    depth_mm = np.full((60, 80), 2000, np.uint16) if depth_mm is None else depth_mm
    cv2.imwrite(str(scene / "depth_000.png"), depth_mm)
    cloud = np.random.default_rng(0).uniform(-1, 1, (500, 3)).astype(np.float32) if cloud is None else cloud
    np.save(scene / "cloud_000.npy", cloud)
    entry = {
        "scene_name": "sc",
        "image_file": "sc/color_000.png",
        "depth_file": "sc/depth_000.png",
        "cloud_file": "sc/cloud_000.npy",
        "overlap": np.float64(0.75),
        "cloud_to_image": np.eye(4),
    }
    safe_dump_pickle([entry] if entries is None else entries, root / "metadata" / f"{split}.pkl")
    return rgb


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("prepared")
    write_7scenes(tmp_path / "raw", sequences={1: 10, 2: 5, 3: 5})
    config = PrepareConfig(
        "7scenes", tmp_path / "raw", tmp_path / "out", frames_per_fragment=5, progress=False
    )
    prepare_dataset(config)
    return tmp_path / "out"


# ---------------------------------------------------------------- smoke / shapes


def test_items_are_typed_samples(root):
    dataset = PairDataset(root, "train")
    assert len(dataset) == 4
    sample = dataset[0]
    assert isinstance(sample, PairSample) and sample.index == 0
    assert sample.image.shape == (60, 80) and sample.image.dtype == torch.float32
    assert sample.depth.shape == (60, 80) and sample.depth.dtype == torch.float32
    assert sample.points.ndim == 2 and sample.points.shape[1] == 3 and sample.points.dtype == torch.float32
    assert sample.intrinsics.shape == (3, 3) and sample.cloud_to_image.shape == (4, 4)
    assert sample.rgb.shape == (60, 80, 3) and sample.rgb.dtype == torch.uint8
    assert sample.scene_name == "room" and sample.image_file.startswith("room/seq-01/color_")
    assert 0.5 <= sample.overlap <= 1.0
    assert collate_single([sample]) is sample
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, collate_fn=collate_single)
    assert sum(1 for _ in loader) == 4


def test_split_names_map_to_the_pickles_that_exist(root):
    assert len(PairDataset(root, "test")) > 0  # test-full.pkl
    assert len(PairDataset(root, "trainval")) == len(PairDataset(root, "train")) + len(
        PairDataset(root, "val")
    )
    assert PairDataset(root, "val").scenes == ["room"]


# ---------------------------------------------------------------- numbers


def test_image_is_the_references_grayscale_minus_its_mean(tmp_path):
    from skimage.color import rgb2gray

    rgb = write_prepared(tmp_path)
    sample = PairDataset(tmp_path, "train")[0]
    gray = rgb2gray(rgb)
    np.testing.assert_allclose(sample.image.numpy(), gray - gray.mean(), atol=1e-6)
    assert abs(float(sample.image.mean())) < 1e-6
    np.testing.assert_array_equal(sample.rgb.numpy(), rgb)


def test_depth_is_metres_cut_at_six(tmp_path):
    depth = np.full((60, 80), 1500, np.uint16)
    depth[0, :4] = [0, 65535, 7000, 6000]
    write_prepared(tmp_path, depth_mm=depth)
    got = PairDataset(tmp_path, "train")[0].depth.numpy()
    np.testing.assert_allclose(got[0, :5], [0.0, 0.0, 0.0, 6.0, 1.5])


def test_ground_truth_puts_the_fragment_on_the_image_depth(root):
    for split in ("train", "test"):
        for sample in PairDataset(root, split):
            assert np.median(gt_depth_disagreement(sample)) < 0.005


@pytest.mark.parametrize("size", [(30, 40), (90, 120), (48, 80)])
def test_resize_scales_intrinsics_consistently(root, size):
    original = PairDataset(root, "train")[1]
    sample = PairDataset(root, "train", image_size=size)[1]
    assert sample.image.shape == size and sample.depth.shape == size and sample.rgb.shape == (*size, 3)
    assert sample.intrinsics[0, 0] == pytest.approx(float(original.intrinsics[0, 0]) * size[1] / 80, rel=1e-6)
    # Nearest-neighbour depth + pixel-centre intrinsics: the ground truth still lands on the depth
    # (coarser pixels span more depth on slanted walls; dropping the half-pixel shift doubles this).
    assert np.median(gt_depth_disagreement(sample)) < 0.005 * max(1.0, 80 / size[1])
    torch.testing.assert_close(sample.points, original.points)


def test_max_points_subsample_is_deterministic(root):
    full = PairDataset(root, "train")[2].points
    a = PairDataset(root, "train", max_points=100, seed=3)[2].points
    b = PairDataset(root, "train", max_points=100, seed=3)[2].points
    c = PairDataset(root, "train", max_points=100, seed=4)[2].points
    assert a.shape == (100, 3) and torch.equal(a, b) and not torch.equal(a, c)
    rows = {tuple(p) for p in full.tolist()}
    assert all(tuple(p) in rows for p in a.tolist())
    assert PairDataset(root, "train", max_points=10**6)[2].points.shape == full.shape


def test_augmentation_keeps_the_ground_truth_exact(root):
    plain = PairDataset(root, "train")[0]
    dataset = PairDataset(root, "train", augment=True, seed=7)
    for epoch in range(4):
        dataset.set_epoch(epoch)
        moved = dataset[0]
        before = apply_transform(plain.cloud_to_image.double(), plain.points.double())
        after = apply_transform(moved.cloud_to_image.double(), moved.points.double())
        # Same camera-frame points up to the jitter (+-2.5 mm per cloud axis: |j| <= 2.5 mm * sqrt 3).
        assert (after - before).norm(dim=1).max() <= AUG_JITTER * np.sqrt(3) + 1e-5
        uv_before, _ = project(before, plain.intrinsics.double())
        uv_after, _ = project(after, moved.intrinsics.double())
        assert (uv_after - uv_before).abs().max() < 0.5
        # ...but the points themselves moved, by a small rigid motion.
        relative = (moved.cloud_to_image.double().inverse() @ plain.cloud_to_image.double()).numpy()
        assert rotation_error_deg(relative[:3, :3], np.eye(3)) <= np.degrees(AUG_MAX_ANGLE) + 1e-3
        assert (moved.points - plain.points).abs().max() > 2 * AUG_JITTER
    dataset.set_epoch(1)
    assert torch.equal(dataset[0].points, dataset[0].points)  # reproducible within an epoch
    first = dataset[0].points
    dataset.set_epoch(2)
    assert not torch.equal(dataset[0].points, first)  # fresh draw per epoch


def test_light_data_modules_do_not_import_torch():
    code = (
        "import sys, b23d.data, b23d.data.safe_pickle, b23d.data.prepare, b23d.data.raw.rgbdv2; "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_sample_moves_to_a_device(root):
    sample = PairDataset(root, "train")[0].to("cpu")
    assert sample.points.device.type == "cpu"


# ---------------------------------------------------------------- exceptions


def test_missing_split_names_the_path(root):
    with pytest.raises(FileNotFoundError, match=r"metadata/nope\.pkl: no metadata for split 'nope'"):
        PairDataset(root, "nope")


def test_empty_split_names_the_file(tmp_path):
    write_prepared(tmp_path, entries=[])
    with pytest.raises(ValueError, match=r"train\.pkl: the split has no pairs"):
        PairDataset(tmp_path, "train")


@pytest.mark.parametrize(
    ("cloud", "message"),
    [
        (np.zeros((5, 2), np.float32), r"cloud_000\.npy: expected an \(N, 3\) array"),
        (np.zeros((0, 3), np.float32), r"cloud_000\.npy: the point cloud is empty"),
        (np.full((4, 3), np.nan, np.float32), r"cloud_000\.npy: the point cloud has NaN"),
    ],
)
def test_bad_clouds_name_the_file(tmp_path, cloud, message):
    write_prepared(tmp_path, cloud=cloud)
    with pytest.raises(ValueError, match=message):
        PairDataset(tmp_path, "train")[0]


def test_bad_entries_and_missing_files_are_named(tmp_path):
    write_prepared(tmp_path, entries=[{"scene_name": "sc"}])
    with pytest.raises(ValueError, match=r"train\.pkl: entry 0 lacks image_file"):
        PairDataset(tmp_path, "train")
    write_prepared(tmp_path)
    os.remove(tmp_path / "data" / "sc" / "depth_000.png")
    with pytest.raises(FileNotFoundError, match=r"depth_000\.png: depth image not found"):
        PairDataset(tmp_path, "train")[0]
    with pytest.raises(IndexError):
        PairDataset(tmp_path, "train")[1]
    with pytest.raises(ValueError, match="image_size"):
        PairDataset(tmp_path, "train", image_size=(0, 4))


def test_poisoned_metadata_is_refused_by_the_dataset(tmp_path):
    write_prepared(tmp_path)
    marker = tmp_path / "pwned"
    (tmp_path / "metadata" / "train.pkl").write_bytes(pickle.dumps([_Exploit(marker)]))
    with pytest.raises(UnsafePickleError, match=r"train\.pkl: refusing to load global '(posix|os)\.system'"):
        PairDataset(tmp_path, "train")
    assert not marker.exists()


# ---------------------------------------------------------------- safe pickle


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class _Unpicklable:
    def __reduce__(self):
        raise RuntimeError("cannot pickle this")


class _EvalExploit:
    def __reduce__(self):
        return eval, ("__import__('os').getcwd()",)


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_metadata_round_trips_under_every_protocol(tmp_path, protocol):
    data = [
        {
            "scene_name": "chess",
            "overlap": np.float64(0.6),
            "cloud_to_image": np.arange(16.0).reshape(4, 4),
            "ids": np.array([1, 2], np.int32),
            "tags": {"a", "b"},
            "frozen": frozenset({1}),
            "order": collections.OrderedDict(x=1),
            "raw": b"\x00\x01",
            "pair": (1, 2.5, None, True, 1 + 2j),
        }
    ]
    path = tmp_path / "m.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    loaded = safe_load_pickle(path)[0]
    np.testing.assert_array_equal(loaded["cloud_to_image"], data[0]["cloud_to_image"])
    assert loaded["ids"].dtype == np.int32 and loaded["overlap"] == 0.6
    assert {k: v for k, v in loaded.items() if k not in ("cloud_to_image", "ids")} == {
        k: v for k, v in data[0].items() if k not in ("cloud_to_image", "ids")
    }


def test_numpy1_pickles_load(tmp_path):
    legacy = pickle.dumps([np.eye(2)], protocol=2).replace(
        b"numpy._core.multiarray", b"numpy.core.multiarray"
    )
    assert b"numpy.core.multiarray" in legacy
    (tmp_path / "old.pkl").write_bytes(legacy)
    np.testing.assert_array_equal(safe_load_pickle(tmp_path / "old.pkl")[0], np.eye(2))


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_poisoned_pickle_runs_nothing(tmp_path, protocol):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"fine": [1, 2], "evil": [_Exploit(marker)]}, protocol=protocol))
    with pytest.raises(UnsafePickleError, match=r"evil\.pkl: refusing to load global '(posix|os)\.system'"):
        safe_load_pickle(path)
    assert not marker.exists()
    pickle.loads(path.read_bytes())  # the file really was dangerous
    assert marker.exists()


def test_other_globals_are_refused(tmp_path):
    path = tmp_path / "eval.pkl"
    path.write_bytes(pickle.dumps(_EvalExploit()))
    with pytest.raises(UnsafePickleError, match=r"'builtins\.eval'"):
        safe_load_pickle(path)
    path.write_bytes(pickle.dumps(np.load))
    with pytest.raises(UnsafePickleError, match=r"refusing to load global 'numpy"):
        safe_load_pickle(path)
    assert isinstance(UnsafePickleError("x"), ValueError)  # the CLI reports it as one line


def test_unreadable_pickles_name_the_file(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps([1, 2, 3])[:-3])
    with pytest.raises(UnsafePickleError, match=r"cut\.pkl: not a readable pickle"):
        safe_load_pickle(path)
    with pytest.raises(FileNotFoundError, match=r"none\.pkl"):
        safe_load_pickle(tmp_path / "none.pkl")


def test_dump_is_atomic_and_overwrites(tmp_path):
    path = tmp_path / "sub" / "list.pkl"
    safe_dump_pickle([1], path)
    safe_dump_pickle([2, 3], path)
    assert safe_load_pickle(path) == [2, 3]
    assert os.listdir(path.parent) == ["list.pkl"]
    with pytest.raises(RuntimeError, match="cannot pickle"):
        safe_dump_pickle([_Unpicklable()], path)
    assert safe_load_pickle(path) == [2, 3] and os.listdir(path.parent) == ["list.pkl"]


# ---------------------------------------------------------------- hostile metadata


def _entry(**changes):
    entry = {
        "scene_name": "sc",
        "image_file": "sc/color_000.png",
        "depth_file": "sc/depth_000.png",
        "cloud_file": "sc/cloud_000.npy",
        "overlap": 0.75,
        "cloud_to_image": np.eye(4),
    }
    return {**entry, **changes}


def _nan_transform():
    matrix = np.eye(4)
    matrix[0, 3] = np.nan
    return matrix


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"cloud_to_image": _nan_transform()}, r"entry 0 cloud_to_image: holds NaN or infinite"),
        ({"cloud_to_image": np.full((4, 4), np.inf)}, r"entry 0 cloud_to_image: holds NaN or infinite"),
        ({"cloud_to_image": 2 * np.eye(4)}, r"entry 0 cloud_to_image: not a rigid transform"),
        ({"cloud_to_image": [["a"] * 4] * 4}, r"entry 0 cloud_to_image: expected"),
        ({"image_file": "/etc/passwd"}, r"entry 0 image_file: '/etc/passwd' is absolute"),
        (
            {"depth_file": "../../secret.png"},
            r"entry 0 depth_file: '../../secret.png' leaves the data folder",
        ),
        ({"cloud_file": "sc/../../x.npy"}, r"entry 0 cloud_file: .* leaves the data folder"),
        ({"image_file": 7}, r"entry 0 image_file: expected a relative path string, got int"),
        ({"scene_name": "../.."}, r"entry 0 scene_name: .* leaves the data folder"),
        ({"overlap": float("nan")}, r"entry 0 overlap: expected a number in \[0, 1\]"),
        ({"overlap": "high"}, r"entry 0 overlap: expected a number in \[0, 1\]"),
    ],
)
def test_malformed_entries_are_refused_naming_file_and_field(tmp_path, changes, message):
    write_prepared(tmp_path, entries=[_entry(**changes)])
    with pytest.raises(MetadataError, match=r"train\.pkl: " + message) as error:
        PairDataset(tmp_path, "train")
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("fx", "fy", "message"),
    [(-60.0, 60.0, "fx = -60 is not positive"), (60.0, 0.0, "fy = 0 is not positive")],
)
def test_non_positive_focal_lengths_are_refused(tmp_path, fx, fy, message):
    write_prepared(tmp_path)
    matrix = K.copy()
    matrix[0, 0], matrix[1, 1] = fx, fy
    np.savetxt(tmp_path / "data" / "sc" / "camera-intrinsics.txt", matrix)
    with pytest.raises(MetadataError, match=r"camera-intrinsics\.txt: focal length " + message):
        PairDataset(tmp_path, "train")[0]


@pytest.mark.parametrize(("height", "width"), [(5000, 5000), (2, 9000)])
def test_an_image_beyond_the_size_limit_is_refused_before_decoding(tmp_path, height, width):
    write_prepared(tmp_path)
    cv2.imwrite(str(tmp_path / "data" / "sc" / "color_000.png"), np.zeros((height, width), np.uint8))
    with pytest.raises(MetadataError, match=rf"color_000\.png: image is {width}x{height}, beyond the limit"):
        PairDataset(tmp_path, "train")[0]
    assert height * width > MAX_IMAGE_PIXELS or max(height, width) > MAX_IMAGE_SIDE


@pytest.mark.parametrize("rows", [10**9, 6_000_000])
def test_a_cloud_header_claiming_many_points_is_one_line_without_reading(tmp_path, rows):
    """A 1000-byte file whose header claims 10^9 points (not read: the file is too short), and a real
    file beyond the point limit (6 M points, refused from the mapped header)."""
    write_prepared(tmp_path)
    path = tmp_path / "data" / "sc" / "cloud_000.npy"
    with open(path, "wb") as handle:
        header = {"descr": "<f4", "fortran_order": False, "shape": (rows, 3)}
        np.lib.format.write_array_header_1_0(handle, header)
        if rows == 10**9:
            handle.write(b"\0" * 1000)
        else:
            handle.truncate(handle.tell() + rows * 12)  # sparse file: no disk space taken
    with pytest.raises(MetadataError, match=r"cloud_000\.npy: (not a plain \.npy|6000000 points, beyond)"):
        PairDataset(tmp_path, "train")[0]
