"""Ground-truth correctness of the model's coarse and fine matches, and the pair's metrics.

Everything here comes from the sample's ground truth (depth, intrinsics, ``cloud_to_image``), never from
the model's own scores:

- a coarse match (image token, point node) is correct when the two patches overlap under the ground
  truth by more than ``thresholds.patch_overlap`` (0: any overlap, the PIR of 2D3D-MATR's evaluation);
  the overlap is :func:`b23d.losses.targets.output_patch_targets`' (the loss's radii);
- a fine match (pixel, point) is correct when it is an inlier of :func:`b23d.metrics.inlier_ratio`: the
  pixel back-projected with its depth lies within 5 cm of the ground-truth-moved point.

Both need the depth and the ground-truth pose. A user's pair may have neither, or the pose alone:
:func:`judge_pair` then leaves correctness out and computes only the metrics that the known parts allow.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from b23d.config import ModelConfig
from b23d.data.sample import PairSample
from b23d.losses.targets import PatchTargets, output_patch_targets
from b23d.metrics import MetricThresholds, PairMetrics, evaluate_output, inlier_ratio
from b23d.model.outputs import B23DOutput

# The metrics that need nothing but the model's output.
GROUND_TRUTH_FREE = ("num_correspondences", "pose_success")


@dataclass
class MatchCorrectness:
    coarse_correct: np.ndarray  # (K,) bool
    coarse_overlaps: np.ndarray  # (K,) float32 ground-truth overlap of each matched patch pair
    fine_correct: np.ndarray  # (F,) bool
    patch_targets: PatchTargets
    metrics: PairMetrics

    def metrics_dict(self) -> dict[str, Any]:
        """The pair's metrics as plain Python values (JSON-able; inf / nan kept)."""
        return {
            key: value if value is None or isinstance(value, bool | int) else float(value)
            for key, value in dataclasses.asdict(self.metrics).items()
        }


def fine_correctness(
    sample: PairSample, pixels: torch.Tensor, points: torch.Tensor, radius: float = 0.05
) -> np.ndarray:
    """(F,) bool: which (F, 2) pixel / (F, 3) cloud-frame point matches are IR inliers.

    Each match is scored by :func:`b23d.metrics.inlier_ratio` alone (its IR is 1 or 0), so "correct"
    here and the IR of the evaluation can never disagree.
    """
    pixels = pixels.detach().cpu().double().numpy().reshape(-1, 2)
    points = points.detach().cpu().double().numpy().reshape(-1, 3)
    depth = sample.depth.detach().cpu().numpy()
    intrinsics = sample.intrinsics.detach().cpu().double().numpy()
    gt = sample.cloud_to_image.detach().cpu().double().numpy()
    return np.array(
        [
            inlier_ratio(pixel[None], point[None], depth, intrinsics, gt, radius) > 0.5
            for pixel, point in zip(pixels, points, strict=True)
        ],
        dtype=bool,
    )


def evaluate_matches(
    sample: PairSample,
    output: B23DOutput,
    config: ModelConfig,
    thresholds: MetricThresholds | None = None,
) -> MatchCorrectness:
    """Ground-truth correctness of ``output``'s coarse and fine matches, and the pair's metrics.

    Args:
        sample: the pair the model ran on (its ground truth is read here, never by the model).
        output: the model's output for ``sample``.
        config: the model's config (the loss's overlap radii define a ground-truth patch pair).
        thresholds: the evaluation's thresholds (default :class:`b23d.metrics.MetricThresholds`).
    """
    sample.require_ground_truth("viz.trace.correctness.evaluate_matches")
    thresholds = thresholds or MetricThresholds()
    targets = output_patch_targets(sample, output, config.loss)
    coarse = output.coarse
    overlaps = targets.dense()[coarse.image_indices, coarse.node_indices].cpu().numpy()  # (K,)
    fine = output.fine
    return MatchCorrectness(
        coarse_correct=overlaps > thresholds.patch_overlap,
        coarse_overlaps=overlaps,
        fine_correct=fine_correctness(sample, fine.pixels, fine.points, thresholds.inlier_radius),
        patch_targets=targets,
        metrics=evaluate_output(sample, output, targets, thresholds),
    )


def judge_pair(
    sample: PairSample,
    output: B23DOutput,
    config: ModelConfig,
    thresholds: MetricThresholds | None = None,
) -> tuple[MatchCorrectness | None, dict[str, Any]]:
    """Correctness and metrics of ``output`` as far as ``sample``'s ground truth goes.

    With the depth and the pose: :func:`evaluate_matches` and its metrics. With the pose alone: no
    correctness (it needs the depth), and the pose errors (RMSE, registered, RRE, RTE) as ``b23d
    register`` computes them. With neither: no correctness, and only :data:`GROUND_TRUTH_FREE`. Metrics
    that cannot be computed are left out of the dict, never filled in.
    """
    from b23d.register import ground_truth_metrics

    thresholds = thresholds or MetricThresholds()
    if sample.has_ground_truth:
        judged = evaluate_matches(sample, output, config, thresholds)
        return judged, judged.metrics_dict()
    pixels = output.fine.pixels.detach().cpu()
    pose = None if output.pose is None else output.pose.detach().cpu().double().numpy()
    count = int(pixels.shape[0])
    if sample.cloud_to_image is None:
        success = pose is not None and count >= thresholds.min_correspondences
        return None, {"num_correspondences": count, "pose_success": bool(success)}
    metrics = ground_truth_metrics(sample, pixels, pose, thresholds) or {}
    return None, {
        key: value if isinstance(value, bool | int) else float(value)
        for key, value in metrics.items()
        if value is not None
    }


__all__ = ["GROUND_TRUTH_FREE", "MatchCorrectness", "evaluate_matches", "fine_correctness", "judge_pair"]
