"""Fragment fusion, the overlap definition, and ``b23d prepare`` on small hand-made raw folders."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import b23d.data.prepare as prepare_module
from b23d import cli
from b23d.data.fragments import fragment_overlap, fuse_fragment, visible_mask, voxel_downsample
from b23d.data.prepare import PrepareConfig, prepare_dataset
from b23d.data.raw import sevenscenes
from b23d.data.safe_pickle import safe_dump_pickle, safe_load_pickle
from b23d.geometry import apply_transform, backproject, depth_to_points, invert_transform
from tests.test_raw_readers import (
    ROOM_MAX,
    ROOM_MIN,
    render_room,
    small_intrinsics,
    trajectory,
    write_7scenes,
    write_rgbdv2,
)

FPF = 5  # frames per fragment in these small tests
REPO = Path(__file__).resolve().parents[1]


def distance_to_walls(world: np.ndarray) -> np.ndarray:
    return np.minimum(np.abs(world - ROOM_MIN), np.abs(world - ROOM_MAX)).min(axis=1)


def prepared(tmp_path, dataset="7scenes", **overrides):
    settings = {"frames_per_fragment": FPF, "min_points": 50, "progress": False, **overrides}
    return prepare_dataset(
        PrepareConfig(dataset=dataset, raw=tmp_path / "raw", out=tmp_path / "out", **settings)
    )


# ---------------------------------------------------------------- voxel downsampling


def test_voxel_downsample_averages_points_per_voxel():
    points = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.11, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    out = voxel_downsample(points, 0.1)
    expected = np.array([[-0.01, 0.0, 0.0], [0.015, 0.015, 0.015], [0.11, 0.0, 0.0]])
    np.testing.assert_allclose(out[np.lexsort(out.T[::-1])], expected[np.lexsort(expected.T[::-1])])


def test_voxel_downsample_edge_cases():
    assert voxel_downsample(np.zeros((0, 3)), 0.05).shape == (0, 3)
    with pytest.raises(ValueError, match="voxel_size must be positive"):
        voxel_downsample(np.zeros((3, 3)), 0.0)


def test_voxel_downsample_keeps_one_point_per_voxel():
    points = np.random.default_rng(0).uniform(-1, 1, (20000, 3))
    out = voxel_downsample(points, 0.25)
    assert len(out) == 8**3
    assert len(np.unique(np.floor(out / 0.25), axis=0)) == len(out)


# ---------------------------------------------------------------- fusion


def test_fused_fragment_lies_on_the_walls_in_the_reference_frame():
    intrinsics = small_intrinsics(585.0)
    poses = trajectory(6)
    depths = [render_room(pose, intrinsics)[0] for pose in poses]
    points = fuse_fragment(depths, poses, intrinsics.matrix, poses[0], voxel_size=0.05)
    assert points.dtype == np.float32 and points.shape[1] == 3
    world = apply_transform(poses[0], points.astype(np.float64))
    # Centroids of coplanar samples stay on the plane; only voxels straddling an edge leave it.
    assert np.median(distance_to_walls(world)) < 1e-4
    assert np.percentile(distance_to_walls(world), 95) < 0.02
    assert len(np.unique(np.floor(points / 0.05), axis=0)) == len(points)


def test_fusion_respects_max_depth_and_invalid_pixels():
    intrinsics = small_intrinsics(585.0)
    pose = trajectory(1)[0]
    depth = render_room(pose, intrinsics)[0]
    depth[:, :40] = 0.0  # left half invalid
    max_depth = float(np.median(depth[:, 40:]))
    points = fuse_fragment([depth], [pose], intrinsics.matrix, pose, voxel_size=0.01, max_depth=max_depth)
    uv_x = points[:, 0] / points[:, 2] * intrinsics.fx + intrinsics.cx
    assert len(points) > 100
    assert points[:, 2].max() <= max_depth + 0.01 and uv_x.min() > 40 - 0.5 - 0.1


def test_fusion_needs_matching_inputs():
    with pytest.raises(ValueError, match="as many poses as depth frames"):
        fuse_fragment([np.ones((4, 4))], [], np.eye(3), np.eye(4))


# ---------------------------------------------------------------- overlap definition


def test_a_frames_own_fragment_fully_overlaps_its_image():
    intrinsics = small_intrinsics(585.0)
    pose = trajectory(1)[0]
    depth = render_room(pose, intrinsics)[0]
    points = fuse_fragment([depth], [pose], intrinsics.matrix, pose, voxel_size=0.025)
    assert fragment_overlap(points, np.eye(4), depth, intrinsics.matrix) > 0.97


def test_overlap_tolerance_along_the_viewing_ray():
    k = small_intrinsics(585.0).matrix
    depth = np.full((60, 80), 2.0)
    camera_points, _ = depth_to_points(depth, k)  # one point per pixel centre
    rays = camera_points / np.linalg.norm(camera_points, axis=1, keepdims=True)
    near = camera_points + 0.03 * rays  # same pixel, 3 cm behind the surface
    far = camera_points + 0.045 * rays
    fixed = {"relative_tolerance": 0.0}
    assert visible_mask(near, np.eye(4), depth, k, **fixed).all()
    assert not visible_mask(far, np.eye(4), depth, k, **fixed).any()
    assert fragment_overlap(far, np.eye(4), depth, k, tolerance=0.05, **fixed) == 1.0
    # The default also accepts 3 % of the depth: 6 cm at 2 m.
    assert visible_mask(camera_points + 0.058 * rays, np.eye(4), depth, k).all()
    assert not visible_mask(camera_points + 0.062 * rays, np.eye(4), depth, k).any()


def test_occluded_outside_and_behind_points_do_not_count():
    k = small_intrinsics(585.0).matrix
    depth = np.full((60, 80), 2.0)
    points, uv = depth_to_points(depth, k)
    occluded = depth.copy()
    occluded[:, :20] = 0.5  # something in front of the wall on the left quarter
    occluded[:, 20:30] = 0.0  # no measurement there
    overlap = fragment_overlap(points, np.eye(4), occluded, k)
    assert overlap == pytest.approx(np.mean(uv[:, 0] >= 30))
    behind = np.diag([-1.0, 1.0, -1.0, 1.0])  # rotate 180 degrees about y: everything behind
    assert fragment_overlap(points, behind, depth, k) == 0.0
    shifted = np.eye(4)
    shifted[0, 3] = 10.0  # far to the side: outside the image
    assert fragment_overlap(points, shifted, depth, k) == 0.0
    assert fragment_overlap(points, np.eye(4), np.full((60, 80), 7.0), k) == 0.0  # beyond 6 m
    assert fragment_overlap(np.zeros((0, 3)), np.eye(4), depth, k) == 0.0


def test_overlap_uses_the_pixel_the_point_falls_in():
    k = small_intrinsics(585.0).matrix
    depth = np.zeros((60, 80))
    depth[10, 20] = 2.0
    centre = backproject(np.array([[20.0, 10.0]]), np.array([2.0]), k)
    for du, dv, seen in [(0.49, 0.0, True), (-0.49, 0.3, True), (0.51, 0.0, False), (0.0, 0.51, False)]:
        point = backproject(np.array([[20.0 + du, 10.0 + dv]]), np.array([2.0]), k)
        assert visible_mask(point, np.eye(4), depth, k)[0] == seen, (du, dv)
    assert visible_mask(centre, np.eye(4), depth, k)[0]


# ---------------------------------------------------------------- prepare: layout and numbers


@pytest.fixture(scope="module")
def seven(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("seven")
    write_7scenes(tmp_path / "raw", sequences={1: 12, 2: 10, 3: 10})
    return tmp_path, prepared(tmp_path)


def test_7scenes_layout_and_metadata_types(seven):
    tmp_path, summary = seven
    out = tmp_path / "out"
    assert sorted(p.name for p in (out / "metadata").iterdir()) == [
        "manifest.json",
        "test-full.pkl",
        "train.pkl",
        "trainval.pkl",
        "val.pkl",
    ]
    np.testing.assert_allclose(
        np.loadtxt(out / "data" / "room" / "camera-intrinsics.txt"), small_intrinsics(585.0).matrix, atol=1e-9
    )
    entries = safe_load_pickle(out / "metadata" / "trainval.pkl")
    assert entries and summary.total("trainval") == len(entries)
    for entry in entries:
        assert set(entry) == {
            "scene_name",
            "image_file",
            "depth_file",
            "cloud_file",
            "overlap",
            "cloud_to_image",
        }
        assert entry["scene_name"] == "room"
        assert isinstance(entry["overlap"], float) and entry["overlap"] >= 0.5
        assert entry["cloud_to_image"].shape == (4, 4) and entry["cloud_to_image"].dtype == np.float64
        for key in ("image_file", "depth_file", "cloud_file"):
            assert not os.path.isabs(entry[key]) and (out / "data" / entry[key]).is_file()
        cloud = np.load(out / "data" / entry["cloud_file"])
        assert cloud.dtype == np.float32 and cloud.ndim == 2 and cloud.shape[1] == 3
    assert not list(out.rglob("*.tmp"))


def test_7scenes_splits_follow_sequences(seven):
    tmp_path, summary = seven
    meta = tmp_path / "out" / "metadata"
    sequence_of = {
        name: {e["image_file"].split("/")[1] for e in safe_load_pickle(meta / name)}
        for name in ("train.pkl", "val.pkl", "trainval.pkl", "test-full.pkl")
    }
    # No ValSplit.txt and two train sequences: the last (seq-02) is validation.
    assert sequence_of == {
        "train.pkl": {"seq-01"},
        "val.pkl": {"seq-02"},
        "trainval.pkl": {"seq-01", "seq-02"},
        "test-full.pkl": {"seq-03"},
    }
    for name in sequence_of:
        for entry in safe_load_pickle(meta / name):
            assert entry["image_file"].split("/")[1] == entry["cloud_file"].split("/")[1]  # same sequence
    assert summary.total("trainval") == summary.total("train") + summary.total("val")
    # seq-01 has 12 frames -> 2 groups of 5 (the last 2 frames dropped) -> 2 images x 2 fragments.
    assert summary.pairs["train"] == {"room": 4}
    assert summary.fragments == 6 and summary.skipped_frames == 0


def test_ground_truth_is_the_relative_pose_of_image_and_first_frame(seven):
    tmp_path, _ = seven
    poses = trajectory(12, phase=1)
    for entry in safe_load_pickle(tmp_path / "out" / "metadata" / "train.pkl"):
        image_group = int(entry["image_file"][-7:-4])
        cloud_group = int(entry["cloud_file"][-7:-4])
        image_pose = poses[image_group * FPF + FPF // 2]  # the middle frame
        fragment_pose = poses[cloud_group * FPF]  # the fragment's frame: its first frame
        np.testing.assert_allclose(
            entry["cloud_to_image"], invert_transform(image_pose) @ fragment_pose, atol=1e-7
        )


def test_stored_overlap_matches_the_prepared_files(seven):
    tmp_path, _ = seven
    data = tmp_path / "out" / "data"
    k = np.loadtxt(data / "room" / "camera-intrinsics.txt")
    for entry in safe_load_pickle(tmp_path / "out" / "metadata" / "test-full.pkl"):
        raw = cv2.imread(str(data / entry["depth_file"]), cv2.IMREAD_UNCHANGED)
        depth = np.where(raw == 65535, 0, raw / 1000.0)
        cloud = np.load(data / entry["cloud_file"])
        recomputed = fragment_overlap(cloud, entry["cloud_to_image"], depth, k)
        assert recomputed == pytest.approx(entry["overlap"], abs=1e-9)


def test_colour_and_depth_are_hard_linked(seven):
    tmp_path, _ = seven
    entry = safe_load_pickle(tmp_path / "out" / "metadata" / "val.pkl")[0]
    group = int(entry["image_file"][-7:-4])
    raw = tmp_path / "raw" / "room" / "seq-02" / f"frame-{group * FPF + FPF // 2:06d}"
    assert os.path.samefile(tmp_path / "out" / "data" / entry["image_file"], f"{raw}.color.png")
    assert os.path.samefile(tmp_path / "out" / "data" / entry["depth_file"], f"{raw}.depth.png")


def test_min_overlap_threshold_and_pair_radius(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 20, 2: 5, 3: 5})
    everything = prepared(tmp_path, min_overlap=0.0)
    assert everything.pairs["train"]["room"] == 16  # 4 images x 4 fragments
    strict = prepared(tmp_path, min_overlap=0.95)
    overlaps = [e["overlap"] for e in safe_load_pickle(tmp_path / "out" / "metadata" / "train.pkl")]
    assert all(o >= 0.95 for o in overlaps) and len(overlaps) == strict.pairs["train"]["room"] < 16
    neighbours = prepared(tmp_path, min_overlap=0.0, pair_radius=1)
    assert neighbours.pairs["train"]["room"] == 4 + 2 * 3  # own group plus adjacent groups


# ---------------------------------------------------------------- prepare: RGB-D Scenes V2 and depth scale


def test_rgbdv2_official_split_and_auto_depth_scale(tmp_path):
    write_rgbdv2(tmp_path / "raw", scenes=(2, 9, 12), frames=10, depth_scale=10000.0)
    summary = prepared(tmp_path, dataset="rgbdv2")
    assert summary.depth_scale == 10000.0
    assert set(summary.pairs) == {"train", "val", "test"}
    assert summary.pairs["train"] == {"scene_02": 4} and set(summary.pairs["val"]) == {"scene_09"}
    assert set(summary.pairs["test"]) == {"scene_12"}
    meta = tmp_path / "out" / "metadata"
    assert sorted(p.name for p in meta.iterdir()) == ["manifest.json", "test.pkl", "train.pkl", "val.pkl"]
    entry = safe_load_pickle(meta / "test.pkl")[0]
    assert entry["image_file"] == "scene_12/color_000.png"
    # The prepared depth is re-encoded in millimetres (what the reference reads).
    prepared_mm = cv2.imread(str(tmp_path / "out" / "data" / entry["depth_file"]), cv2.IMREAD_UNCHANGED)
    raw = cv2.imread(str(tmp_path / "raw" / "imgs" / "scene_12" / "00002-depth.png"), cv2.IMREAD_UNCHANGED)
    assert prepared_mm.dtype == np.uint16
    np.testing.assert_allclose(prepared_mm, raw / 10.0, atol=0.51)


def test_given_depth_scale_that_fits_worse_is_warned_about(tmp_path):
    write_rgbdv2(tmp_path / "raw", scenes=(1,), frames=5, depth_scale=1000.0)
    summary = prepared(tmp_path, dataset="rgbdv2", depth_scale=10000.0, min_points=1)
    assert summary.depth_scale == 10000.0
    assert any("--depth-scale 10000 fits the scene cloud worse than 1000" in w for w in summary.warnings)
    assert not any("depth-scale" in w for w in prepared(tmp_path, dataset="rgbdv2").warnings)


# ---------------------------------------------------------------- bad input: skipped with a warning


def test_bad_frames_are_skipped_and_counted(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 10, 2: 5, 3: 5})
    seq = tmp_path / "raw" / "room" / "seq-01"
    (seq / "frame-000001.depth.png").unlink()
    np.savetxt(seq / "frame-000003.pose.txt", np.ones((4, 4)))
    cv2.imwrite(str(seq / "frame-000006.depth.png"), np.zeros((60, 80), np.uint16))
    cv2.imwrite(str(seq / "frame-000007.color.png"), np.zeros((30, 40, 3), np.uint8))
    summary = prepared(tmp_path)
    assert summary.skipped_frames == 4 and summary.fragments == 4
    for name in ("frame-000001.depth.png", "frame-000003.pose.txt", "frame-000006.depth.png", "frame-000007"):
        assert sum(name in w for w in summary.warnings) == 1, name
    assert all("\n" not in w for w in summary.warnings)


def test_image_frame_falls_back_to_the_nearest_usable_frame(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 5, 2: 5, 3: 5})
    (tmp_path / "raw" / "room" / "seq-01" / "frame-000002.pose.txt").unlink()  # the middle frame
    prepared(tmp_path, min_overlap=0.0)
    entry = safe_load_pickle(tmp_path / "out" / "metadata" / "train.pkl")[0]
    linked = tmp_path / "out" / "data" / entry["image_file"]
    candidates = [tmp_path / "raw" / "room" / "seq-01" / f"frame-{i:06d}.color.png" for i in (1, 3)]
    assert any(os.path.samefile(linked, c) for c in candidates)


def test_small_fragments_are_skipped(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 5, 2: 5, 3: 5})
    summary = prepared(tmp_path, min_points=10**6)
    assert summary.fragments == 0 and summary.skipped_fragments == 3
    assert summary.total("trainval") == 0 and "min-points" in summary.warnings[0]
    assert safe_load_pickle(tmp_path / "out" / "metadata" / "train.pkl") == []


# ---------------------------------------------------------------- prepare: reruns are all or nothing


def _snapshot(out) -> dict[str, bytes]:
    """Every file of a prepared root with its bytes (data/ and metadata/ only)."""
    return {
        str(path.relative_to(out)): path.read_bytes()
        for folder in ("data", "metadata")
        for path in sorted((out / folder).rglob("*"))
        if path.is_file()
    }


def _all_items_load(out) -> int:
    from b23d.data import PairDataset

    count = 0
    for split in ("train", "val", "test"):
        for sample in PairDataset(out, split):
            assert sample.points.shape[0] > 0
            count += 1
    return count


@pytest.fixture
def prepared_once(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 10, 2: 10, 3: 10})
    prepared(tmp_path)
    return tmp_path, _snapshot(tmp_path / "out")


def test_a_rerun_replaces_the_data_set_and_leaves_no_debris(prepared_once):
    tmp_path, _ = prepared_once
    prepared(tmp_path)  # the same settings: every colour / depth file is a link to the same inode
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["data", "metadata"]
    assert not list(out.rglob("*.tmp"))
    prepared(tmp_path, frames_per_fragment=4)
    assert sorted(p.name for p in out.iterdir()) == ["data", "metadata"]
    assert not list(out.rglob("*.tmp"))
    # Nothing of the old generation is left: 10 frames make groups 0-1 at 5 / fragment, 0-1 at 4.
    entries = safe_load_pickle(out / "metadata" / "train.pkl")
    assert {e["cloud_file"] for e in entries} <= {
        str(p.relative_to(out / "data")) for p in out.rglob("*.npy")
    }
    manifest = json.loads((out / "metadata" / "manifest.json").read_text())
    assert manifest["settings"]["frames_per_fragment"] == 4
    assert _all_items_load(out) > 0


def test_a_rerun_with_other_settings_that_fails_midway_leaves_the_old_data_set(prepared_once, monkeypatch):
    tmp_path, before = prepared_once
    real = prepare_module._prepare_sequence
    calls = {"n": 0}

    def fails_on_the_second_sequence(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk gone")
        return real(*args, **kwargs)

    monkeypatch.setattr(prepare_module, "_prepare_sequence", fails_on_the_second_sequence)
    with pytest.raises(OSError, match="disk gone"):
        prepared(tmp_path, frames_per_fragment=4, voxel_size=0.05)
    out = tmp_path / "out"
    assert _snapshot(out) == before
    assert sorted(p.name for p in out.iterdir()) == ["data", "metadata"]  # staging removed
    assert _all_items_load(out) > 0


def _run_killed(tmp_path, kill_when: str, **settings) -> subprocess.CompletedProcess:
    """Run prepare in a child that SIGKILLs itself at ``kill_when`` ("sequence": in the second sequence,
    "commit": after the first rename of the commit)."""
    script = f"""
