"""Raw 7-Scenes / RGB-D Scenes V2 readers on small hand-made folders.

The helpers at the top write exact, noise-free sequences (a camera moving inside a box-shaped room,
depth ray-cast analytically) in both real layouts; test_prepare and test_dataset reuse them.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from b23d.data.raw import rgbdv2, sevenscenes
from b23d.data.raw.common import BadFrameError, CameraIntrinsics, depth_to_metres, load_intrinsics
from b23d.geometry import (
    apply_transform,
    depth_to_points,
    make_transform,
    rotation_to_quaternion,
    scale_intrinsics,
)

ROOM_MIN = np.array([-2.0, -1.5, -2.5])
ROOM_MAX = np.array([2.0, 1.5, 3.0])


def small_intrinsics(focal: float, width: int = 80, height: int = 60) -> CameraIntrinsics:
    """The real 640x480 camera scaled to ``width`` x ``height`` (pixel-centre convention)."""
    k = scale_intrinsics(
        np.array([[focal, 0, 320.0], [0, focal, 240.0], [0, 0, 1]]), width / 640, height / 480
    )
    return CameraIntrinsics(width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2])


def trajectory(count: int, phase: float = 0.0) -> list[np.ndarray]:
    """Camera-to-world poses drifting slowly through the room, looking roughly along +z."""
    from scipy.spatial.transform import Rotation

    poses = []
    for i in range(count):
        s = phase + 0.02 * i
        rotation = Rotation.from_euler("yxz", [0.3 * np.sin(s), 0.1 * np.cos(1.3 * s), 0.05 * s]).as_matrix()
        poses.append(
            make_transform(rotation, [0.4 * np.sin(s), 0.2 * np.cos(s), -0.5 + 0.5 * np.sin(0.7 * s)])
        )
    return poses


def render_room(pose: np.ndarray, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (metres) of the room's walls seen from ``pose``, and a checkerboard colour image."""
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float64)
    rays = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1
    )
    directions = rays @ pose[:3, :3].T  # (H, W, 3) world, camera z = 1
    origin = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        exits = np.where(directions > 0, (ROOM_MAX - origin) / directions, (ROOM_MIN - origin) / directions)
    exits[~np.isfinite(exits) | (exits <= 0)] = np.inf
    depth = exits.min(axis=-1)  # (H, W): distance along the ray with unit camera z = depth
    hit = origin + directions * depth[..., None]
    checker = (np.floor(hit / 0.25).astype(int).sum(-1) % 2).astype(np.uint8)
    color = np.stack([60 + 150 * checker, 100 + 50 * checker, 200 - 120 * checker], -1).astype(np.uint8)
    return depth, color


def write_7scenes(
    root: Path,
    scene: str = "room",
    sequences: dict[int, int] | None = None,
    train: tuple[int, ...] = (1, 2),
    test: tuple[int, ...] = (3,),
    val: tuple[int, ...] | None = None,
    size: tuple[int, int] = (80, 60),
) -> CameraIntrinsics:
    """A 7-Scenes scene folder; ``sequences`` maps sequence number -> frame count."""
    sequences = sequences or {n: 10 for n in (*train, *test, *(val or ()))}
    intrinsics = small_intrinsics(585.0, *size)
    scene_dir = root / scene
    scene_dir.mkdir(parents=True, exist_ok=True)
    (scene_dir / "intrinsics.json").write_text(json.dumps(intrinsics.__dict__))
    (scene_dir / "TrainSplit.txt").write_text("".join(f"sequence{n}\n" for n in train))
    (scene_dir / "TestSplit.txt").write_text("".join(f"sequence{n}\n" for n in test))
    if val is not None:
        (scene_dir / "ValSplit.txt").write_text("".join(f"sequence{n}\n" for n in val))
    for number, count in sequences.items():
        seq_dir = scene_dir / f"seq-{number:02d}"
        seq_dir.mkdir(exist_ok=True)
        for i, pose in enumerate(trajectory(count, phase=number)):
            depth, color = render_room(pose, intrinsics)
            millimetres = np.round(depth * 1000).astype(np.uint16)
            millimetres[0, 0] = sevenscenes.INVALID_DEPTH  # a pixel without measurement
            cv2.imwrite(str(seq_dir / f"frame-{i:06d}.depth.png"), millimetres)
            cv2.imwrite(str(seq_dir / f"frame-{i:06d}.color.png"), color[..., ::-1])
            np.savetxt(seq_dir / f"frame-{i:06d}.pose.txt", pose)
    return intrinsics


