"""L_fine: the circle loss on sampled ground-truth pixel-point correspondences (2D3D-MATR's recipe).

Up to 256 correspondences are drawn at random; among them every (pixel a, point b) is positive when the
pixel's back-projection lies within 3.75 cm of the point AND the point projects within 8 px of the pixel,
negative when the 3D distance exceeds 0.1 m OR the 2D distance exceeds 12 px. Distances are squared L2 of
the L2-normalised fine features (0..4). The margins (0.1 / 1.4, log-scale 24) are 2D3D-MATR's fine-loss
configuration.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from b23d.config import LossConfig
from b23d.losses.circle_loss import circle_loss
from b23d.losses.targets import FineTargets


@dataclass
class FineLossOutput:
    loss: torch.Tensor  # () scalar
    num_sampled: int  # correspondences drawn (<= fine_num_correspondences)
    num_positives: int  # positive (pixel, point) pairs among them, the diagonal included
    recall: float  # share of sampled pixels whose nearest point in feature space is a positive (nan: none)
    sampled: torch.Tensor  # (S,) int64 the sampled correspondences, indices into the targets


def flat_pixel_features(image_features: torch.Tensor) -> torch.Tensor:
    """(H*W, C) row-major pixel features from (1, C, H, W), (C, H, W) or (H*W, C)."""
    if image_features.ndim == 4:
        if image_features.shape[0] != 1:
            raise ValueError(f"fine_loss: expected one image, got features {tuple(image_features.shape)}")
        image_features = image_features[0]
    if image_features.ndim == 3:
        return image_features.flatten(1).T
    if image_features.ndim == 2:
        return image_features
    raise ValueError(
        "fine_loss: image features must be (1, C, H, W), (C, H, W) or (H*W, C), "
        f"got {tuple(image_features.shape)}"
    )


def fine_loss(
    image_features: torch.Tensor,
    point_features: torch.Tensor,
    targets: FineTargets,
    config: LossConfig,
    *,
    generator: torch.Generator | None = None,
    reference_padding: bool = False,
) -> FineLossOutput:
    """Circle loss of fine features on sampled ground-truth correspondences.

    Args:
        image_features: (1, C, H, W) full-resolution image features (or (C, H, W) / (H*W, C)).
        point_features: (N, C) features of the points ``targets.point_indices`` index.
        targets: ground-truth correspondences of the pair.
        config: sample size, radii and the fine circle-loss settings.
        generator: CPU generator for the sampling (default: torch's global one).
        reference_padding: see :func:`b23d.losses.circle_loss.circle_loss`.
    """
    pixel_features = flat_pixel_features(image_features)  # (H*W, C)
    if pixel_features.shape[1] != point_features.shape[1]:
        raise ValueError(
            f"fine_loss: image features have {pixel_features.shape[1]} channels, "
            f"point features {point_features.shape[1]}"
        )
    device = point_features.device
    count = len(targets)
    if count > config.fine_num_correspondences:
        pick = torch.randperm(count, generator=generator)[: config.fine_num_correspondences].to(device)
    else:
        pick = torch.arange(count, device=device)
    targets = targets.to(device)

    # 1. Features of the sampled pixels and points, unit-normalised.
    pixel_feats = F.normalize(pixel_features[targets.flat_pixels[pick]], dim=1)  # (S, C)
    point_feats = F.normalize(point_features[targets.point_indices[pick]], dim=1)  # (S, C)
    distances = (2.0 - 2.0 * pixel_feats @ point_feats.T).clamp_min(0.0)  # (S, S) squared L2

    # 2. Positive / negative pairs among the sample from their 3D and 2D distances.
    dist_3d = torch.cdist(targets.pixel_points[pick], targets.point_points[pick])  # (S, S)
    dist_2d = torch.cdist(targets.pixels[pick].float(), targets.point_pixels[pick])  # (S, S)
    positive_mask = (dist_3d < config.fine_positive_radius_3d) & (dist_2d < config.fine_positive_radius_2d)
    negative_mask = (dist_3d > config.fine_negative_radius_3d) | (dist_2d > config.fine_negative_radius_2d)

    loss = circle_loss(
        distances, positive_mask, negative_mask, config.fine, reference_padding=reference_padding
    )
    with torch.no_grad():
        anchors = positive_mask.any(dim=1)
        nearest = distances.argmin(dim=1) if len(pick) else pick
        hits = positive_mask[torch.arange(len(pick), device=device), nearest]
        recall = float(hits[anchors].float().mean()) if bool(anchors.any()) else float("nan")
    return FineLossOutput(loss, len(pick), int(positive_mask.sum()), recall, pick)


__all__ = ["FineLossOutput", "fine_loss", "flat_pixel_features"]
