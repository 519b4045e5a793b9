"""``b23d register``: where is the camera? A photo, a scan, the camera's intrinsics and a checkpoint.

Reads the pair with :func:`b23d.data.user_pair.read_user_pair` (no ground truth needed), runs the model
in eval mode and reports the cloud -> camera pose (or null with the reason), the number of fine
correspondences, the RANSAC inliers and their ratio, and the wall time of each stage (forward hooks on
the model's named stage submodules; what runs between them, the point pyramid and the point patches, is
``outside_stages``). With ``--gt`` the pose errors (RMSE, RR, RRE, RTE) are added, with ``--depth`` too
the correspondence metrics (IR, FMR, PIR), as ``b23d eval`` computes them.

There is no ``--rrd``: ``b23d`` never imports the viewers. Recording such a pair belongs to ``viz``, which
reads it with the same :func:`read_user_pair`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from b23d.fileio import atomic_write_text
from b23d.metrics import MetricThresholds, evaluate_output, pose_errors

if TYPE_CHECKING:
    from b23d.config import ModelConfig
    from b23d.data.sample import PairSample
    from b23d.data.user_pair import UserPair
    from b23d.model.b23dnet import B23DNet
    from b23d.model.outputs import B23DOutput
    from b23d.model.pose import PoseEstimate


@dataclass
class Registration:
    """What ``b23d register`` reports for one pair."""

    pose: np.ndarray | None  # (4, 4) float64 cloud -> camera; None when registration failed
    failure: str | None  # why ``pose`` is None
    num_coarse_matches: int
    num_correspondences: int  # fine pixel-point matches
    num_inliers: int  # RANSAC inliers under the final pose
    timings: dict[str, float]  # seconds, in pipeline order
    metrics: dict[str, Any] | None = None  # with ground truth only
    notes: tuple[str, ...] = ()
    inputs: dict[str, Any] = field(default_factory=dict)

    @property
    def inlier_ratio(self) -> float:
        """RANSAC inliers / correspondences (0 without correspondences)."""
        return self.num_inliers / self.num_correspondences if self.num_correspondences else 0.0

    def to_dict(self) -> dict[str, Any]:
        """The JSON of ``--json`` (NaN / inf become null)."""
        return _json_safe(
            {
                "pose": None if self.pose is None else self.pose.tolist(),
                "failure": self.failure,
                "coarse_matches": self.num_coarse_matches,
                "correspondences": self.num_correspondences,
                "ransac_inliers": self.num_inliers,
                "ransac_inlier_ratio": self.inlier_ratio,
                "timings_s": self.timings,
                "metrics": self.metrics,
                "notes": list(self.notes),
                "inputs": self.inputs,
            }
        )


class StageTimer:
    """Wall time of each named stage submodule's forward calls, measured by forward (pre-)hooks.

    Use as a context manager around the model call; the hooks are removed on exit. On an accelerator
    the device is synchronised at each boundary, so a stage's time includes its kernels.
    """

    def __init__(self, model: nn.Module, names: Iterable[str], device: torch.device) -> None:
        self.seconds: dict[str, float] = {}
        self._names = [name for name in names if isinstance(getattr(model, name, None), nn.Module)]
        self._model = model
        self._device = torch.device(device)
        self._starts: dict[str, float] = {}
        self._handles: list[torch.utils.hooks.RemovableHandle] = []

    def __enter__(self) -> StageTimer:
        for name in self._names:
            module = getattr(self._model, name)
            self._handles.append(module.register_forward_pre_hook(partial(self._start, name)))
            self._handles.append(module.register_forward_hook(partial(self._stop, name)))
        return self

    def __exit__(self, *exc: object) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles.clear()

    def now(self) -> float:
        """``time.perf_counter()`` after the device finished its queued work."""
        if self._device.type != "cpu":
            torch.accelerator.synchronize(self._device)
        return time.perf_counter()

    def _start(self, name: str, module: nn.Module, args: Any) -> None:
        self._starts[name] = self.now()

    def _stop(self, name: str, module: nn.Module, args: Any, output: Any) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + self.now() - self._starts.pop(name)


def summarize_matches(
    pixels: torch.Tensor, estimate: PoseEstimate | None, min_correspondences: int
) -> tuple[np.ndarray | None, str | None, int, int]:
    """(pose, failure reason, correspondences, inliers) of (F, 2) matched ``pixels`` and their estimate."""
    count = int(pixels.shape[0])
    if estimate is not None and estimate.success and estimate.transform is not None:
        return estimate.transform.detach().cpu().double().numpy(), None, count, int(estimate.num_inliers)
    needed = max(min_correspondences, 4)
    if count == 0:
        reason = "no correspondences: fine matching kept no pixel-point match"
    elif count < needed:
        reason = f"only {count} correspondences; PnP + RANSAC needs at least {needed}"
    else:
        reason = f"PnP + RANSAC found no pose with at least 4 inliers among {count} correspondences"
    return None, reason, count, 0


def ground_truth_metrics(
    sample: PairSample,
    pixels: torch.Tensor,
    pose: np.ndarray | None,
    thresholds: MetricThresholds | None = None,
) -> dict[str, Any] | None:
    """The pose errors of ``pose`` against ``sample.cloud_to_image`` (None without it), as ``b23d eval``
    computes them. IR, FMR and PIR need the depth too: :func:`b23d.metrics.evaluate_output`; here they
    are None."""
    if sample.cloud_to_image is None:
        return None
    thresholds = thresholds or MetricThresholds()
    count = int(pixels.shape[0])
    success = pose is not None and count >= thresholds.min_correspondences
    rmse, rre, rte = math.inf, math.nan, math.nan
    if success:
        rmse, rre, rte = pose_errors(sample.points, sample.cloud_to_image, pose)
    return {
        "inlier_ratio": None,
        "feature_matched": None,
        "num_correspondences": count,
        "pose_success": success,
        "rmse": rmse,
        "registered": bool(success and rmse < thresholds.registration_rmse),
        "rre": rre,
        "rte": rte,
        "patch_inlier_ratio": None,
    }


def run_model(model: B23DNet, sample: PairSample) -> tuple[B23DOutput, dict[str, float]]:
    """Eval-mode forward pass with per-stage timings; estimates the pose even if the config skips it."""
    from b23d.model.b23dnet import STAGE_MODULES

    with StageTimer(model, STAGE_MODULES, model.device) as timer:
        start = timer.now()
        output = model.predict(sample)
        if output.pose_estimate is None:
            with torch.no_grad():
                output.pose_estimate = model.pose_estimator(
                    output.fine.pixels, output.fine.points, sample.intrinsics.to(model.device)
                )
            output.pose = output.pose_estimate.transform
        total = timer.now() - start
    timings = {name: timer.seconds[name] for name in STAGE_MODULES if name in timer.seconds}
    timings["outside_stages"] = max(total - sum(timings.values()), 0.0)
    timings["model_total"] = total
    return output, timings


def register(
    checkpoint: str | Path,
    image: str | Path,
    cloud: str | Path,
    intrinsics: str | Path,
    *,
    depth: str | Path | None = None,
    gt: str | Path | None = None,
    max_points: int | None = None,
    seed: int = 0,
    device: str = "cpu",
) -> Registration:
    """Register a user's pair with ``checkpoint``; see the module docstring."""
    from b23d.checkpoint import model_from_checkpoint
    from b23d.data.user_pair import read_user_pair

    start = time.perf_counter()
    model, ckpt = model_from_checkpoint(checkpoint, device)
    loaded = time.perf_counter()
    pair = read_user_pair(
        image, cloud, intrinsics, ckpt.config, depth=depth, gt=gt, max_points=max_points, seed=seed
    )
    read = time.perf_counter()
    output, stage_timings = run_model(model, pair.sample)
    output = output.cpu()
    timings = {"load_checkpoint": loaded - start, "read_inputs": read - loaded, **stage_timings}

    pose, failure, count, inliers = summarize_matches(
        output.fine.pixels, output.pose_estimate, ckpt.config.pose.min_correspondences
    )
    notes = list(pair.notes)
    overlap = depth_overlap(pair.sample) if pair.sample.has_ground_truth else 0
    if pair.sample.has_ground_truth and overlap > 0:
        metrics = _full_metrics(pair.sample, output, ckpt.config)
    else:
        metrics = ground_truth_metrics(pair.sample, output.fine.pixels, pose)
        if metrics is not None and pair.sample.depth is None:
            notes.append("IR, FMR and PIR need the image's depth (--depth)")
        elif metrics is not None:
            # Scored against no depth at all, every match would count as wrong: not a measurement.
            notes.append(
                f"IR, FMR and PIR not computed: the depth {depth} has no valid pixel where the cloud "
                "projects under the ground truth"
            )
    return Registration(
        pose=pose,
        failure=failure,
        num_coarse_matches=len(output.coarse),
        num_correspondences=count,
        num_inliers=inliers,
        timings=timings,
        metrics=metrics,
        notes=tuple(notes),
        inputs=_inputs(checkpoint, pair, depth, gt, device),
    )