def write_rgbdv2(
    root: Path,
    scenes: tuple[int, ...] = (1,),
    frames: int = 10,
    depth_scale: float = 1000.0,
    size: tuple[int, int] = (80, 60),
) -> CameraIntrinsics:
    """An RGB-D Scenes V2 root with ``scenes``, their poses and a scene cloud sampled on the walls."""
    import open3d as o3d

    intrinsics = small_intrinsics(570.3, *size)
    (root / "pc").mkdir(parents=True, exist_ok=True)
    for number in scenes:
        scene_dir = root / "imgs" / f"scene_{number:02d}"
        scene_dir.mkdir(parents=True, exist_ok=True)
        (scene_dir / "intrinsics.json").write_text(json.dumps(intrinsics.__dict__))
        lines, cloud = [], []
        for i, pose in enumerate(trajectory(frames, phase=number)):
            depth, color = render_room(pose, intrinsics)
            cv2.imwrite(
                str(scene_dir / f"{i:05d}-depth.png"), np.round(depth * depth_scale).astype(np.uint16)
            )
            cv2.imwrite(str(scene_dir / f"{i:05d}-color.png"), color[..., ::-1])
            q = rotation_to_quaternion(pose[:3, :3])
            lines.append(" ".join(f"{x:.9f}" for x in (*q, *pose[:3, 3])))
            cloud.append(apply_transform(pose, depth_to_points(depth, intrinsics.matrix)[0]))
        (root / "pc" / f"{number:02d}.pose").write_text("\n".join(lines) + "\n")
        ply = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(cloud)))
        o3d.io.write_point_cloud(str(root / "pc" / f"{number:02d}.ply"), ply)
    return intrinsics


# ---------------------------------------------------------------- smoke: both layouts read back


def test_7scenes_sequence_reads_frames_in_order(tmp_path):
    intrinsics = write_7scenes(tmp_path, sequences={1: 4, 2: 1, 3: 1})
    sequence = sevenscenes.read_sequence(tmp_path, "room", "seq-01")
    assert [ref.index for ref in sequence.frames] == [0, 1, 2, 3]
    assert sequence.intrinsics == intrinsics
    frame = sequence.load(sequence.frames[2])
    assert frame.color.shape == (60, 80, 3) and frame.color.dtype == np.uint8
    assert frame.depth.shape == (60, 80) and frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.camera_to_world, trajectory(4, phase=1)[2], atol=1e-9)


def test_rgbdv2_sequence_reads_quaternion_poses(tmp_path):
    write_rgbdv2(tmp_path, scenes=(3,), frames=5)
    sequence = rgbdv2.read_sequence(tmp_path, "scene_03")
    assert len(sequence.frames) == 5
    for ref, pose in zip(sequence.frames, trajectory(5, phase=3), strict=True):
        np.testing.assert_allclose(sequence.load(ref).camera_to_world, pose, atol=1e-7)


# ---------------------------------------------------------------- numbers: depth, intrinsics


def test_depth_converts_to_metres_and_invalid_to_zero(tmp_path):
    write_7scenes(tmp_path, sequences={1: 1, 2: 1, 3: 1})
    sequence = sevenscenes.read_sequence(tmp_path, "room", "seq-01")
    frame = sequence.load(sequence.frames[0])
    expected, _ = render_room(trajectory(1, phase=1)[0], sequence.intrinsics)
    assert frame.depth[0, 0] == 0.0  # 65535 = no measurement
    np.testing.assert_allclose(frame.depth[1:, 1:], expected[1:, 1:], atol=0.0006)


def test_depth_to_metres_with_ten_thousand_units():
    raw = np.array([[0, 10000, 25000]], dtype=np.uint16)
    np.testing.assert_allclose(depth_to_metres(raw, 10000.0), [[0.0, 1.0, 2.5]])


