"""End to end: ``b23d synth`` raw data in both layouts -> ``b23d prepare`` -> PairDataset.

Small noise-free scenes (160x120): the ground truth read back through the dataset must put every
fragment onto its image's own depth, splits and overlap thresholds must hold, the poses must be the
generator's, and a poisoned metadata pickle must be refused.
"""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from b23d import cli
from b23d.data import PairDataset
from b23d.data.prepare import PrepareConfig, prepare_dataset
from b23d.data.safe_pickle import UnsafePickleError, safe_load_pickle
from b23d.data.synth import SynthConfig, generate
from b23d.geometry import apply_transform, invert_transform, project

FRAMES = 30
FPF = 10  # frames per fragment: 3 groups per sequence
SIZE = {"width": 160, "height": 120}


def median_depth_disagreement(sample) -> float:
    """Median |z of the GT-projected fragment point - image depth at its pixel| (metres)."""
    camera = apply_transform(sample.cloud_to_image.double(), sample.points.double()).numpy()
    uv, z = project(camera, sample.intrinsics.double().numpy())
    cols, rows = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    height, width = sample.depth.shape
    inside = (z > 0) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    depth = sample.depth.numpy()[rows[inside], cols[inside]]
    valid = depth > 0
    assert valid.sum() > 0.3 * len(camera), "too few fragment points land on valid depth"
    return float(np.median(np.abs(depth[valid] - z[inside][valid])))


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture(scope="module")
def seven(tmp_path_factory):
    """synth-00: seq-01 train, seq-02 test ("mixed"); synth-01: one validation sequence (ValSplit.txt)."""
    tmp = tmp_path_factory.mktemp("seven")
    common = {
        "layout": "7scenes",
        "out": tmp / "raw",
        "frames": FRAMES,
        "depth_noise": "none",
        "progress": False,
    }
    mixed = generate(SynthConfig(scenes=1, sequences=2, seed=1, **common, **SIZE))
    val = generate(SynthConfig(scenes=1, sequences=1, first_scene=1, role="val", seed=1, **common, **SIZE))
    argv = ["prepare", "--dataset", "7scenes", "--raw", str(tmp / "raw"), "--out", str(tmp / "out")]
    assert cli.main([*argv, "--frames-per-fragment", str(FPF), "--min-points", "100", "--no-progress"]) == 0
    poses = {
        (s.name, seq): p
        for summary in (mixed, val)
        for s in summary.scenes
        for seq, p in zip(s.sequences, s.poses, strict=True)
    }
    return tmp / "out", poses


@pytest.fixture(scope="module")
def rgbdv2(tmp_path_factory):
    """scene_08 train, scene_09 val, scene_11 test; depth stored in 1/10 mm to exercise the scale check."""
    tmp = tmp_path_factory.mktemp("rgbdv2")
    config = SynthConfig(
        layout="rgbdv2",
        out=tmp / "raw",
        scenes=2,
        first_scene=8,
        frames=FRAMES,
        depth_noise="none",
        depth_scale=10000.0,
        progress=False,
        **SIZE,
    )
    summaries = [
        generate(config),
        generate(SynthConfig(**{**config.__dict__, "scenes": 1, "first_scene": 11})),
    ]
    prepared = prepare_dataset(
        PrepareConfig(
            "rgbdv2", tmp / "raw", tmp / "out", frames_per_fragment=FPF, min_points=100, progress=False
        )
    )
    poses = {(s.name, s.name): s.poses[0] for summary in summaries for s in summary.scenes}
    return tmp / "out", poses, prepared


def test_7scenes_splits_and_thresholds(seven):
    out, _ = seven
    meta = out / "metadata"
    sequences = {
        name: {tuple(e["image_file"].split("/")[:2]) for e in safe_load_pickle(meta / f"{name}.pkl")}
        for name in ("train", "val", "trainval", "test-full")
    }
    assert sequences["train"] == {("synth-00", "seq-01")}
    assert sequences["val"] == {("synth-01", "seq-01")}
    assert sequences["test-full"] == {("synth-00", "seq-02")}
    assert sequences["trainval"] == sequences["train"] | sequences["val"]
    for name in sequences:
        assert all(e["overlap"] >= 0.5 for e in safe_load_pickle(meta / f"{name}.pkl"))


def test_rgbdv2_splits_thresholds_and_depth_scale(rgbdv2):
    out, _, summary = rgbdv2
    assert summary.depth_scale == 10000.0  # found by comparing with pc/XX.ply
    assert set(summary.pairs["train"]) == {"scene_08"}
    assert set(summary.pairs["val"]) == {"scene_09"}
    assert set(summary.pairs["test"]) == {"scene_11"}
    for split in ("train", "val", "test"):
        entries = safe_load_pickle(out / "metadata" / f"{split}.pkl")
        assert len(entries) == summary.total(split) > 0
        assert all(e["overlap"] >= 0.3 for e in entries)


@pytest.mark.parametrize("layout", ["seven", "rgbdv2"])
def test_ground_truth_agrees_with_the_images_depth(layout, request):
    out, poses = request.getfixturevalue(layout)[:2]
    splits = ("train", "val", "test") + (("trainval",) if layout == "seven" else ())
    checked = 0
    for split in splits:
        for sample in PairDataset(out, split, max_points=4000):
            assert median_depth_disagreement(sample) < 0.01, (split, sample.image_file, sample.cloud_file)
            # The transform is the generator's relative pose: image (middle) frame <- fragment's first frame.
            parts = sample.image_file.split("/")
            key = (parts[0], parts[1] if layout == "seven" else parts[0])
            image_group, cloud_group = int(sample.image_file[-7:-4]), int(sample.cloud_file[-7:-4])
            truth = poses[key]
            expected = invert_transform(truth[image_group * FPF + FPF // 2]) @ truth[cloud_group * FPF]
            np.testing.assert_allclose(sample.cloud_to_image.double().numpy(), expected, atol=1e-5)
            checked += 1
    assert checked > 10


def test_poisoned_metadata_is_refused(seven, tmp_path):
    out, _ = seven
    marker = tmp_path / "marker"
    entries = safe_load_pickle(out / "metadata" / "val.pkl")
    poisoned = out / "metadata" / "poisoned.pkl"
    poisoned.write_bytes(pickle.dumps([*entries, _Exploit(marker)]))
    try:
        with pytest.raises(UnsafePickleError, match=r"poisoned\.pkl: refusing to load global"):
            PairDataset(out, "poisoned")
    finally:
        poisoned.unlink()
    assert not marker.exists()
