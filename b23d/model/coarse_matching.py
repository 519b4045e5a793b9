"""Coarse (patch-level) matching: mutual top-k on the final score map (the paper's psi_c).

As 2D3D-MATR does it (docs/REFERENCE.md): the distance of an image token and a point node is
``sqrt(max(2 - 2 cos, 0) + 1e-8)``; masked tokens and nodes are removed; a pair is a candidate when each
is among the other's ``k`` nearest (mutual top-k). If at least ``min(min_matches, #candidates)``
candidates lie within ``max_distance``, all of those are kept, in row-major (token, node) order;
otherwise the ``min(min_matches, #candidates)`` nearest are kept, nearest first. So a pair with a poor
score map still reaches PnP with enough patches.
"""

from __future__ import annotations

import torch
from torch import nn

from b23d.config import MatchingConfig
from b23d.model.outputs import CoarseMatches
from b23d.model.score_maps import patch_distances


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
    """Mutual top-k image-token / point-node pairs, kept by distance threshold or rank."""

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
            token_masks: (T,) bool usable image tokens (with depth); all when None.

        Returns:
            CoarseMatches in the reference's order (see the module docstring).
        """
        device = scores.device
        tokens = torch.arange(scores.shape[0], device=device)
        if token_masks is not None:
            tokens = tokens[token_masks]
        nodes = torch.nonzero(node_masks, as_tuple=True)[0]
        # 1. Distances between the usable tokens and nodes; negated so that top-k picks the nearest.
        distances = patch_distances(scores[tokens][:, nodes].float())  # (T', M')
        if distances.numel() == 0:
            return CoarseMatches.empty(device)
        rows, cols = torch.nonzero(mutual_topk_mask(-distances, self.topk, self.topk), as_tuple=True)
        candidate = distances[rows, cols]  # (K',) row-major order
        # 2. Threshold, or the nearest min_matches when too few pass it.
        wanted = min(self.min_matches, len(candidate))
        within = candidate <= self.max_distance
        if int(within.sum()) < wanted:
            keep = candidate.topk(wanted, largest=False).indices  # nearest first
        else:
            keep = torch.nonzero(within, as_tuple=True)[0]
        token_idx, node_idx = tokens[rows[keep]], nodes[cols[keep]]
        return CoarseMatches(
            image_indices=token_idx,
            node_indices=node_idx,
            scores=scores[token_idx, node_idx],
            scales=token_scales[token_idx],
        )
