"""Uncertainty-aware Hierarchical Matching Module (UHMM) of B2-3Dnet.

1. Image patch pyramid: the transformer's image tokens on the (h, w) patch grid -> three scales.
2. Uncertainty estimation layer per scale: a diagonal Gaussian per patch (sample in training, mean in eval).
3. Interaction stage: f_p1 attends to scale 1 -> f_p2, f_p2 attends to scale 2 -> f_p3.
4. Score maps: cosine similarity of the concatenated pyramid with f_p1, f_p2, f_p3 -> three initial maps
   -> element-wise max -> final coarse score map.

Ablations (paper Figure 4a): ``use_interaction=False`` is the baseline (2D3D-MATR: one map from f_p1);
``use_uncertainty=False`` uses the pyramid features as they are (no variance, entropy 0).
``uncertainty_scales=(0, 1)`` models uncertainty on the two finest scales only, as the released code does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from b23d.model.container import TensorContainer
from b23d.model.image_pyramid import ImagePatchPyramid
from b23d.model.interaction import InteractionStage
from b23d.model.score_maps import ScoreMapOutput, ScoreMaps
from b23d.model.uncertainty import ZERO_ENTROPY_VARIANCE, UncertaintyEstimation


@dataclass
class UHMMOutput(TensorContainer):
    """Everything the coarse matcher, the losses and the viewers need.

    S = 3 scales; K = 3 point feature sets (1 without interaction); T = sum_s h_s w_s image tokens in
    :class:`b23d.model.image_patches.ImagePatchLayout` order; M point patches (nodes). Per-scale lists hold
    None at scales without an uncertainty estimation layer.
    """

    pyramid: list[torch.Tensor]  # S x (1, D, h_s, w_s) patch pyramid maps, before uncertainty modelling
    # Released variant: (1, D, 1, 1) and (1, 1): one Gaussian per level (b23d.model.released_uhmm).
    means: list[torch.Tensor | None]  # S x (1, D, h_s, w_s) per-patch Gaussian means
    variances: list[torch.Tensor | None]  # S x (1, D, h_s, w_s) per-patch diagonal variances
    variance_maps: list[torch.Tensor | None]  # S x (h_s, w_s) channel-mean variance, for the viewers
    entropies: torch.Tensor  # (S,) per-layer entropy q^(x); 0 at scales without uncertainty
    # (T, D) L2-normalised tokens the score map compares: the uncertainty features (sampled in training,
    # the mean in eval); released variant: the raw pyramid tokens.
    image_tokens: torch.Tensor
    point_feats: list[torch.Tensor]  # K x (M, D) L2-normalised f_p1, f_p2, f_p3 (released RGB-D V2: f_p4)
    initial_scores: torch.Tensor  # (K, T, M) initial score maps (cosine similarities)
    scores: torch.Tensor  # (T, M) final score map (element-wise max of the initial maps)
    # Released variant: the image tokens each interaction call attended to, (n_s, D) per call.
    interaction_tokens: list[torch.Tensor] | None = None
    # (T, M) the map the coarse loss takes where it is not ``scores`` (released RGB-D V2 at test: q1..q3).
    loss_scores: torch.Tensor | None = None

    @property
    def coarse_loss_scores(self) -> torch.Tensor:
        """(T, M) the score map L_coarse is computed on."""
        return self.scores if self.loss_scores is None else self.loss_scores

    @classmethod
    def from_parts(
        cls, pyramid: list[torch.Tensor], gaussians: ScaleGaussians, scores: ScoreMapOutput, **extra: Any
    ) -> UHMMOutput:
        """The output of a UHMM's steps: its pyramid, per-scale Gaussians and score maps (plus ``extra``
        fields)."""
        return cls(
            pyramid=pyramid,
            means=gaussians.means,
            variances=gaussians.variances,
            variance_maps=gaussians.variance_maps,
            entropies=gaussians.entropies,
            image_tokens=scores.image_tokens,
            point_feats=scores.point_feats,
            initial_scores=scores.initial,
            scores=scores.final,
            **extra,
        )


@dataclass
class ScaleGaussians:
    """Each scale's uncertainty layer output, as lists over the S scales (None where a scale has none)."""

    outputs: list[Any]  # S x the layer's output (UncertaintyOutput or the released MapUncertaintyOutput)
    means: list[torch.Tensor | None]  # S x the layer's mean
    variances: list[torch.Tensor | None]  # S x the layer's variance
    variance_maps: list[torch.Tensor | None]  # S x the channel-mean variance (its map's spatial shape)
    entropies: torch.Tensor  # (S,) the layer's entropy; 0 where there is no layer


