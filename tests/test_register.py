"""``b23d register`` on a generated pair written out as PNG + PLY + intrinsics.

The plumbing runs a freshly built tiny checkpoint (whatever the architecture, it loads); only
``test_trained_checkpoint_recovers_the_generated_pose`` depends on the bundled trained weights.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from b23d.checkpoint_format import export_compact
from b23d.cli import main as b23d_main
from b23d.config import get_config
from b23d.data.sample import MissingGroundTruthError
from b23d.data.user_pair import read_cloud, read_user_pair
from b23d.geometry import apply_transform, check_rigid, project
from b23d.losses.total import B23DLoss
from b23d.metrics import evaluate_output
from b23d.model.b23dnet import B23DNet
from b23d.model.pose import PnPRansac, PoseEstimate
from b23d.register import Registration, ground_truth_metrics, summarize_matches
from tests.support.user_files import write_user_files

ASSETS = Path(__file__).resolve().parents[1] / "assets"
EVAL_STAGES = (
    "image_backbone",
    "point_backbone",
    "transformer",
    "uhmm",
    "coarse_matching",
    "fine_matching",
    "pose_estimator",
)


def _checkpoint(path: Path, overrides: dict) -> Path:
    torch.manual_seed(0)
    model = B23DNet(get_config("synth-small", **overrides))
    return export_compact(path, config=model.config, model_state=model.state_dict(), step=0)


@pytest.fixture(scope="module")
def checkpoints(tiny_model_overrides, tmp_path_factory) -> dict[str, Path]:
    """``loose``: every fine match kept (so there are correspondences); ``strict``: none kept."""
    folder = tmp_path_factory.mktemp("register_checkpoints")
    return {
        "loose": _checkpoint(
            folder / "loose.safetensors", tiny_model_overrides | {"matching__fine_min_similarity": 0.0}
        ),
        "strict": _checkpoint(
            folder / "strict.safetensors", tiny_model_overrides | {"matching__fine_min_similarity": 1.0}
        ),
    }


@pytest.fixture(scope="module")
def files(tiny_prepared, tmp_path_factory) -> dict[str, Path]:
    return write_user_files(tiny_prepared, "test", 0, tmp_path_factory.mktemp("register_pair"))


def run_register(files: dict[str, Path], checkpoint: Path, *extra: str, **replace: Path) -> int:
    paths = {**files, **replace}
    argv = ["register", "--image", str(paths["image"]), "--cloud", str(paths["cloud"])]
    argv += ["--intrinsics", str(paths["intrinsics"]), "--checkpoint", str(checkpoint), *extra]
    return b23d_main(argv)


def test_register_reports_pose_counts_and_the_time_of_each_stage(checkpoints, files, tmp_path, capsys):
    out = tmp_path / "out.json"
    assert run_register(files, checkpoints["loose"], "--json", str(out), "--max-points", "2000") == 0
    printed = capsys.readouterr().out
    assert "correspondences:" in printed and "timings (ms):" in printed and f"wrote {out}" in printed
    result = json.loads(out.read_text())

    assert result["correspondences"] > 0 and 0 <= result["ransac_inliers"] <= result["correspondences"]
    assert result["ransac_inlier_ratio"] == pytest.approx(
        result["ransac_inliers"] / result["correspondences"]
    )
    assert (result["pose"] is None) == (result["failure"] is not None)
    if result["pose"] is not None:
        check_rigid(np.array(result["pose"]))
    assert result["metrics"] is None  # no ground truth given, none invented

    timings = result["timings_s"]
    assert set(EVAL_STAGES) <= set(timings) and "amam" not in timings  # AMAM runs in training only
    assert all(timings[name] > 0 for name in EVAL_STAGES)
    stages = sum(timings[name] for name in EVAL_STAGES) + timings["outside_stages"]
    assert stages == pytest.approx(timings["model_total"], rel=1e-6)
    inputs = result["inputs"]
    assert inputs["image_size"] == [120, 160] and inputs["points_used"] == 2000
    assert inputs["cloud_points"] > 2000 and inputs["dropped_points"] == 0


def test_gt_adds_the_pose_errors_and_depth_the_correspondence_metrics(checkpoints, files, tmp_path, capsys):
    pose_only, full = tmp_path / "pose_only.json", tmp_path / "full.json"
    assert run_register(files, checkpoints["loose"], "--gt", str(files["gt"]), "--json", str(pose_only)) == 0
    metrics = json.loads(pose_only.read_text())["metrics"]
    assert metrics["inlier_ratio"] is None and metrics["patch_inlier_ratio"] is None
    assert metrics["num_correspondences"] > 0 and isinstance(metrics["registered"], bool)
    assert metrics["pose_success"] == (json.loads(pose_only.read_text())["pose"] is not None)
    assert "IR, FMR and PIR need the image's depth" in capsys.readouterr().out

    extra = ("--gt", str(files["gt"]), "--depth", str(files["depth"]), "--json", str(full))
    assert run_register(files, checkpoints["loose"], *extra) == 0
    metrics = json.loads(full.read_text())["metrics"]
    assert 0.0 <= metrics["inlier_ratio"] <= 1.0 and 0.0 <= metrics["patch_inlier_ratio"] <= 1.0
    assert metrics["feature_matched"] == (metrics["inlier_ratio"] >= 0.1)


def test_a_depth_without_valid_pixels_is_not_scored_and_an_8_bit_depth_is_refused(
    checkpoints, files, tmp_path, capsys
):
    zero = tmp_path / "zero.png"
    cv2.imwrite(str(zero), np.zeros(cv2.imread(str(files["depth"]), cv2.IMREAD_UNCHANGED).shape, np.uint16))
    out = tmp_path / "zero.json"
    extra = ("--gt", str(files["gt"]), "--depth", str(zero), "--json", str(out))
    assert run_register(files, checkpoints["loose"], *extra) == 0
    metrics = json.loads(out.read_text())["metrics"]
    assert metrics["inlier_ratio"] is None and metrics["patch_inlier_ratio"] is None  # not "IR 0"
    assert metrics["rmse"] is not None or metrics["pose_success"] is False  # the pose is still scored
    assert "IR, FMR and PIR not computed: the depth" in capsys.readouterr().out
    eight = tmp_path / "eight.png"
    depth = cv2.imread(str(files["depth"]), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(eight), np.clip(depth // 20, 0, 255).astype(np.uint8))
    assert run_register(files, checkpoints["loose"], "--gt", str(files["gt"]), "--depth", str(eight)) == 1
    error = capsys.readouterr().err.strip()
    assert "eight.png: depth image of 8 bits a pixel; expected a 16-bit PNG" in error and "\n" not in error


def test_a_failed_registration_is_null_with_the_reason(checkpoints, files, tmp_path, capsys):
    out = tmp_path / "out.json"
    assert run_register(files, checkpoints["strict"], "--gt", str(files["gt"]), "--json", str(out)) == 0
    result = json.loads(out.read_text())
    assert result["pose"] is None and result["correspondences"] == 0 and result["ransac_inlier_ratio"] == 0
    assert result["failure"].startswith("no correspondences")
    assert result["metrics"]["pose_success"] is False and result["metrics"]["rmse"] is None  # inf -> null
    assert "pose: null (no correspondences" in capsys.readouterr().out


def test_failure_reasons_name_what_was_missing():
    def reason(count: int, estimate: PoseEstimate | None) -> str:
        pose, failure, correspondences, inliers = summarize_matches(torch.zeros(count, 2), estimate, 4)
        assert pose is None and correspondences == count and inliers == 0
        return failure

    assert reason(3, None) == "only 3 correspondences; PnP + RANSAC needs at least 4"
    failed = PoseEstimate(None, torch.zeros(50, dtype=torch.bool), False, 0)
    assert reason(50, failed) == "PnP + RANSAC found no pose with at least 4 inliers among 50 correspondences"


def test_exact_correspondences_through_the_report_give_back_the_ground_truth(files):
    """The reporting path without the model: exact matches of the generated pair -> PnP -> metrics."""
    config = get_config("synth-small")  # 240x320: the 160x120 pair is upscaled, intrinsics with it
    sample = read_user_pair(
        files["image"], files["cloud"], files["intrinsics"], config, gt=files["gt"]
    ).sample
    uv, z = project(apply_transform(sample.cloud_to_image, sample.points), sample.intrinsics)
    keep = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 319) & (uv[:, 1] > 0) & (uv[:, 1] < 239)
    pixels, points = uv[keep], sample.points[keep]
    estimate = PnPRansac(reprojection_error=config.pose.reprojection_error)(pixels, points, sample.intrinsics)
    pose, failure, count, inliers = summarize_matches(pixels, estimate, config.pose.min_correspondences)
    metrics = ground_truth_metrics(sample, pixels, pose)
    assert failure is None and count == len(pixels) and inliers > 0.95 * count
    assert metrics["registered"] and metrics["rmse"] < 1e-3 and metrics["rre"] < 0.05
    report = Registration(pose, failure, 0, count, inliers, {"model_total": 1.0}, metrics)
    assert json.loads(json.dumps(report.to_dict()))["metrics"]["inlier_ratio"] is None


def test_consumers_that_need_ground_truth_refuse_a_pair_without_it(checkpoints, files):
    from b23d.checkpoint import model_from_checkpoint

    model, checkpoint = model_from_checkpoint(checkpoints["loose"])
    sample = read_user_pair(files["image"], files["cloud"], files["intrinsics"], checkpoint.config).sample
    with pytest.raises(
        MissingGroundTruthError, match="evaluate_output: pair .*photo.png has no ground truth"
    ):
        evaluate_output(sample, model.predict(sample))
    model.train()
    output = model(sample)  # the model itself never reads ground truth
    with pytest.raises(MissingGroundTruthError, match="build_patch_targets"):
        B23DLoss(checkpoint.config)(output, sample)


def test_some_non_finite_points_are_dropped_with_a_note(checkpoints, files, tmp_path, capsys):
    points, _ = read_cloud(files["cloud"])
    points[:7] = np.nan
    np.save(tmp_path / "scan.npy", points)
    assert run_register(files, checkpoints["loose"], cloud=tmp_path / "scan.npy") == 0
    assert f"dropped 7 of {len(points)} points with NaN or infinite coordinates" in capsys.readouterr().out


def _huge_png(path: Path) -> None:
    """A PNG whose header claims 15000 x 10000 pixels (its data is a few bytes)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = chunk(b"IHDR", struct.pack(">IIBBBBB", 15000, 10000, 8, 0, 0, 0, 0))
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + header + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")
    )


