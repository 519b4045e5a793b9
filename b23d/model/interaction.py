"""Interaction stage of the UHMM: point patches successively attend to the image pyramid's scales.

``f_p1`` (point patch features after the transformer) cross-attends to the scale-1 image patches
(``Q = f_p1 W_q``, ``K = f_i1u W_k``, ``V = f_i1u W_v``, ``softmax(Q K^T / sqrt(d_k))``), and a shallow MLP
gives ``f_p2``; ``f_p2`` attends to scale 2 the same way and gives ``f_p3``. Each step is a post-norm
residual cross-attention layer plus a residual 2x MLP (the standard transformer layer: the residuals keep
``f_p2`` / ``f_p3`` close to ``f_p1`` so their score maps stay comparable). ``num_heads=1`` is the
paper's formula literally; more heads split ``d_k``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from b23d.model.transformer import TransformerLayer


class InteractionStage(nn.Module):
    """``num_steps`` cross-attention steps: f_p1 -> f_p2 -> f_p3 (one step per image scale used)."""

    def __init__(self, dim: int, num_heads: int = 4, num_steps: int = 2, ffn_ratio: int = 2) -> None:
        super().__init__()
        self.steps = nn.ModuleList(TransformerLayer(dim, num_heads, ffn_ratio) for _ in range(num_steps))

    def forward(self, f_p1: torch.Tensor, image_tokens: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """Update point patch features with image context, scale by scale.

        Args:
            f_p1: (M, D) point patch features.
            image_tokens: per-scale image patch tokens [(N_0, D), (N_1, D), ...] (uncertainty features);
                step ``s`` attends to ``image_tokens[s]``, extra scales are ignored.

        Returns:
            (f_p2, f_p3, ...): ``num_steps`` tensors (M, D).
        """
        if len(image_tokens) < len(self.steps):
            raise ValueError(f"image_tokens: need {len(self.steps)} scales, got {len(image_tokens)}")
        outputs, f_p = [], f_p1
        for step, tokens in zip(self.steps, image_tokens, strict=False):
            f_p = step(f_p, tokens)  # (M, D)
            outputs.append(f_p)
        return tuple(outputs)