def test_real_default_intrinsics_without_json(tmp_path):
    assert load_intrinsics(tmp_path, sevenscenes.DEFAULT_INTRINSICS).matrix.tolist() == [
        [585.0, 0, 320.0],
        [0, 585.0, 240.0],
        [0, 0, 1],
    ]
    assert rgbdv2.DEFAULT_INTRINSICS.fx == 570.3


def test_backprojected_depth_lands_on_the_room_walls(tmp_path):
    # The reader's depth, intrinsics and pose together must put every pixel on a wall of the room.
    write_7scenes(tmp_path, sequences={1: 2, 2: 1, 3: 1})
    sequence = sevenscenes.read_sequence(tmp_path, "room", "seq-01")
    frame = sequence.load(sequence.frames[1])
    world = apply_transform(
        frame.camera_to_world, depth_to_points(frame.depth, sequence.intrinsics.matrix)[0]
    )
    to_wall = np.minimum(np.abs(world - ROOM_MIN), np.abs(world - ROOM_MAX)).min(axis=1)
    assert np.percentile(to_wall, 99) < 0.003


# ---------------------------------------------------------------- split rules


def test_7scenes_split_names_map_to_sequence_folders(tmp_path):
    (tmp_path / "TrainSplit.txt").write_text("sequence1\nsequence2\r\nsequence4\n\n")
    (tmp_path / "TestSplit.txt").write_text("sequence3\n")
    splits = sevenscenes.read_splits(tmp_path)
    assert splits == {
        "train": ["seq-01", "seq-02"],
        "val": ["seq-04"],  # the last train sequence: no ValSplit.txt, >= 2 train sequences
        "trainval": ["seq-01", "seq-02", "seq-04"],
        "test": ["seq-03"],
    }


def test_7scenes_single_train_sequence_has_no_val(tmp_path):
    (tmp_path / "TrainSplit.txt").write_text("sequence1\n")
    (tmp_path / "TestSplit.txt").write_text("sequence2\n")
    splits = sevenscenes.read_splits(tmp_path)
    assert splits["train"] == ["seq-01"] and splits["val"] == []


