"""Uncertainty-aware Hierarchical Matching Module (UHMM) of B2-3Dnet.

1. Image patch pyramid: the transformer's image tokens on the (h, w) patch grid -> three scales.
2. Uncertainty estimation layer per scale: a diagonal Gaussian per patch (sample in training, mean in eval).
3. Interaction stage: f_p1 attends to scale 1 -> f_p2, f_p2 attends to scale 2 -> f_p3.
4. Score maps: cosine similarity of the concatenated pyramid with f_p1, f_p2, f_p3 -> three initial maps
   -> element-wise max -> final coarse score map.

Ablations (paper Figure 4a): ``use_interaction=False`` is the baseline (2D3D-MATR: one map from f_p1);
``use_uncertainty=False`` uses the pyramid features as they are (no variance, entropy 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from b23d.model.image_pyramid import ImagePatchPyramid
from b23d.model.interaction import InteractionStage
from b23d.model.score_maps import ScoreMaps
from b23d.model.uncertainty import ZERO_ENTROPY_VARIANCE, UncertaintyEstimation


@dataclass
class UHMMOutput:
    """Everything the coarse matcher, the losses and the viewers need. S = 3 scales, K = 3 (or 1)."""

    means: list[
        torch.Tensor
    ]  # S x (1, D, h_s, w_s) per-patch Gaussian means (= pyramid maps if no uncertainty)
    variances: list[torch.Tensor] | None  # S x (1, D, h_s, w_s); None without uncertainty
    variance_maps: list[torch.Tensor] | None  # S x (h_s, w_s) channel-mean variance, for the viewers
    entropies: torch.Tensor  # (S,) per-layer entropy q^(x); zeros without uncertainty
    image_tokens: torch.Tensor  # (T, D) L2-normalised pyramid tokens (sample in training, mean in eval)
    point_feats: list[torch.Tensor]  # K x (M, D) L2-normalised f_p1, f_p2, f_p3
    initial_scores: torch.Tensor  # (K, T, M) initial score maps (cosine similarities)
    scores: torch.Tensor  # (T, M) final score map


class UHMM(nn.Module):
    """Args:
    dim: feature width D (the transformer's hidden width).
    num_heads: heads of the interaction stage's cross-attention.
    use_interaction: False = baseline, a single score map from f_p1.
    use_uncertainty: False = no uncertainty estimation layers.
    reduce: "max_similarity" (paper) or "released_max_distance" (released code), see score_maps.
    variance_kernel, mean_kernel, init_variance: passed to each :class:`UncertaintyEstimation`.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 4,
        use_interaction: bool = True,
        use_uncertainty: bool = True,
        reduce: str = "max_similarity",
        variance_kernel: int = 3,
        mean_kernel: int = 1,
        init_variance: float = ZERO_ENTROPY_VARIANCE,
    ) -> None:
        super().__init__()
        self.use_interaction = use_interaction
        self.use_uncertainty = use_uncertainty
        self.pyramid = ImagePatchPyramid(dim)
        num_scales = self.pyramid.num_scales
        self.uncertainty = (
            nn.ModuleList(
                UncertaintyEstimation(dim, variance_kernel, mean_kernel, init_variance)
                for _ in range(num_scales)
            )
            if use_uncertainty
            else None
        )
        self.interaction = (
            InteractionStage(dim, num_heads, num_steps=num_scales - 1) if use_interaction else None
        )
        self.score_maps = ScoreMaps(reduce)

    def forward(
        self,
        image_tokens: torch.Tensor,
        point_feats: torch.Tensor,
        grid_shape: tuple[int, int] | None = None,
    ) -> UHMMOutput:
        """Coarse score maps between the three-scale image patch pyramid and the point patches.

        Args:
            image_tokens: (1, D, h, w) image patch map, or (h * w, D) row-major tokens with ``grid_shape``.
            point_feats: (M, D) f_p1, the point patch features after the transformer.
            grid_shape: (h, w) of the patch grid; required when ``image_tokens`` is (h * w, D).

        Returns:
            :class:`UHMMOutput`, with T = h w (1 + 1/4 + 1/16) tokens in layout order.
        """
        image_map = self._as_map(image_tokens, grid_shape)  # (1, D, h, w)
        # 1. Three-scale image patch pyramid.
        pyramid = self.pyramid(image_map)  # S x (1, D, h_s, w_s)
        # 2. Uncertainty estimation per scale.
        if self.uncertainty is not None:
            gaussians = [layer(x) for layer, x in zip(self.uncertainty, pyramid, strict=True)]
            means = [g.mean for g in gaussians]
            variances = [g.variance for g in gaussians]
            variance_maps = [v[0].mean(dim=0) for v in variances]  # S x (h_s, w_s)
            entropies = torch.stack([g.entropy for g in gaussians])  # (S,)
            features = [g.features for g in gaussians]
        else:
            means, features, variances, variance_maps = pyramid, pyramid, None, None
            entropies = image_map.new_zeros(len(pyramid))
        tokens = [f[0].flatten(1).T for f in features]  # S x (h_s w_s, D), row-major
        # 3. Interaction stage.
        point_sets = [point_feats]
        if self.interaction is not None:
            point_sets += list(self.interaction(point_feats, tokens))  # f_p2, f_p3: (M, D)
        # 4. Initial and final score maps.
        scores = self.score_maps(torch.cat(tokens), point_sets)  # (K, T, M), (T, M)
        return UHMMOutput(
            means=means,
            variances=variances,
            variance_maps=variance_maps,
            entropies=entropies,
            image_tokens=scores.image_tokens,
            point_feats=scores.point_feats,
            initial_scores=scores.initial,
            scores=scores.final,
        )

    @staticmethod
    def _as_map(image_tokens: torch.Tensor, grid_shape: tuple[int, int] | None) -> torch.Tensor:
        if image_tokens.dim() == 4:
            return image_tokens
        if image_tokens.dim() != 2 or grid_shape is None:
            raise ValueError(
                f"image_tokens: expected (1, D, h, w), or (h * w, D) with grid_shape; "
                f"got {tuple(image_tokens.shape)} and grid_shape={grid_shape}"
            )
        h, w = grid_shape
        if image_tokens.shape[0] != h * w:
            raise ValueError(f"image_tokens: {image_tokens.shape[0]} tokens do not fill the {h}x{w} grid")
        return image_tokens.T.reshape(1, -1, h, w)
