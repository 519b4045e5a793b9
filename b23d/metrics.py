"""The paper's evaluation metrics, as 2D3D-MATR's evaluation computes them (docs/DESIGN.md section 5).

Per pair:

- IR (inlier ratio): share of predicted pixel-point matches whose pixel, back-projected with the image's
  depth, lies within 5 cm of the point moved by the ground truth; a pixel without depth (or outside the
  image) is an outlier; no matches -> 0.
- FMR (feature matching recall): the pair counts when IR >= 0.1.
- RMSE: ``sqrt(mean_p ||T_gt p - T_est p||^2)`` over the fragment's points. (2D3D-MATR's code takes the mean
  of the norms, a lower bound of this.)
- RR (registration recall): the pair counts when RMSE < 0.1 m; fewer than 4 matches or a failed pose fail.
- RRE / RTE: rotation error in degrees and translation error in metres of the estimate, averaged over
  the *registered* pairs only (RMSE < 0.1 m), as the reference does.
- PIR (patch inlier ratio): share of predicted patch matches that are ground-truth patch pairs (overlap
  > 0, the reference's evaluation; ``patch_overlap`` raises the bar); no matches -> 0.

Every metric is averaged over the pairs of a scene first, then over the scenes (macro average); a scene
without registered pairs has no RRE / RTE and is left out of their mean.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from b23d.geometry import apply_transform, backproject, rotation_error_deg

if TYPE_CHECKING:
    from b23d.data.sample import PairSample
    from b23d.losses.targets import PatchTargets
    from b23d.model.outputs import B23DOutput

ArrayLike = np.ndarray | torch.Tensor | Sequence[Any]


@dataclass(frozen=True)
class MetricThresholds:
    inlier_radius: float = 0.05  # m, IR
    feature_match_inlier_ratio: float = 0.1  # FMR: IR at least this
    registration_rmse: float = 0.1  # m, RR: RMSE below this
    min_correspondences: int = 4  # fewer matches: registration fails
    patch_overlap: float = 0.0  # PIR: a ground-truth pair has overlap above this


def _numpy(x: ArrayLike, dtype: type = np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def inlier_ratio(
    pixels: ArrayLike,
    points: ArrayLike,
    depth: ArrayLike,
    intrinsics: ArrayLike,
    cloud_to_image: ArrayLike,
    radius: float = 0.05,
) -> float:
    """IR of (K, 2) pixel (u, v) / (K, 3) cloud-frame point matches against a (H, W) metric depth image."""
    pixels, points = _numpy(pixels).reshape(-1, 2), _numpy(points).reshape(-1, 3)
    if len(pixels) != len(points):
        raise ValueError(f"inlier_ratio: {len(pixels)} pixels but {len(points)} points")
    if len(pixels) == 0:
        return 0.0
    depth = _numpy(depth)
    height, width = depth.shape
    pixel = np.floor(np.nan_to_num(pixels, nan=-1.0) + 0.5).astype(np.int64)  # nearest pixel centre
    inside = (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    d = np.zeros(len(pixel))
    d[inside] = depth[pixel[inside, 1], pixel[inside, 0]]
    has_depth = inside & np.isfinite(d) & (d > 0)
    lifted = backproject(pixel.astype(np.float64), np.where(has_depth, d, 0.0), _numpy(intrinsics))
    moved = apply_transform(_numpy(cloud_to_image), points)
    close = np.linalg.norm(lifted - moved, axis=1) < radius
    return float(np.mean(has_depth & close))


def registration_rmse(points: ArrayLike, gt_transform: ArrayLike, est_transform: ArrayLike) -> float:
    """``sqrt(mean ||T_gt p - T_est p||^2)`` over (N, 3) points, in metres."""
    points = _numpy(points).reshape(-1, 3)
    difference = apply_transform(_numpy(gt_transform), points) - apply_transform(
        _numpy(est_transform), points
    )
    return float(np.sqrt(np.mean(np.sum(difference**2, axis=1)))) if len(points) else 0.0


def patch_inlier_ratio(
    image_indices: ArrayLike, node_indices: ArrayLike, targets: PatchTargets, overlap: float = 0.0
) -> float:
    """PIR of K predicted (image token, node) matches against the ground-truth pairs of ``targets``."""
    image_indices = _numpy(image_indices, np.int64).ravel()
    node_indices = _numpy(node_indices, np.int64).ravel()
    if len(image_indices) == 0:
        return 0.0
    keep = _numpy(targets.overlaps) > overlap
    truth = _numpy(targets.image_indices, np.int64)[keep] * targets.num_nodes
    truth += _numpy(targets.node_indices, np.int64)[keep]
    return float(np.isin(image_indices * targets.num_nodes + node_indices, truth).mean())


def pose_errors(
    points: ArrayLike, gt_transform: ArrayLike, est_transform: ArrayLike
) -> tuple[float, float, float]:
    """(RMSE over the (N, 3) ``points`` in metres, RRE in degrees, RTE in metres) of an estimate."""
    gt, est = _numpy(gt_transform), _numpy(est_transform)
    rmse = registration_rmse(points, gt, est)
    return rmse, rotation_error_deg(gt[:3, :3], est[:3, :3]), float(np.linalg.norm(gt[:3, 3] - est[:3, 3]))


@dataclass(frozen=True)
class PairMetrics:
    """Metrics of one pair. rmse / rre / rte are inf / nan without a pose estimate."""

    inlier_ratio: float
    feature_matched: bool  # IR >= threshold
    num_correspondences: int
    pose_success: bool  # an estimate exists (enough matches, PnP succeeded)
    rmse: float
    registered: bool  # RMSE < threshold
    rre: float  # degrees
    rte: float  # metres
    patch_inlier_ratio: float | None = None  # None when no patch matches were given


def evaluate_pair(
    *,
    corr_pixels: ArrayLike,
    corr_points: ArrayLike,
    cloud_points: ArrayLike,
    depth: ArrayLike,
    intrinsics: ArrayLike,
    cloud_to_image: ArrayLike,
    estimated_transform: ArrayLike | None,
    patch_matches: tuple[ArrayLike, ArrayLike] | None = None,
    patch_targets: PatchTargets | None = None,
    thresholds: MetricThresholds = MetricThresholds(),
) -> PairMetrics:
    """All metrics of one pair.

    Args:
        corr_pixels, corr_points: (K, 2) pixels and (K, 3) cloud-frame points of the predicted matches.
        cloud_points: (N, 3) the fragment's points (cloud frame) for the RMSE.
        depth, intrinsics, cloud_to_image: (H, W) metric depth, (3, 3) and the (4, 4) ground truth.
        estimated_transform: (4, 4) estimated cloud -> camera transform, or None when the pose failed.
        patch_matches: (image token indices (P,), node indices (P,)) predicted patch matches, for PIR.
        patch_targets: the pair's ground-truth patch pairs (needed with ``patch_matches``).
    """
    ir = inlier_ratio(corr_pixels, corr_points, depth, intrinsics, cloud_to_image, thresholds.inlier_radius)
    count = len(_numpy(corr_pixels).reshape(-1, 2))
    success = estimated_transform is not None and count >= thresholds.min_correspondences
    rmse, rre, rte = math.inf, math.nan, math.nan
    if success:
        rmse, rre, rte = pose_errors(cloud_points, cloud_to_image, estimated_transform)
    pir = None
    if patch_matches is not None:
        if patch_targets is None:
            raise ValueError("evaluate_pair: patch_matches given without patch_targets")
        pir = patch_inlier_ratio(*patch_matches, patch_targets, thresholds.patch_overlap)
    return PairMetrics(
        inlier_ratio=ir,
        feature_matched=ir >= thresholds.feature_match_inlier_ratio,
        num_correspondences=count,
        pose_success=success,
        rmse=rmse,
        registered=bool(success and rmse < thresholds.registration_rmse),
        rre=rre,
        rte=rte,
        patch_inlier_ratio=pir,
    )


def evaluate_output(
    sample: PairSample,
    output: B23DOutput,
    patch_targets: PatchTargets | None = None,
    thresholds: MetricThresholds = MetricThresholds(),
) -> PairMetrics:
    """:func:`evaluate_pair` of a model output (eval mode) against its sample; RMSE over ``sample.points``."""
    sample.require_ground_truth("evaluate_output")
    return evaluate_pair(
        corr_pixels=output.fine.pixels,
        corr_points=output.fine.points,
        cloud_points=sample.points,
        depth=sample.depth,
        intrinsics=sample.intrinsics,
        cloud_to_image=sample.cloud_to_image,
        estimated_transform=output.pose,
        patch_matches=None
        if patch_targets is None
        else (output.coarse.image_indices, output.coarse.node_indices),
        patch_targets=patch_targets,
        thresholds=thresholds,
    )


# ----------------------------------------------------------------------------- aggregation

METRIC_KEYS = ("IR", "FMR", "RR", "RRE", "RTE", "PIR")


@dataclass(frozen=True)
class SceneMetrics:
    """Means over a scene's pairs (or, for ``MetricsSummary.mean``, over scenes). None: undefined."""

    inlier_ratio: float
    feature_matching_recall: float
    registration_recall: float
    rre: float | None  # degrees, registered pairs only
    rte: float | None  # metres, registered pairs only
    patch_inlier_ratio: float | None
    pairs: int

    def to_dict(self) -> dict[str, float | int | None]:
        values = (
            self.inlier_ratio,
            self.feature_matching_recall,
            self.registration_recall,
            self.rre,
            self.rte,
            self.patch_inlier_ratio,
        )
        return {**dict(zip(METRIC_KEYS, values, strict=True)), "pairs": self.pairs}


