"""One checkpoint's health on a split: the figures a learning curve and the recipe study plot per step.

:func:`measure_checkpoint` runs the checkpoint (eval mode, its own settings) on every ``pair_every``-th pair
of a prepared split and returns one :class:`CurvePoint`:

- the collapse meter of the fine features (:mod:`b23d.collapse`), averaged over the pairs;
- fine recall in the patch: the share of ground-truth pixels whose most similar point among their
  point's patch (node) is a positive (what test-time fine matching faces), and its chance level;
- PIR, fine IR and RR, macro-averaged over scenes as ``b23d eval`` reports them (:mod:`b23d.metrics`).

Deterministic for a checkpoint and a split (the random pairs of the meter are seeded per pair).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from b23d.collapse import CollapseMeter, collapse_meter, mean_meter


@dataclass(frozen=True)
class PatchChoices:
    """Per correspondence with a positive candidate in its patch (R of them): the in-patch choice."""

    rows: torch.Tensor  # (R,) int64 indices into the fine correspondences
    hits: torch.Tensor  # (R,) bool: the most similar candidate is a positive
    chance: torch.Tensor  # (R,) float32 positives / candidates


@dataclass(frozen=True)
class CurvePoint:
    step: int
    pairs: int
    collapse: CollapseMeter
    patch_recall: float  # nan when no pair had a correspondence with a positive in its patch
    patch_chance: float
    pir: float | None
    ir: float
    rr: float

    def to_dict(self) -> dict[str, float | int | None]:
        """Flat JSON-able row (the meter's fields prefixed ``cos_``)."""
        flat = {k: v for k, v in asdict(self).items() if k != "collapse"}
        return {**flat, **{f"cos_{k}": v for k, v in self.collapse.to_dict().items() if k != "pairs"}}


@torch.no_grad()
def patch_choices(pixel_features, point_features, fine, candidates, loss) -> PatchChoices | None:
    """The in-patch choice of each correspondence that has a positive candidate, None if none has.
    ``fine`` / ``candidates``: :func:`b23d.losses.targets.build_fine_targets` and
    :func:`~b23d.losses.targets.build_patch_candidates`; ``loss``: the radii (:class:`LossConfig`)."""
    positive = (
        candidates.masks
        & (candidates.dist_3d < loss.fine_positive_radius_3d)
        & (candidates.dist_2d < loss.fine_positive_radius_2d)
    )  # (G, K)
    rows = positive.any(dim=1)
    if not bool(rows.any()):
        return None
    pixels = F.normalize(pixel_features[fine.flat_pixels[rows]].float(), dim=-1)  # (R, C)
    index = candidates.point_indices[rows].clamp_max(len(point_features) - 1)  # (R, K)
    points = F.normalize(point_features.float(), dim=-1)[index]  # (R, K, C)
    similarity = torch.einsum("rc,rkc->rk", pixels, points).masked_fill(~candidates.masks[rows], -2.0)
    best = similarity.argmax(dim=1)  # (R,)
    hits = positive[rows][torch.arange(len(best)), best]
    chance = positive[rows].sum(1) / candidates.masks[rows].sum(1)
    return PatchChoices(rows.nonzero().flatten(), hits, chance.float())


def patch_recall(pixel_features, point_features, fine, candidates, loss) -> tuple[float, float] | None:
    """(recall, chance) of the in-patch choice over one pair's correspondences (:func:`patch_choices`),
    None if none has a positive candidate."""
    choices = patch_choices(pixel_features, point_features, fine, candidates, loss)
    if choices is None:
        return None
    return float(choices.hits.float().mean()), float(choices.chance.mean())


def fine_diagnostics(
    sample, output, loss, *, seed: int = 0
) -> tuple[CollapseMeter, tuple[float, float] | None]:
    """One pair's fine :class:`~b23d.collapse.CollapseMeter` and in-patch (recall, chance)
    (:func:`patch_recall`) of the model's ``output`` for ``sample``; ``loss``: the radii."""
    from b23d.losses.targets import build_fine_targets, build_patch_candidates

    fine = build_fine_targets(sample, output.points, radius_3d=loss.fine_positive_radius_3d)
    pixel_features = output.backbone.image_fine[0].flatten(1).T  # (H*W, C)
    point_features = output.backbone.point_fine  # (N, C)
    meter = collapse_meter(pixel_features, point_features, fine.flat_pixels, fine.point_indices, seed=seed)
    candidates = build_patch_candidates(sample, output.points, output.point_patches, fine)
    return meter, patch_recall(pixel_features, point_features, fine, candidates, loss)


def measure_checkpoint(
    checkpoint: str | Path, data: str | Path, split: str = "val", pair_every: int = 1
) -> CurvePoint:
    """The :class:`CurvePoint` of ``checkpoint`` on every ``pair_every``-th pair of ``data``'s ``split``."""
    from b23d.checkpoint import model_from_checkpoint
    from b23d.data import PairDataset
    from b23d.losses.targets import output_patch_targets
    from b23d.metrics import aggregate, evaluate_output

    if pair_every < 1:
        raise ValueError(f"pair_every must be >= 1, got {pair_every}")
    model, ckpt = model_from_checkpoint(checkpoint)
    config = ckpt.config
    loss = config.loss
    dataset = PairDataset(
        data, split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    if len(dataset) == 0:
        raise ValueError(f"{data}: split {split!r} has no pairs")
    meters, recalls, chances, per_pair = [], [], [], []
    for index in range(0, len(dataset), pair_every):
        sample = dataset[index]
        output = model.predict(sample)
        patch_targets = output_patch_targets(sample, output, loss)
        per_pair.append((sample.scene_name, evaluate_output(sample, output, patch_targets=patch_targets)))
        meter, choice = fine_diagnostics(sample, output, loss, seed=index)
        meters.append(meter)
        if choice is not None:
            recalls.append(choice[0])
            chances.append(choice[1])
    summary = aggregate(per_pair).mean
    return CurvePoint(
        step=ckpt.step,
        pairs=len(per_pair),
        collapse=mean_meter(meters),
        patch_recall=float(np.mean(recalls)) if recalls else math.nan,
        patch_chance=float(np.mean(chances)) if chances else math.nan,
        pir=summary.patch_inlier_ratio,
        ir=summary.inlier_ratio,
        rr=summary.registration_recall,
    )


__all__ = [
    "CurvePoint",
    "PatchChoices",
    "fine_diagnostics",
    "measure_checkpoint",
    "patch_choices",
    "patch_recall",
]
