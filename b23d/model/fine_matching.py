"""Fine (pixel-point) matching inside the matched patch pairs, then duplicate removal (psi_f).

Every image patch is represented by the same ``P x P`` pixels (``P = patch_size``): a scale-``s`` patch
is ``P * 2^s`` pixels wide, so it is sampled on a stride-``2^s`` grid, taking the pixel at offset
``2^s // 2`` of each stride cell (scale 0: every pixel). This keeps one dense (K, P^2, points) block for
all matches regardless of scale, and costs large patches nothing in spirit: their fine features are at
full resolution, only the candidate pixels are thinned.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from b23d.config import MatchingConfig
from b23d.model.coarse_matching import mutual_topk_mask
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.outputs import CoarseMatches, FineMatches


def sampled_token_pixels(layout: ImagePatchLayout) -> torch.Tensor:
    """(T, P^2) int64 flat pixel indices (``v * W + u``) that represent each image token."""
    side = layout.patch_size
    grid = torch.arange(side)
    rows = []
    for s in range(layout.num_scales):
        stride = 2**s
        offsets = grid * stride + stride // 2  # (P,) sample offsets inside the patch
        dv, du = torch.meshgrid(offsets, offsets, indexing="ij")
        boxes = torch.from_numpy(layout.token_boxes[layout.offsets[s] : layout.offsets[s + 1]])
        u = boxes[:, 0, None] + du.reshape(1, -1)  # (T_s, P^2)
        v = boxes[:, 1, None] + dv.reshape(1, -1)
        rows.append(v * layout.width + u)
    return torch.cat(rows)


def unique_pairs(keys: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """Indices keeping one entry per distinct ``keys`` value: the highest-scoring one (first on ties)."""
    if keys.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=keys.device)
    order = torch.argsort(scores, descending=True, stable=True)
    unique, inverse = torch.unique(keys[order], return_inverse=True)
    position = torch.arange(len(order), device=keys.device)
    first = torch.full((len(unique),), len(order), dtype=torch.long, device=keys.device)
    first = first.scatter_reduce(0, inverse, position, reduce="amin")  # best-ranked entry per key
    return order[first.sort().values]  # by decreasing score


class FineMatching(nn.Module):
    """Mutual top-k pixel-point pairs by cosine similarity inside each coarse match, deduplicated."""

    def __init__(self, config: MatchingConfig, layout: ImagePatchLayout, chunk_size: int = 256) -> None:
        super().__init__()
        self.topk = config.fine_topk
        self.min_similarity = config.fine_min_similarity
        self.width = layout.width
        self.chunk_size = chunk_size  # coarse matches per batched block, bounds memory
        self.register_buffer("token_pixels", sampled_token_pixels(layout), persistent=False)

    @torch.no_grad()
    def forward(
        self,
        coarse: CoarseMatches,
        image_fine: torch.Tensor,
        point_fine: torch.Tensor,
        points: torch.Tensor,
        knn_indices: torch.Tensor,
        knn_masks: torch.Tensor,
    ) -> FineMatches:
        """Match pixels to points inside the coarse matches.

        Args:
            coarse: K patch matches (image token, node).
            image_fine: (1, C, H, W) full-resolution image features.
            point_fine: (N0, C) level-0 point features.
            points: (N0, 3) level-0 points, cloud frame.
            knn_indices: (M, Kp) int64 points of each node, padded with N0.
            knn_masks: (M, Kp) bool, True for real points.

        Returns:
            FineMatches sorted by decreasing similarity, one per distinct (pixel, point).
        """
        device = point_fine.device
        num_points = point_fine.shape[0]
        if len(coarse) == 0:
            return FineMatches.empty(device)
        pixel_feats = F.normalize(image_fine[0].flatten(1).T, dim=1)  # (H*W, C)
        point_feats = F.normalize(point_fine, dim=1)
        point_feats = torch.cat([point_feats, point_feats.new_zeros(1, point_feats.shape[1])])  # (N0+1, C)
        found = []
        for start in range(0, len(coarse), self.chunk_size):
            chunk = slice(start, start + self.chunk_size)
            pixel_idx = self.token_pixels[coarse.image_indices[chunk]]  # (k, P^2)
            point_idx = knn_indices[coarse.node_indices[chunk]]  # (k, Kp)
            point_mask = knn_masks[coarse.node_indices[chunk]]  # (k, Kp)
            similarity = pixel_feats[pixel_idx] @ point_feats[point_idx].transpose(1, 2)  # (k, P^2, Kp)
            masked = similarity.masked_fill(~point_mask[:, None, :], float("-inf"))
            mutual = mutual_topk_mask(masked, self.topk, self.topk) & (masked >= self.min_similarity)
            match, pixel_slot, point_slot = torch.nonzero(mutual, as_tuple=True)  # (f,) each
            found.append(
                (
                    pixel_idx[match, pixel_slot],
                    point_idx[match, point_slot],
                    similarity[match, pixel_slot, point_slot],
                    match + start,
                )
            )
        pixel_flat, point_index, scores, coarse_index = (
            torch.cat(parts) for parts in zip(*found, strict=True)
        )
        keep = unique_pairs(pixel_flat * (num_points + 1) + point_index, scores)
        pixel_flat, point_index, coarse_index = pixel_flat[keep], point_index[keep], coarse_index[keep]
        pixels = torch.stack([pixel_flat % self.width, pixel_flat // self.width], dim=1)  # (F, 2) (u, v)
        return FineMatches(
            pixels=pixels.to(points.dtype),
            points=points[point_index],
            point_indices=point_index,
            scores=scores[keep],
            coarse_indices=coarse_index,
            scales=coarse.scales[coarse_index],
        )


__all__ = ["FineMatching", "sampled_token_pixels", "unique_pairs"]
