"""Fine (pixel-point) matching inside the matched patch pairs, then duplicate removal (psi_f).

Every image patch is represented by the same ``P x P`` pixels (``P = patch_size``): a scale-``s`` patch
is ``P * 2^s`` pixels wide, so it is sampled on a stride-``2^s`` grid, taking the pixel at offset
``2^s // 2`` of each stride cell (scale 0: every pixel). This keeps one dense (K, P^2, points) block for
all matches regardless of scale, and costs large patches nothing in spirit: their fine features are at
full resolution, only the candidate pixels are thinned. Mutual top-k keeps a pixel-point pair when the
point is among the pixel's k most similar points and the pixel's similarity is at least the point's
k-th best (so exact ties, e.g. identical features at the image border, may keep a few more).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from b23d.config import MatchingConfig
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
        image_flat = image_fine[0].flatten(1)  # (C, H*W)
        found = []
        for start in range(0, len(coarse), self.chunk_size):
            chunk = slice(start, start + self.chunk_size)
            nodes = coarse.node_indices[chunk]  # (k,)
            pixel_idx = self.token_pixels[coarse.image_indices[chunk]]  # (k, P^2)
            point_idx = knn_indices[nodes]  # (k, Kp)
            # Normalising only the gathered features is cheaper than the whole image.
            pixel_feats = F.normalize(image_flat[:, pixel_idx].permute(1, 2, 0), dim=-1)  # (k, P^2, C)
            point_feats = F.normalize(point_fine[point_idx.clamp_max(num_points - 1)], dim=-1)  # (k, Kp, C)
            similarity = torch.bmm(pixel_feats, point_feats.transpose(1, 2))  # (k, P^2, Kp)
            similarity.masked_fill_(~knn_masks[nodes][:, None, :], float("-inf"))
            # Mutual top-k without full-size masks: each pixel's k best points, kept when the pixel is
            # also among that point's k best pixels (at least its k-th best similarity).
            row_scores, row_slots = similarity.topk(min(self.topk, similarity.shape[2]), dim=2)  # (k, P^2, t)
            col_kth = similarity.topk(min(self.topk, similarity.shape[1]), dim=1).values[:, -1]  # (k, Kp)
            col_needed = col_kth.gather(1, row_slots.flatten(1)).view_as(row_scores)  # (k, P^2, t)
            mutual = (row_scores >= col_needed) & (row_scores >= self.min_similarity)
            match, pixel_slot, rank = torch.nonzero(mutual, as_tuple=True)  # (f,) each
            point_slot = row_slots[match, pixel_slot, rank]
            found.append(
                (
                    pixel_idx[match, pixel_slot],
                    point_idx[match, point_slot],
                    row_scores[match, pixel_slot, rank],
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
