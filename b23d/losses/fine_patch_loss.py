"""L_fine_patch: the fine circle loss against the pixel's own patch, an optional term beyond the paper.

The paper's L_fine (:mod:`b23d.losses.fine_loss`) contrasts each sampled pixel with the *other sampled
correspondences*, spread over the whole image: its negatives are almost always far away and easy. Test-time
fine matching instead chooses among the points of one matched patch, 10-20 cm of surface. This term takes
each sampled correspondence's pixel as the anchor and the points of its ground-truth point's patch as the
candidates, with L_fine's radii (positive: 3D < 3.75 cm and 2D < 8 px; negative: 3D > 0.1 m or 2D > 12 px)
and circle-loss settings, rows only. Its weight (``LossConfig.fine_patch_weight``) is 0 in every preset,
which is the paper; the term is still measured then, as ``fine_patch_recall``: the share of sampled pixels
whose most similar candidate is a positive, the pixel-to-point half of what fine matching needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from b23d.config import LossConfig
from b23d.losses.circle_loss import circle_loss
from b23d.losses.fine_loss import flat_pixel_features
from b23d.losses.targets import FineTargets, PatchCandidates


@dataclass
class FinePatchLossOutput:
    loss: torch.Tensor  # () scalar
    recall: float  # share of sampled anchors whose most similar candidate is a positive (nan: none)


def fine_patch_loss(
    image_features: torch.Tensor,
    point_features: torch.Tensor,
    targets: FineTargets,
    candidates: PatchCandidates,
    config: LossConfig,
    sampled: torch.Tensor,
) -> FinePatchLossOutput:
    """Circle loss of each sampled pixel against the points of its patch.

    Args:
        image_features: (1, C, H, W) full-resolution image features (or (C, H, W) / (H*W, C)).
        point_features: (N, C) features of the points the targets index.
        targets: ground-truth correspondences of the pair.
        candidates: :func:`b23d.losses.targets.build_patch_candidates` of ``targets``.
        config: radii and the fine circle-loss settings.
        sampled: (S,) int64 the correspondences to use (L_fine's sample, so no random draw of its own).
    """
    if len(candidates) != len(targets):
        raise ValueError(f"fine_patch_loss: {len(candidates)} candidate rows for {len(targets)} targets")
    pixel_features = flat_pixel_features(image_features)  # (H*W, C)
    device = point_features.device
    num_points = point_features.shape[0]
    pick = sampled.to(device)
    size = len(pick)
    targets, candidates = targets.to(device), candidates.to(device)

    index = candidates.point_indices[pick].clamp_max(max(num_points - 1, 0))  # (S, K)
    masks = candidates.masks[pick]  # (S, K)
    pixel_feats = F.normalize(pixel_features[targets.flat_pixels[pick]], dim=-1)  # (S, C)
    point_feats = F.normalize(point_features[index], dim=-1)  # (S, K, C)
    similarity = torch.einsum("sc,skc->sk", pixel_feats, point_feats)  # (S, K)
    distances = (2.0 - 2.0 * similarity).clamp_min(0.0)  # (S, K) squared L2

    dist_3d, dist_2d = candidates.dist_3d[pick], candidates.dist_2d[pick]  # (S, K)
    positive_mask = (
        masks & (dist_3d < config.fine_positive_radius_3d) & (dist_2d < config.fine_positive_radius_2d)
    )
    negative_mask = masks & (
        (dist_3d > config.fine_negative_radius_3d) | (dist_2d > config.fine_negative_radius_2d)
    )
    loss = circle_loss(distances, positive_mask, negative_mask, config.fine, columns=False)
    with torch.no_grad():
        anchors = positive_mask.any(dim=1)
        nearest = distances.masked_fill(~masks, float("inf")).argmin(dim=1) if size else pick
        hits = positive_mask[torch.arange(size, device=device), nearest]
        recall = float(hits[anchors].float().mean()) if bool(anchors.any()) else float("nan")
    return FinePatchLossOutput(loss, recall)


__all__ = ["FinePatchLossOutput", "fine_patch_loss"]