def _mean(values: Iterable[float | None]) -> float | None:
    kept = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(kept)) if kept else None


@dataclass(frozen=True)
class MetricsSummary:
    scenes: dict[str, SceneMetrics]  # sorted by scene name
    mean: SceneMetrics  # macro average over scenes; ``pairs`` is the total

    def to_dict(self) -> dict[str, Any]:
        """JSON-able ``{"scenes": {name: {"IR", "FMR", "RR", "RRE", "RTE", "PIR", "pairs"}}, "mean"}``."""
        return {"scenes": {name: m.to_dict() for name, m in self.scenes.items()}, "mean": self.mean.to_dict()}


def aggregate(per_pair: Iterable[tuple[str, PairMetrics]]) -> MetricsSummary:
    """Per-scene means of the pairs' metrics, then their macro average over scenes."""
    grouped: dict[str, list[PairMetrics]] = {}
    for scene, metrics in per_pair:
        grouped.setdefault(str(scene), []).append(metrics)
    if not grouped:
        raise ValueError("aggregate: no pairs to aggregate")
    scenes = {}
    for name in sorted(grouped):
        pairs = grouped[name]
        registered = [m for m in pairs if m.registered]
        scenes[name] = SceneMetrics(
            inlier_ratio=float(np.mean([m.inlier_ratio for m in pairs])),
            feature_matching_recall=float(np.mean([m.feature_matched for m in pairs])),
            registration_recall=float(np.mean([m.registered for m in pairs])),
            rre=_mean(m.rre for m in registered),
            rte=_mean(m.rte for m in registered),
            patch_inlier_ratio=_mean(m.patch_inlier_ratio for m in pairs),
            pairs=len(pairs),
        )
    values = list(scenes.values())
    mean = SceneMetrics(
        inlier_ratio=float(np.mean([s.inlier_ratio for s in values])),
        feature_matching_recall=float(np.mean([s.feature_matching_recall for s in values])),
        registration_recall=float(np.mean([s.registration_recall for s in values])),
        rre=_mean(s.rre for s in values),
        rte=_mean(s.rte for s in values),
        patch_inlier_ratio=_mean(s.patch_inlier_ratio for s in values),
        pairs=sum(s.pairs for s in values),
    )
    return MetricsSummary(scenes, mean)