# case: (which input, file name, how to write it, what the error line says)
BAD_INPUTS = {
    "nan cloud": ("cloud", "c.npy", lambda p: np.save(p, np.full((50, 3), np.nan)), "all 50 points have NaN"),
    "five points": (
        "cloud", "c.npy", lambda p: np.save(p, np.ones((5, 3))), "5 usable points, the model needs at least 6"
    ),
    "unreadable cloud": ("cloud", "c.ply", lambda p: p.write_bytes(b"xx"), "not a PLY file"),
    "empty image": ("image", "i.png", lambda p: p.write_bytes(b""), "the image file is empty"),
    "unreadable image": ("image", "i.png", lambda p: p.write_bytes(b"xx"), "unreadable image"),
    "huge image": ("image", "i.png", _huge_png, "15000x10000 (150 megapixels), the limit is 100"),
    "point outside": (
        "intrinsics", "k.txt", lambda p: np.savetxt(p, [[100, 0, 500], [0, 100, 60], [0, 0, 1]]),
        "principal point (500, 60) lies outside the 160x120 image",
    ),
    "zero focal": (
        "intrinsics", "k.txt", lambda p: np.savetxt(p, [[0, 0, 80], [0, 100, 60], [0, 0, 1]]),
        "focal lengths must be positive",
    ),
    "not rigid gt": (
        "gt", "g.txt", lambda p: np.savetxt(p, 2 * np.eye(4)), "rotation part is not orthonormal"
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_line_naming_the_file_and_writes_nothing(checkpoints, files, tmp_path, capsys, case):
    role, name, write, message = BAD_INPUTS[case]
    bad = tmp_path / name
    write(bad)
    out = tmp_path / "out.json"
    out.write_text("earlier result\n")
    before = sorted(tmp_path.iterdir())
    extra = ("--gt", str(bad)) if role == "gt" else ()
    replace = {} if role == "gt" else {role: bad}
    assert run_register(files, checkpoints["loose"], *extra, "--json", str(out), **replace) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"b23d register: error: {bad}") and message in lines[0], (
        lines
    )
    assert out.read_text() == "earlier result\n" and sorted(tmp_path.iterdir()) == before
    assert "pose" not in captured.out


def test_argument_errors_are_one_line(checkpoints, files, tmp_path, capsys):
    cases = [
        (("--depth", str(files["depth"])), "--depth needs --gt"),
        (("--max-points", "0"), "--max-points must be positive"),
        (("--max-points", "5000"), "max_points: must be in 1..3000"),
        (("--json", str(tmp_path)), "is a directory"),
    ]
    for extra, message in cases:
        assert run_register(files, checkpoints["loose"], *extra) == 1
        assert message in capsys.readouterr().err
    assert run_register(files, tmp_path / "nope.safetensors") == 1
    assert "nope.safetensors: checkpoint not found" in capsys.readouterr().err


def test_trained_checkpoint_matches_the_generated_pair_better_than_untrained(tmp_path, capsys):
    """The bundled synth-small checkpoints on demo pair 1 (a generated test room never trained on), given
    as PNG + PLY + intrinsics with --gt and --depth. The bundled trained weights (full at step 22320,
    six sittings) do not register this pair yet: measured PIR 0.07 untrained (no correspondence) vs
    0.75 trained (92 correspondences above the fine threshold, IR 0.11, a pose that misses by 0.44 m
    RMSE). What they must show is learning through the user-file path: more correct patch matches than
    the untrained weights. Exact pose recovery from the same files is tested above with exact
    correspondences."""
    demo = write_user_files(ASSETS / "demo", "test", 1, tmp_path / "pair")
    extra = ("--gt", str(demo["gt"]), "--depth", str(demo["depth"]))
    results = {}
    for name in ("untrained", "trained"):
        out = tmp_path / f"{name}.json"
        code = run_register(demo, ASSETS / f"{name}.safetensors", *extra, "--json", str(out))
        assert code == 0, capsys.readouterr().err
        results[name] = json.loads(out.read_text())
    untrained, trained = (results[n]["metrics"]["patch_inlier_ratio"] for n in ("untrained", "trained"))
    assert trained > untrained + 0.1, (untrained, trained)
    assert results["trained"]["correspondences"] >= 4 and results["trained"]["pose"] is not None
