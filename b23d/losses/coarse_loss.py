"""L_coarse: the weighted circle loss on the final (T, M) coarse score map against the patch overlaps.

Distances are the L2 distances of the unit-norm patch features, ``sqrt(2 - 2 cos)``. A pair is positive
when its overlap (the min of the two directional ratios, :mod:`b23d.losses.targets`) exceeds 0.3, weighted
by ``sqrt(overlap)``; negative when the *max* of the two ratios is below 0.2. (2D3D-MATR means the same —
its variable is called ``max_overlaps`` — but a key typo makes its code read the min there too, which turns
a small patch lying wholly inside a large one into a negative; ``negatives_from_min=True`` reproduces it.)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from b23d.config import LossConfig
from b23d.losses.circle_loss import circle_loss
from b23d.losses.targets import PatchTargets


@dataclass
class CoarseLossOutput:
    loss: torch.Tensor  # () scalar
    num_positives: int  # patch pairs with overlap > positive threshold
    num_negatives: int


def coarse_distances(scores: torch.Tensor) -> torch.Tensor:
    """(T, M) L2 feature distance from cosine similarities; the 1e-8 keeps sqrt's gradient finite at 0."""
    return torch.sqrt((2.0 - 2.0 * scores).clamp_min(0.0) + 1e-8)


def coarse_loss(
    scores: torch.Tensor,
    targets: PatchTargets,
    config: LossConfig,
    *,
    negatives_from_min: bool = False,
    reference_padding: bool = False,
    token_masks: torch.Tensor | None = None,
) -> CoarseLossOutput:
    """Circle loss of the coarse score map.

    Args:
        scores: (T, M) cosine similarities of image tokens (layout order) and point nodes.
        targets: ground-truth patch pairs of the same T tokens and M nodes.
        config: overlap thresholds and the coarse circle-loss settings.
        negatives_from_min: take negatives by the min overlap, as the released 2D3D-MATR code does.
        reference_padding: see :func:`b23d.losses.circle_loss.circle_loss`.
        token_masks: (T,) bool tokens that take part (2D3D-MATR leaves out the tokens without depth,
            as coarse matching does); all when None.
    """
    if scores.shape != (targets.num_tokens, targets.num_nodes):
        raise ValueError(
            f"coarse_loss: score map {tuple(scores.shape)} does not match the targets' "
            f"({targets.num_tokens}, {targets.num_nodes}) tokens x nodes"
        )
    targets = targets.to(scores.device)
    overlaps = targets.dense()  # (T, M)
    negative_overlaps = overlaps if negatives_from_min else targets.dense(targets.max_overlaps)
    if token_masks is not None:
        token_masks = token_masks.to(scores.device)
        scores, overlaps, negative_overlaps = (
            scores[token_masks],
            overlaps[token_masks],
            negative_overlaps[token_masks],
        )
    positive_mask = overlaps > config.coarse_positive_overlap
    negative_mask = negative_overlaps < config.coarse_negative_overlap
    loss = circle_loss(
        coarse_distances(scores),
        positive_mask,
        negative_mask,
        config.coarse,
        positive_scales=torch.sqrt(overlaps),
        reference_padding=reference_padding,
    )
    return CoarseLossOutput(loss, int(positive_mask.sum()), int(negative_mask.sum()))


__all__ = ["CoarseLossOutput", "coarse_distances", "coarse_loss"]