def test_7scenes_valsplit_file_wins(tmp_path):
    (tmp_path / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
    (tmp_path / "TestSplit.txt").write_text("sequence3\n")
    (tmp_path / "ValSplit.txt").write_text("sequence5\n")
    splits = sevenscenes.read_splits(tmp_path)
    assert splits["train"] == ["seq-01", "seq-02"] and splits["val"] == ["seq-05"]
    assert splits["trainval"] == ["seq-01", "seq-02", "seq-05"]


def test_7scenes_empty_valsplit_means_no_validation(tmp_path):
    (tmp_path / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
    (tmp_path / "TestSplit.txt").write_text("")
    (tmp_path / "ValSplit.txt").write_text("")
    splits = sevenscenes.read_splits(tmp_path)
    assert splits["train"] == ["seq-01", "seq-02"] and splits["val"] == [] and splits["test"] == []


@pytest.mark.parametrize(
    ("scene", "split"),
    [
        ("scene_01", "train"),
        ("scene_08", "train"),
        ("scene_09", "val"),
        ("scene_10", "val"),
        ("scene_14", "test"),
    ],
)
def test_rgbdv2_official_split(scene, split):
    assert rgbdv2.official_split(scene) == split


def test_rgbdv2_scenes_sorted_by_number(tmp_path):
    for name in ("scene_10", "scene_02", "notes"):
        (tmp_path / "imgs" / name).mkdir(parents=True)
    assert rgbdv2.list_scenes(tmp_path) == ["scene_02", "scene_10"]


# ---------------------------------------------------------------- depth scale check


@pytest.mark.parametrize("true_scale", [1000.0, 10000.0])
def test_depth_scale_check_picks_the_scale_that_fits_the_cloud(tmp_path, true_scale):
    write_rgbdv2(tmp_path, scenes=(1,), frames=4, depth_scale=true_scale)
    check = rgbdv2.check_depth_scale(tmp_path, "scene_01")
    assert check.best == true_scale
    wrong = 11000.0 - true_scale
    assert check.median_distance[true_scale] < 0.01 < check.median_distance[wrong]
    assert check.fits_worse(wrong) and not check.fits_worse(true_scale)
    assert "scene_01" in check.describe()


# ---------------------------------------------------------------- exceptions: one line naming the file


def test_colour_depth_size_mismatch_names_both_files(tmp_path):
    write_7scenes(tmp_path, sequences={1: 1, 2: 1, 3: 1})
    color = tmp_path / "room" / "seq-01" / "frame-000000.color.png"
    cv2.imwrite(str(color), np.zeros((30, 40, 3), np.uint8))
    sequence = sevenscenes.read_sequence(tmp_path, "room", "seq-01")
    with pytest.raises(BadFrameError, match=r"frame-000000\.color\.png.*frame-000000\.depth\.png"):
        sequence.load(sequence.frames[0])


def test_non_rigid_pose_names_the_pose_file(tmp_path):
    write_7scenes(tmp_path, sequences={1: 1, 2: 1, 3: 1})
    pose_file = tmp_path / "room" / "seq-01" / "frame-000000.pose.txt"
    np.savetxt(pose_file, np.diag([2.0, 1.0, 1.0, 1.0]))
    sequence = sevenscenes.read_sequence(tmp_path, "room", "seq-01")
    with pytest.raises(BadFrameError, match=r"frame-000000\.pose\.txt.*orthonormal"):
        sequence.load(sequence.frames[0])


def test_missing_colour_and_all_invalid_depth_are_bad_frames(tmp_path):
    write_7scenes(tmp_path, sequences={1: 2, 2: 1, 3: 1})
    seq_dir = tmp_path / "room" / "seq-01"
    (seq_dir / "frame-000000.color.png").unlink()
    cv2.imwrite(str(seq_dir / "frame-000001.depth.png"), np.full((60, 80), 65535, np.uint16))
    sequence = sevenscenes.read_sequence(tmp_path, "room", "seq-01")
    with pytest.raises(BadFrameError, match=r"frame-000000\.color\.png: colour image not found"):
        sequence.load(sequence.frames[0])
    with pytest.raises(BadFrameError, match=r"frame-000001\.depth\.png: no valid depth"):
        sequence.load(sequence.frames[1])


def test_bad_quaternion_line_names_file_and_line(tmp_path):
    write_rgbdv2(tmp_path, scenes=(1,), frames=3)
    pose_file = tmp_path / "pc" / "01.pose"
    lines = pose_file.read_text().splitlines()
    lines[1] = "0 0 0 0 1 2 3"
    pose_file.write_text("\n".join(lines[:2]) + "\n")  # frame 2 has no line at all
    sequence = rgbdv2.read_sequence(tmp_path, "scene_01")
    sequence.load(sequence.frames[0])
    with pytest.raises(BadFrameError, match=r"01\.pose line 2: quaternion"):
        sequence.load(sequence.frames[1])
    with pytest.raises(BadFrameError, match=r"01\.pose: no pose line for frame 00002"):
        sequence.load(sequence.frames[2])


def test_bad_split_line_and_intrinsics_json_name_the_file(tmp_path):
    (tmp_path / "TrainSplit.txt").write_text("seq1\n")
    (tmp_path / "TestSplit.txt").write_text("sequence2\n")
    with pytest.raises(ValueError, match=r"TrainSplit\.txt: expected lines like 'sequence1'"):
        sevenscenes.read_splits(tmp_path)
    (tmp_path / "intrinsics.json").write_text('{"width": 80}')
    with pytest.raises(ValueError, match=r"intrinsics\.json: bad intrinsics file"):
        load_intrinsics(tmp_path, sevenscenes.DEFAULT_INTRINSICS)


def test_missing_roots_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "nope")):
        sevenscenes.list_scenes(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match=r"imgs: RGB-D Scenes V2 image folder not found"):
        rgbdv2.list_scenes(tmp_path)
    with pytest.raises(ValueError, match="no 7-Scenes scene folder"):
        sevenscenes.list_scenes(tmp_path)