import os, signal
from pathlib import Path
import b23d.data.prepare as prepare
import b23d.data.prepare as prepare_module
from b23d.data.prepare import PrepareConfig, prepare_dataset

calls = {{"n": 0}}
if {kill_when!r} == "sequence":
    real = prepare._prepare_sequence
    def hook(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*args, **kwargs)
    prepare._prepare_sequence = hook
else:
    real_replace = os.replace
    def replace(a, b):
        real_replace(a, b)
        if Path(b).parent.name == "old":
            os.kill(os.getpid(), signal.SIGKILL)
    prepare.os.replace = replace
prepare_dataset(PrepareConfig("7scenes", Path({str(tmp_path / "raw")!r}), Path({str(tmp_path / "out")!r}),
                              progress=False, **{settings!r}))
"""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
    )


def test_a_rerun_killed_midway_leaves_the_old_data_set_and_the_next_run_cleans_up(prepared_once):
    tmp_path, before = prepared_once
    out = tmp_path / "out"
    killed = _run_killed(tmp_path, "sequence", frames_per_fragment=4, min_points=50)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert _snapshot(out) == before
    assert _all_items_load(out) > 0  # the killed run's staging folder is not read
    assert [p.name for p in out.iterdir() if p.name.startswith(".prepare-")]
    prepared(tmp_path, frames_per_fragment=4)
    assert sorted(p.name for p in out.iterdir()) == ["data", "metadata"]
    assert _all_items_load(out) > 0


def test_a_rerun_terminated_midway_cleans_its_staging_folder_up_as_ctrl_c_does(prepared_once):
    # SIGTERM (what `kill` and job schedulers send) through the CLI, in the second sequence.
    tmp_path, before = prepared_once
    out = tmp_path / "out"
    script = f"""