# (key, title, factor, digits) of the table's row groups; ratios are shown in percent like the paper.
_ROWS = (
    ("IR", "Inlier Ratio (%) ↑", 100.0, 1),
    ("FMR", "Feature Matching Recall (%) ↑", 100.0, 1),
    ("RR", "Registration Recall (%) ↑", 100.0, 1),
    ("RRE", "Relative Rotation Error (deg) ↓", 1.0, 2),
    ("RTE", "Relative Translation Error (m) ↓", 1.0, 3),
    ("PIR", "Patch Inlier Ratio (%) ↑", 100.0, 1),
)


def format_table(summary: MetricsSummary | Mapping[str, MetricsSummary]) -> str:
    """The paper's results table: one row group per metric, scenes as columns plus Mean.

    ``summary`` may map model (or checkpoint) names to summaries to compare them, one row each.
    """
    models = {"B2-3Dnet": summary} if isinstance(summary, MetricsSummary) else dict(summary)
    if not models:
        raise ValueError("format_table: nothing to format")
    scenes = sorted({name for s in models.values() for name in s.scenes})
    columns = [*scenes, "Mean"]
    label_width = max(len(name) for name in models) + 2
    width = max(7, *(len(c) for c in columns))
    lines = [" " * label_width + "".join(f"{c:>{width + 1}}" for c in columns)]
    pairs = {
        name: [s.scenes[c].pairs if c in s.scenes else None for c in scenes] + [s.mean.pairs]
        for name, s in models.items()
    }
    rule = "-" * len(lines[0])
    for key, title, factor, digits in _ROWS:
        lines += [rule, title]
        for name, s in models.items():
            cells = []
            for column in columns:
                metrics = s.mean if column == "Mean" else s.scenes.get(column)
                value = None if metrics is None else metrics.to_dict()[key]
                cells.append("-" if value is None else f"{value * factor:.{digits}f}")
            lines.append(f"{name:<{label_width}}" + "".join(f"{c:>{width + 1}}" for c in cells))
    lines += [rule, "Pairs"]
    for name, counts in pairs.items():
        lines.append(
            f"{name:<{label_width}}" + "".join(f"{'-' if c is None else c:>{width + 1}}" for c in counts)
        )
    return "\n".join(lines)


__all__ = [
    "MetricThresholds",
    "MetricsSummary",
    "PairMetrics",
    "SceneMetrics",
    "aggregate",
    "evaluate_output",
    "evaluate_pair",
    "format_table",
    "inlier_ratio",
    "patch_inlier_ratio",
    "pose_errors",
    "registration_rmse",
]