def estimate_per_scale(layers: nn.ModuleDict, pyramid: Sequence[torch.Tensor]) -> ScaleGaussians:
    """Run the uncertainty layers ``layers`` (keyed by scale) on their (1, D, h_s, w_s) pyramid maps."""
    outputs: list[Any] = [None] * len(pyramid)
    for key, layer in layers.items():
        outputs[int(key)] = layer(pyramid[int(key)])
    zero = pyramid[0].new_zeros(())
    return ScaleGaussians(
        outputs=outputs,
        means=[None if g is None else g.mean for g in outputs],
        variances=[None if g is None else g.variance for g in outputs],
        # (h_s, w_s); (1, 1) for one Gaussian per level
        variance_maps=[None if g is None else g.variance[0].mean(dim=0) for g in outputs],
        entropies=torch.stack([zero if g is None else g.entropy for g in outputs]),
    )


class UHMM(nn.Module):
    """Uncertainty-aware Hierarchical Matching Module.

    Args:
        dim: feature width D (the transformer's hidden width).
        num_heads: heads of the interaction stage's cross-attention.
        use_interaction: False = baseline, a single score map from f_p1.
        use_uncertainty: False = no uncertainty estimation layer at any scale.
        uncertainty_scales: scales that get an uncertainty estimation layer (paper: all).
        reduce: "max_similarity" (paper) or "min_similarity" (released code), see :mod:`score_maps`.
        mean_mode, mean_kernel, variance_kernel, init_variance, variance_eps, entropy_with_e:
            passed to each :class:`b23d.model.uncertainty.UncertaintyEstimation`; ``mean_mode="global"``
            is refused here (its features are what the score map compares: one row per scale).
        norm_groups: unused; the patch pyramid follows the reference GroupNorm rule (b23d.model.norm).
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 4,
        use_interaction: bool = True,
        use_uncertainty: bool = True,
        uncertainty_scales: Sequence[int] = (0, 1, 2),
        reduce: str = "max_similarity",
        mean_mode: str = "patch",
        mean_kernel: int = 1,
        variance_kernel: int = 3,
        init_variance: float = ZERO_ENTROPY_VARIANCE,
        variance_eps: float = 1e-6,
        entropy_with_e: bool = True,
        norm_groups: int = 32,
    ) -> None:
        super().__init__()
        if mean_mode == "global" and use_uncertainty:
            raise ValueError(
                "mean_mode='global' in the paper reading puts one vector per scale into the score map: every "
                "level-0 / level-1 row would be the scale's mean (1 distinct row of 768 / 192); the released "
                "code, where the global mean comes from, builds its score map from the raw pyramid tokens "
                "(b23d.model.released_uhmm)"
            )
        self.pyramid = ImagePatchPyramid(dim)
        num_scales = self.pyramid.num_scales
        bad = [s for s in uncertainty_scales if not 0 <= s < num_scales]
        if bad:
            raise ValueError(f"uncertainty_scales: {bad} outside 0..{num_scales - 1}")
        scales = sorted(set(uncertainty_scales)) if use_uncertainty else []
        self.uncertainty = nn.ModuleDict(
            {
                str(s): UncertaintyEstimation(
                    dim, variance_kernel, mean_mode, mean_kernel, init_variance, variance_eps, entropy_with_e
                )
                for s in scales
            }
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
            :class:`UHMMOutput`.
        """
        image_map = as_token_map(image_tokens, grid_shape)  # (1, D, h, w)
        # 1. Three-scale image patch pyramid.
        pyramid = self.pyramid(image_map)  # S x (1, D, h_s, w_s)
        # 2. Uncertainty estimation per scale.
        gaussians = estimate_per_scale(self.uncertainty, pyramid)
        features = [p if g is None else g.features for p, g in zip(pyramid, gaussians.outputs, strict=True)]
        tokens = [f[0].flatten(1).T for f in features]  # S x (h_s w_s, D), row-major
        # 3. Interaction stage.
        point_sets = [point_feats]  # f_p1: (M, D)
        if self.interaction is not None:
            point_sets += self.interaction(point_feats, tokens)  # f_p2, f_p3: (M, D)
        # 4. Initial and final score maps.
        scores = self.score_maps(torch.cat(tokens), point_sets)  # (K, T, M), (T, M)
        return UHMMOutput.from_parts(pyramid, gaussians, scores)


def as_token_map(image_tokens: torch.Tensor, grid_shape: tuple[int, int] | None) -> torch.Tensor:
    """(1, D, h, w) as it is, or (h * w, D) row-major tokens on the (h, w) ``grid_shape`` -> (1, D, h, w)."""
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
