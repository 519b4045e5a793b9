"""Initial score maps (cosine similarity of the image pyramid with f_p1, f_p2, f_p3) and their reduction.

Rows are the image tokens of all scales (the :class:`b23d.model.image_patches.ImagePatchLayout` order),
columns the point patches (nodes). The paper's final map is the element-wise **max of similarities**;
``reduce="min_similarity"`` reproduces the released code, which takes the max of the distances
``sqrt(2 - 2 cos)``, i.e. the minimum similarity (docs/DESIGN.md section 4).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from b23d.model.container import TensorContainer
from b23d.precision import full_precision

REDUCTIONS = ("max_similarity", "min_similarity")


def patch_distances(similarity: torch.Tensor) -> torch.Tensor:
    """The reference's matching distance ``sqrt(max(2 - 2 cos, 0) + 1e-8)`` of unit features."""
    return torch.sqrt((2.0 - 2.0 * similarity).clamp_min(0.0) + 1e-8)


def reduce_maps(initial: torch.Tensor, reduce: str) -> torch.Tensor:
    """(K, T, M) initial maps -> (T, M) final map: their element-wise max (``"max_similarity"``) or min."""
    if reduce not in REDUCTIONS:
        raise ValueError(f"reduce: expected one of {REDUCTIONS}, got {reduce!r}")
    return initial.amax(dim=0) if reduce == "max_similarity" else initial.amin(dim=0)


@dataclass
class ScoreMapOutput(TensorContainer):
    image_tokens: torch.Tensor  # (T, D) L2-normalised image pyramid tokens, all scales
    point_feats: list[torch.Tensor]  # K x (M, D) L2-normalised point features (f_p1, f_p2, f_p3)
    initial: torch.Tensor  # (K, T, M) cosine similarities, one map per point feature set
    final: torch.Tensor  # (T, M) element-wise reduction of ``initial``


class ScoreMaps(nn.Module):
    """Cosine-similarity score maps and their element-wise reduction (no parameters)."""

    def __init__(self, reduce: str = "max_similarity") -> None:
        super().__init__()
        if reduce not in REDUCTIONS:
            raise ValueError(f"reduce: expected one of {REDUCTIONS}, got {reduce!r}")
        self.reduce = reduce

    def forward(self, image_tokens: torch.Tensor, point_feats: Sequence[torch.Tensor]) -> ScoreMapOutput:
        """Score every image token against every point patch.

        Args:
            image_tokens: (T, D) image pyramid tokens of all scales, concatenated.
            point_feats: K >= 1 point feature sets (M, D), e.g. (f_p1, f_p2, f_p3).

        Returns:
            :class:`ScoreMapOutput`; with K = 1 ``final`` is the single initial map.
        """
        if len(point_feats) == 0:
            raise ValueError("point_feats: need at least one point feature set")
        # In fp32 under autocast: bf16 resolves cosines near 1 to ~0.004, coarser than the matching needs.
        with full_precision(image_tokens.device):
            image = F.normalize(image_tokens.float(), dim=-1)  # (T, D)
            points = [F.normalize(f.float(), dim=-1) for f in point_feats]  # K x (M, D)
            initial = torch.stack([image @ p.T for p in points])  # (K, T, M)
        final = reduce_maps(initial, self.reduce)  # (T, M); "min_similarity" = max of sqrt(2 - 2 s)
        return ScoreMapOutput(image, points, initial, final)
