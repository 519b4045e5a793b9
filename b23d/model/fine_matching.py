"""Fine (pixel-point) matching inside the matched patch pairs, then duplicate removal (psi_f).

As 2D3D-MATR does it (docs/REFERENCE.md): an image patch is represented by its stride-2 pixels
(:meth:`b23d.model.image_patches.ImagePatchLayout.token_pixels`, so patches of different scales hold
different pixel counts and are matched scale by scale), a point patch by its point-to-node members. The
score of a pixel and a point is ``0.5 (1 + cos)`` of their L2-normalised fine features; a pair is kept
when each is among the other's ``k`` best (mutual top-k) and its score is strictly above the threshold.
The same pair found through several coarse matches is kept once, and the result is sorted by
(pixel index, point index), the reference's order, which also fixes the input order of RANSAC.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from b23d.config import MatchingConfig
from b23d.model.coarse_matching import mutual_topk_mask
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.outputs import CoarseMatches, FineMatches
from b23d.precision import full_precision


def unique_pairs(keys: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """Indices keeping one entry per distinct ``keys`` value (the highest-scoring one, first on ties),
    ordered by increasing key."""
    if keys.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=keys.device)
    order = torch.argsort(scores, descending=True, stable=True)
    unique, inverse = torch.unique(keys[order], return_inverse=True)  # unique is sorted
    position = torch.arange(len(order), device=keys.device)
    first = torch.full((len(unique),), len(order), dtype=torch.long, device=keys.device)
    first = first.scatter_reduce(0, inverse, position, reduce="amin")  # best-ranked entry per key
    return order[first]


class FineMatching(nn.Module):
    """Mutual top-k pixel-point pairs inside each coarse match, scale by scale, deduplicated."""

    def __init__(self, config: MatchingConfig, layout: ImagePatchLayout, chunk_size: int = 256) -> None:
        super().__init__()
        self.topk = config.fine_topk
        self.threshold = config.fine_min_similarity  # on 0.5 (1 + cos), strict
        self.width = layout.width
        self.num_scales = layout.num_scales
        self.chunk_size = chunk_size  # coarse matches per batched block, bounds memory
        self.token_offsets = layout.offsets
        for s in range(layout.num_scales):
            pixels = torch.from_numpy(layout.token_pixels(s))
            self.register_buffer(f"token_pixels_{s}", pixels, persistent=False)  # (T_s, n_s)

    def token_pixels(self, scale: int) -> torch.Tensor:
        """(T_s, n_s) flat pixel indices of the tokens of ``scale``."""
        return getattr(self, f"token_pixels_{scale}")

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
            FineMatches, one per distinct (pixel, point), sorted by (pixel index, point index); ``scores``
            are the plain cosine similarities.
        """
        num_points = point_fine.shape[0]
        if len(coarse) == 0:
            return FineMatches.empty(point_fine.device)
        # fp32 whatever autocast did upstream: the threshold and the top-k decide on these cosines.
        image_flat = image_fine[0].flatten(1).float()  # (C, H*W)
        point_unit = F.normalize(point_fine.float(), dim=-1)  # (N0, C)
        with full_precision(point_fine.device):
            found = self._match(coarse, image_flat, point_unit, knn_indices, knn_masks)
        if not found:
            return FineMatches.empty(point_fine.device)
        pixel_flat, point_index, scores, coarse_index = (
            torch.cat(parts) for parts in zip(*found, strict=True)
        )
        keep = unique_pairs(pixel_flat * num_points + point_index, scores)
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

    def _match(
        self,
        coarse: CoarseMatches,
        image_flat: torch.Tensor,
        point_unit: torch.Tensor,
        knn_indices: torch.Tensor,
        knn_masks: torch.Tensor,
    ) -> list[tuple[torch.Tensor, ...]]:
        """Per scale and chunk: (pixel index, point index, cosine, coarse index) of the kept pairs."""
        num_points = point_unit.shape[0]
        found = []
        for scale in range(self.num_scales):
            at_scale = torch.nonzero(coarse.scales == scale, as_tuple=True)[0]  # in coarse-match order
            table = self.token_pixels(scale)
            for start in range(0, len(at_scale), self.chunk_size):
                match = at_scale[start : start + self.chunk_size]  # (k,)
                nodes = coarse.node_indices[match]
                pixel_idx = table[coarse.image_indices[match] - self.token_offsets[scale]]  # (k, n_s)
                point_idx = knn_indices[nodes]  # (k, Kp)
                masks = knn_masks[nodes]  # (k, Kp)
                # Normalising only the gathered pixels is cheaper than the whole map; same values.
                pixel_unit = F.normalize(image_flat[:, pixel_idx].permute(1, 2, 0), dim=-1)  # (k, n_s, C)
                point_feats = point_unit[point_idx.clamp_max(num_points - 1)]  # (k, Kp, C)
                cosine = torch.bmm(pixel_unit, point_feats.transpose(1, 2))  # (k, n_s, Kp)
                # Padding columns are zero features in the reference (score 0.5): below any threshold
                # >= 0.5, so masking them out selects the same pairs.
                cosine.masked_fill_(~masks[:, None, :], float("-inf"))
                score = 0.5 * (1.0 + cosine)
                keep = mutual_topk_mask(score, self.topk, self.topk) & (score > self.threshold)
                b, row, col = torch.nonzero(keep, as_tuple=True)
                found.append((pixel_idx[b, row], point_idx[b, col], cosine[b, row, col], match[b]))
        return found


__all__ = ["FineMatching", "unique_pairs"]
