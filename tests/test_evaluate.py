"""b23d eval: the paper's table and JSON from a checkpoint, per-pair caches, inference overrides."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch

from b23d.cli import main as b23d_main
from b23d.evaluate import evaluate

pytest_plugins = ["tests.support.viz"]


def test_eval_cli_writes_the_table_json_and_caches(viz_checkpoints, tiny_prepared, tmp_path, capsys):
    out, cache = tmp_path / "eval.json", tmp_path / "cache"
    args = ["--checkpoint", str(viz_checkpoints[1]), "--data", str(tiny_prepared), "--split", "test"]
    code = b23d_main(
        ["eval", *args, "--json", str(out), "--cache", str(cache), "--limit", "3", "--no-progress"]
    )
    assert code == 0
    assert torch.is_grad_enabled()  # the command leaves the process's autograd mode alone
    printed = capsys.readouterr().out
    assert "Registration Recall" in printed and "Patch Inlier Ratio" in printed
    result = json.loads(out.read_text())
    assert result["split"] == "test" and result["checkpoint"] == str(viz_checkpoints[1])
    assert sum(scene["pairs"] for scene in result["scenes"].values()) == 3 == result["mean"]["pairs"]
    for metrics in [*result["scenes"].values(), result["mean"]]:
        for key in ("IR", "FMR", "RR", "PIR"):
            assert metrics[key] is None or 0.0 <= metrics[key] <= 1.0
    files = sorted(cache.glob("*/test/*.npz"))
    assert [f.name for f in files] == ["00000.npz", "00001.npz", "00002.npz"]
    with np.load(files[0]) as arrays:
        assert arrays["fine_pixels"].shape[1] == 2 and arrays["pose"].shape == (4, 4)
        assert len(arrays["inliers"]) in (0, len(arrays["fine_pixels"]))


def test_overrides_change_inference_only(viz_checkpoints, tiny_prepared):
    strict = evaluate(viz_checkpoints[0], tiny_prepared, "test", limit=2, progress=False,
                      overrides={"matching__fine_min_similarity": 1.01})  # fmt: skip
    assert all(m.num_correspondences == 0 for _, m in strict.pairs)  # no cosine reaches 1.01
    loose = evaluate(viz_checkpoints[0], tiny_prepared, "test", limit=2, progress=False,
                     overrides={"matching__fine_min_similarity": -1.0})  # fmt: skip
    assert all(m.num_correspondences > 0 for _, m in loose.pairs)


def test_bad_arguments_are_one_line_errors(viz_checkpoints, tiny_prepared, tmp_path, capsys):
    assert b23d_main(["eval", "--checkpoint", str(tmp_path / "nope.pt"), "--data", str(tiny_prepared)]) == 1
    assert "nope.pt" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown config field 'matching.nope'"):
        evaluate(viz_checkpoints[0], tiny_prepared, limit=1, progress=False, overrides={"matching__nope": 1})


def test_precision_and_pose_failures_are_recorded(viz_checkpoints, tiny_prepared, tmp_path, capsys):
    out, cache = tmp_path / "eval.json", tmp_path / "cache"
    args = ["--checkpoint", str(viz_checkpoints[1]), "--data", str(tiny_prepared), "--limit", "2"]
    code = b23d_main(
        ["eval", *args, "--precision", "bf16", "--json", str(out), "--cache", str(cache), "--no-progress"]
    )
    assert code == 0
    result = json.loads(out.read_text())
    assert result["precision"] in ("bf16", "fp32")  # fp32 where this CPU has no native bf16
    assert "s per pair" in capsys.readouterr().out
    for pair in result["pairs"]:
        assert pair["seconds"] > 0
        # A failed pose says why; a successful one says nothing.
        assert (pair["pose_failure"] == "") == pair["pose_success"] or pair["num_correspondences"] < 4
    with np.load(sorted(cache.glob("*/test/*.npz"))[0]) as arrays:
        assert arrays["fine_pixels"].dtype == np.float32 and arrays["pose_failure"].dtype.kind == "U"
    # Pose estimation off: every pair fails with that reason.
    off = evaluate(
        viz_checkpoints[1], tiny_prepared, limit=1, progress=False, overrides={"estimate_pose": False}
    )
    assert off.pose_failures == ["pose estimation off (estimate_pose=False)"]


def test_poselib_solver_from_the_command_line(viz_checkpoints, tiny_prepared, tmp_path):
    out = tmp_path / "eval.json"
    args = ["--checkpoint", str(viz_checkpoints[1]), "--data", str(tiny_prepared), "--limit", "2"]
    assert (
        b23d_main(["eval", *args, "--override", "pose__solver=poselib", "--json", str(out), "--no-progress"])
        == 0
    )
    assert len(json.loads(out.read_text())["pairs"]) == 2


def test_a_bad_cache_is_named_before_the_model_loads(viz_checkpoints, tiny_prepared, tmp_path, capsys):
    file = tmp_path / "cache.txt"
    file.write_text("a file, not a folder")
    args = ["eval", "--checkpoint", str(viz_checkpoints[0]), "--data", str(tiny_prepared), "--no-progress"]
    assert b23d_main([*args, "--cache", str(file)]) == 1
    error = capsys.readouterr().err.strip()
    assert f"--cache {file}: not a folder" in error and "\n" not in error
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):  # root writes anywhere: a folder under a file cannot be made
            locked = file / "sub"
        assert b23d_main([*args, "--cache", str(locked)]) == 1
        error = capsys.readouterr().err.strip()
        assert f"--cache {locked}: cannot write there" in error and "\n" not in error
    finally:
        (tmp_path / "locked").chmod(0o700)


def test_two_data_roots_sharing_a_cache_keep_their_own_files(viz_checkpoints, tiny_prepared, tmp_path):
    other = tmp_path / "copy"
    shutil.copytree(tiny_prepared, other)
    cache = tmp_path / "cache"
    for root in (tiny_prepared, other):
        evaluate(viz_checkpoints[0], root, "test", limit=1, progress=False, cache=cache)
    folders = sorted(path.parent.parent.name for path in cache.glob("*/test/00000.npz"))
    assert len(folders) == 2 and folders[0] != folders[1]
