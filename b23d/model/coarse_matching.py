"""Coarse (patch-level) matching: mutual top-k on the final score map (the paper's psi_c)."""

from __future__ import annotations

import torch
from torch import nn

from b23d.config import MatchingConfig
from b23d.model.outputs import CoarseMatches


def mutual_topk_mask(scores: torch.Tensor, k_rows: int, k_cols: int) -> torch.Tensor:
    """(..., R, C) bool: entries in the top ``k_rows`` of their row and the top ``k_cols`` of their column.

    Works on a batch of matrices (leading dimensions). ``-inf`` entries are never selected, even when a
    row or column has fewer finite entries than k.
    """
    rows, cols = scores.shape[-2:]
    row_top = torch.zeros_like(scores, dtype=torch.bool)
    row_top.scatter_(-1, scores.topk(min(k_rows, cols), dim=-1).indices, True)
    col_top = torch.zeros_like(scores, dtype=torch.bool)
    col_top.scatter_(-2, scores.topk(min(k_cols, rows), dim=-2).indices, True)
    return row_top & col_top & torch.isfinite(scores)


class CoarseMatching(nn.Module):
    """Mutual top-k image-patch / point-node pairs, kept by distance threshold or rank.

    Distance is ``sqrt(2 - 2 cos)`` (the L2 distance of unit vectors). Of the mutual candidates, those
    with distance ``<= max_distance`` are kept, and the best ``min_matches`` are kept regardless, so a
    pair with a poor score map still gets enough patches for PnP.
    """

    def __init__(self, config: MatchingConfig) -> None:
        super().__init__()
        self.topk = config.coarse_topk
        self.max_distance = config.coarse_max_distance
        self.min_matches = config.coarse_min_matches

    @torch.no_grad()
    def forward(
        self,
        scores: torch.Tensor,
        token_scales: torch.Tensor,
        node_masks: torch.Tensor,
        token_masks: torch.Tensor | None = None,
    ) -> CoarseMatches:
        """Select patch matches.

        Args:
            scores: (T, M) cosine similarity of image tokens (all scales) and point nodes.
            token_scales: (T,) int64 scale of each image token.
            node_masks: (M,) bool, nodes with enough points.
            token_masks: (T,) bool usable image tokens; all when None.

        Returns:
            CoarseMatches sorted by decreasing score.
        """
        valid = node_masks[None, :].expand_as(scores)  # (T, M)
        if token_masks is not None:
            valid = valid & token_masks[:, None]
        masked = scores.masked_fill(~valid, float("-inf"))  # (T, M)
        token_idx, node_idx = torch.nonzero(mutual_topk_mask(masked, self.topk, self.topk), as_tuple=True)
        candidate_scores = scores[token_idx, node_idx]  # (K',)
        order = torch.argsort(candidate_scores, descending=True, stable=True)
        token_idx, node_idx, candidate_scores = token_idx[order], node_idx[order], candidate_scores[order]
        distances = torch.sqrt((2.0 - 2.0 * candidate_scores).clamp_min(0.0))
        rank = torch.arange(len(order), device=scores.device)
        keep = (distances <= self.max_distance) | (rank < self.min_matches)  # (K',)
        token_idx = token_idx[keep]
        return CoarseMatches(
            image_indices=token_idx,
            node_indices=node_idx[keep],
            scores=candidate_scores[keep],
            scales=token_scales[token_idx],
        )