import os, signal, sys
import b23d.data.prepare as prepare
from b23d.cli import main
calls = {{"n": 0}}
real = prepare._prepare_sequence
def hook(*args, **kwargs):
    calls["n"] += 1
    if calls["n"] == 2:
        os.kill(os.getpid(), signal.SIGTERM)
    return real(*args, **kwargs)
prepare._prepare_sequence = hook
sys.exit(main(["prepare", "--dataset", "7scenes", "--raw", {str(tmp_path / "raw")!r}, "--out", {str(out)!r},
               "--frames-per-fragment", "4", "--min-points", "50", "--no-progress"]))
"""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 130 and "interrupted" in done.stderr, done.stderr[-2000:]
    assert _snapshot(out) == before
    assert sorted(p.name for p in out.iterdir()) == ["data", "metadata"]  # no .prepare-<id>/ left


def test_a_run_killed_while_committing_is_refused_then_completed_by_the_next_run(prepared_once, capfd):
    from b23d.data import PairDataset
    from b23d.data.manifest import MetadataError

    tmp_path, before = prepared_once
    out = tmp_path / "out"
    killed = _run_killed(tmp_path, "commit", frames_per_fragment=4, min_points=50)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    with pytest.raises(MetadataError, match="stopped while putting its result in place"):
        PairDataset(out, "train")
    prepared(tmp_path, frames_per_fragment=4)
    assert "completed the interrupted run" in capfd.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["data", "metadata"]
    assert (
        json.loads((out / "metadata" / "manifest.json").read_text())["settings"]["frames_per_fragment"] == 4
    )
    assert _all_items_load(out) > 0


def test_metadata_of_another_run_or_edited_is_refused(prepared_once):
    from b23d.data import PairDataset
    from b23d.data.manifest import MetadataError

    tmp_path, _ = prepared_once
    out = tmp_path / "out"
    other = tmp_path / "other"
    prepare_dataset(
        PrepareConfig(
            "7scenes", tmp_path / "raw", other, frames_per_fragment=4, min_points=50, progress=False
        )
    )
    shutil.rmtree(out / "metadata")
    shutil.copytree(other / "metadata", out / "metadata")  # metadata of one run over data of another
    with pytest.raises(MetadataError, match="come from different b23d prepare runs"):
        PairDataset(out, "train")
    entries = safe_load_pickle(other / "metadata" / "train.pkl")
    safe_dump_pickle(entries[:1], other / "metadata" / "train.pkl")
    with pytest.raises(MetadataError, match=r"train\.pkl: changed since b23d prepare wrote it"):
        PairDataset(other, "train")
    (other / "metadata" / "manifest.json").unlink()  # the documented way to use an edited list
    assert len(PairDataset(other, "train")) == 1


def test_a_folder_that_is_not_a_prepared_data_set_is_not_replaced(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 5, 2: 5, 3: 5})
    mine = tmp_path / "out" / "data" / "thesis.tex"
    mine.parent.mkdir(parents=True)
    mine.write_text("years of work")
    with pytest.raises(ValueError, match=r"data not written by b23d prepare"):
        prepared(tmp_path)
    assert mine.read_text() == "years of work"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["data"]


def test_folders_that_merely_look_prepared_are_not_replaced(tmp_path):
    # A metadata/ folder no prepare wrote, beside data/ that even has a scene's intrinsics: both kept.
    write_7scenes(tmp_path / "raw", sequences={1: 5, 2: 5, 3: 5})
    out = tmp_path / "out"
    files = {
        out / "metadata" / "notes.txt": "my pair lists",
        out / "data" / "chess" / "camera-intrinsics.txt": "585 0 320\n0 585 240\n0 0 1\n",
        out / "data" / "chess" / "scan.npy": "my scan",
    }
    for path, text in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    with pytest.raises(ValueError, match=r"metadata not written by b23d prepare"):
        prepared(tmp_path)
    assert all(path.read_text() == text for path, text in files.items())
    assert sorted(p.name for p in out.iterdir()) == ["data", "metadata"]
    # A forged generation file that does not match its manifest counts as not ours either.
    (out / "metadata" / "manifest.json").write_text('{"generation": "a"}')
    (out / "data" / "generation.json").write_text('{"generation": "b"}')
    with pytest.raises(ValueError, match=r"not written by b23d prepare"):
        prepared(tmp_path)
    assert all(path.read_text() == text for path, text in files.items())


def test_two_runs_into_one_root_at_once_are_refused(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 5, 2: 5, 3: 5})
    out = tmp_path / "out"
    out.mkdir()
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # what a running prepare holds
        with pytest.raises(OSError, match="another b23d prepare is writing to"):
            prepared(tmp_path)
    finally:
        os.close(fd)
    assert prepared(tmp_path).fragments == 3


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"dataset": "kitti"}, "--dataset: unknown dataset 'kitti'"),
        ({"min_overlap": 1.5}, "--min-overlap: must be in"),
        ({"voxel_size": 0.0}, "--voxel-size: must be positive"),
        ({"frames_per_fragment": 0}, "--frames-per-fragment: must be >= 1"),
        ({"depth_scale": -1.0}, "--depth-scale: must be a positive"),
        ({"overlap_relative_tolerance": 1.0}, "--overlap-relative-tolerance: must be in"),
    ],
)
def test_bad_config_names_the_argument(tmp_path, overrides, message):
    (tmp_path / "raw").mkdir()
    config = PrepareConfig(
        **{"dataset": "7scenes", "raw": tmp_path / "raw", "out": tmp_path / "out", **overrides}
    )
    with pytest.raises(ValueError, match=message):
        config.resolved()


# ---------------------------------------------------------------- CLI


def test_cli_prints_the_summary_table(tmp_path, capsys):
    write_7scenes(tmp_path / "raw", sequences={1: 5, 2: 5, 3: 5})
    argv = ["prepare", "--dataset", "7scenes", "--raw", str(tmp_path / "raw"), "--out", str(tmp_path / "out")]
    assert cli.main([*argv, "--frames-per-fragment", "5", "--min-points", "50", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "trainval" in out and "room" in out and "s/fragment" in out


def test_cli_bad_raw_folder_is_one_line(tmp_path, capsys):
    argv = [
        "prepare",
        "--dataset",
        "rgbdv2",
        "--raw",
        str(tmp_path / "missing"),
        "--out",
        str(tmp_path / "o"),
    ]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(tmp_path / "missing") in err


def test_7scenes_reader_lists_frames_with_any_file(tmp_path):
    write_7scenes(tmp_path / "raw", sequences={1: 3, 2: 1, 3: 1})
    (tmp_path / "raw" / "room" / "seq-01" / "frame-000001.depth.png").unlink()
    sequence = sevenscenes.read_sequence(tmp_path / "raw", "room", "seq-01")
    assert [ref.index for ref in sequence.frames] == [0, 1, 2]