def depth_overlap(sample: PairSample) -> int:
    """Cloud points that the ground truth puts in front of the camera, inside the image, on a pixel with
    valid depth: what IR, FMR and PIR are measured on (0: they cannot be)."""
    from b23d.geometry import apply_transform, project

    depth = sample.depth.cpu().numpy()
    camera = apply_transform(
        sample.cloud_to_image.cpu().numpy().astype(np.float64), sample.points.cpu().numpy()
    )
    uv, z = project(camera, sample.intrinsics.cpu().numpy().astype(np.float64))
    pixel = np.floor(uv).astype(np.int64)
    height, width = depth.shape
    inside = (
        (z > 0) & (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    )
    return int((depth[pixel[inside, 1], pixel[inside, 0]] > 0).sum())


def _full_metrics(sample: PairSample, output: B23DOutput, config: ModelConfig) -> dict[str, Any]:
    from b23d.losses.targets import build_patch_targets

    patch_targets = build_patch_targets(
        sample,
        output.points,
        output.point_patches,
        output.layout,
        radius_3d=config.loss.overlap_radius_3d,
        radius_2d=config.loss.overlap_radius_2d,
    )
    return asdict(evaluate_output(sample, output, patch_targets=patch_targets))


def _inputs(
    checkpoint: str | Path, pair: UserPair, depth: str | Path | None, gt: str | Path | None, device: str
) -> dict[str, Any]:
    sample = pair.sample
    return {
        "checkpoint": str(checkpoint),
        "image": sample.image_file,
        "cloud": sample.cloud_file,
        "depth": None if depth is None else str(depth),
        "gt": None if gt is None else str(gt),
        "image_size": list(pair.original_size),  # (H, W) of the file
        "model_input_size": list(sample.image.shape),
        "intrinsics": pair.original_intrinsics.tolist(),
        "model_intrinsics": sample.intrinsics.double().tolist(),
        "cloud_points": pair.cloud_points,
        "dropped_points": pair.dropped_points,
        "points_used": int(sample.points.shape[0]),
        "device": device,
    }


def _json_safe(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(item) for item in value]
    return value


def format_report(result: Registration) -> str:
    """The human-readable summary ``b23d register`` prints."""
    lines = []
    if result.pose is None:
        lines.append(f"pose: null ({result.failure})")
    else:
        lines.append("pose (cloud -> camera):")
        lines += ["  " + " ".join(f"{value:+.6f}" for value in row) for row in result.pose]
    lines.append(
        f"correspondences: {result.num_correspondences} (from {result.num_coarse_matches} patch matches), "
        f"RANSAC inliers: {result.num_inliers} ({result.inlier_ratio:.1%})"
    )
    lines.append("timings (ms): " + ", ".join(f"{k} {v * 1e3:.1f}" for k, v in result.timings.items()))
    if result.metrics is not None:
        m = result.metrics
        shown = {
            "IR": m["inlier_ratio"],
            "RMSE (m)": m["rmse"],
            "registered": m["registered"],
            "RRE (deg)": m["rre"],
            "RTE (m)": m["rte"],
            "PIR": m["patch_inlier_ratio"],
        }
        lines.append("metrics: " + ", ".join(f"{k} {_fmt(v)}" for k, v in shown.items()))
    lines += [f"note: {note}" for note in result.notes]
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--image", required=True, type=Path, help="the photo (any format OpenCV reads)")
    parser.add_argument("--cloud", required=True, type=Path, help="the scan: .ply, .pcd, .xyz, .pts or .npy")
    parser.add_argument(
        "--intrinsics",
        required=True,
        type=Path,
        help="3x3 text matrix, JSON with fx/fy/cx/cy, or a COLMAP 'PINHOLE W H fx fy cx cy' line",
    )
    parser.add_argument("--checkpoint", required=True, type=Path, help=".pt checkpoint or .safetensors")
    parser.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the result as JSON")
    parser.add_argument(
        "--max-points", type=int, default=None, metavar="N", help="subsample the cloud to N points"
    )
    parser.add_argument("--depth", type=Path, default=None, help="depth PNG in mm (with --gt: IR, FMR, PIR)")
    parser.add_argument("--gt", type=Path, default=None, metavar="POSE", help="4x4 text ground-truth pose")
    parser.add_argument("--seed", type=int, default=0, help="seed of the cloud's random subsample")
    parser.add_argument("--device", default="cpu")


def main(args: argparse.Namespace) -> int:
    if args.depth is not None and args.gt is None:
        raise ValueError("--depth needs --gt: IR, FMR and PIR compare the matches with the ground-truth pose")
    if args.max_points is not None and args.max_points <= 0:
        raise ValueError(f"--max-points must be positive, got {args.max_points}")
    if args.json is not None and args.json.is_dir():
        raise ValueError(f"--json {args.json}: is a directory")
    result = register(
        args.checkpoint,
        args.image,
        args.cloud,
        args.intrinsics,
        depth=args.depth,
        gt=args.gt,
        max_points=args.max_points,
        seed=args.seed,
        device=args.device,
    )
    print(format_report(result))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(result.to_dict(), indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
