"""The released code's UHMM (variant ``"released"``): what Czx-ustc/B23Dnet@034054b computes, in its order.

1. Image patch pyramid: 2D3D-MATR's, as in the paper variant (:class:`ImagePatchPyramid`).
2. Uncertainty, levels 0 and 1: one Gaussian per level (:class:`MapUncertainty`: the global mean and a
   map-sized variance convolution), sampled into one token per patch; the tokens feed step 3 only.
3. Interaction: one shared module (:class:`SharedCrossInteraction`) called per level with the same
   weights: ``q2 = f(level-0 tokens, q1)``, ``q3 = f(level-1 tokens, q2)``; with ``level2_interaction``
   (RGB-D V2 folder) also ``q4 = f(raw level-2 tokens, q3)`` in eval mode.
4. Score maps between the **raw** pyramid tokens and q1..q3 (q1..q4), reduced element-wise (the released
   code: the max of the distances, ``reduce="min_similarity"``). The coarse loss takes q1..q3 only
   (:attr:`UHMMOutput.loss_scores` when q4 was added).

Ablations: without ``use_uncertainty`` the interaction attends to the raw level-0 / level-1 tokens; without
``use_interaction`` (BL) only q1 is scored. The output is the paper variant's :class:`UHMMOutput`; its
means / variances are (1, D, 1, 1) and its variance maps (1, 1): one value per level.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import torch
from torch import nn

from b23d.model.image_pyramid import ImagePatchPyramid
from b23d.model.released_interaction import SharedCrossInteraction
from b23d.model.released_uncertainty import MapUncertainty, ReleasedDraws
from b23d.model.score_maps import ScoreMaps, reduce_maps
from b23d.model.uhmm import UHMMOutput, as_token_map, estimate_per_scale

RELEASED_SCALES = (0, 1)  # the levels the released code models uncertainty on


class ReleasedUHMM(nn.Module):
    """UHMM as the released code builds it.

    Args:
        dim: feature width D (the transformer's hidden width).
        grid_shapes: (h_s, w_s) of the three pyramid levels (the variance convolutions' kernels).
        interaction: keyword arguments of the shared :class:`SharedCrossInteraction` (the released code
            builds it from the fusion transformer's config: input widths, heads, blocks, ...).
        use_interaction, use_uncertainty: the ablation switches.
        variance_activation, variance_eps, sample_at_eval: of each :class:`MapUncertainty`.
        level2_interaction: the RGB-D V2 folder's fourth call on the raw level-2 tokens, at test.
        reduce: element-wise reduction of the score maps (released: "min_similarity").
    """

    def __init__(
        self,
        dim: int,
        grid_shapes: Sequence[tuple[int, int]],
        interaction: dict,
        *,
        use_interaction: bool = True,
        use_uncertainty: bool = True,
        variance_activation: str = "softplus",
        variance_eps: float = 1e-6,
        sample_at_eval: bool = False,
        level2_interaction: bool = False,
        reduce: str = "min_similarity",
    ) -> None:
        super().__init__()
        self.pyramid = ImagePatchPyramid(dim)
        if len(grid_shapes) != self.pyramid.num_scales:
            raise ValueError(f"grid_shapes: need {self.pyramid.num_scales} levels, got {len(grid_shapes)}")
        self.uncertainty = nn.ModuleDict(
            {
                str(s): MapUncertainty(dim, grid_shapes[s], variance_activation, variance_eps, sample_at_eval)
                for s in (RELEASED_SCALES if use_uncertainty else ())
            }
        )
        self.interaction = SharedCrossInteraction(hidden_dim=dim, **interaction) if use_interaction else None
        self.level2_interaction = level2_interaction
        self.score_maps = ScoreMaps(reduce)

    @contextlib.contextmanager
    def injected(self, draws: Sequence[ReleasedDraws]) -> Iterator[None]:
        """Within the block, every forward uses ``draws`` (one per uncertainty level, in level order)
        instead of torch's generator (:meth:`MapUncertainty.inject`)."""
        layers = list(self.uncertainty.values())
        if len(draws) != len(layers):
            raise ValueError(f"draws: need one per uncertainty level ({len(layers)}), got {len(draws)}")
        try:
            for layer, draw in zip(layers, draws, strict=True):
                layer.inject(draw)
            yield
        finally:
            for layer in layers:
                layer.inject(None)

    def forward(
        self,
        image_tokens: torch.Tensor,
        point_feats: torch.Tensor,
        grid_shape: tuple[int, int] | None = None,
    ) -> UHMMOutput:
        """Coarse score maps of the raw pyramid against q1..q3 (q1..q4).

        Args:
            image_tokens: (1, D, h, w) image patch map, or (h * w, D) row-major tokens with ``grid_shape``.
            point_feats: (M, D) q1, the point node features after the transformer (not normalised).
            grid_shape: (h, w) of the patch grid; required when ``image_tokens`` is (h * w, D).

        Returns:
            :class:`UHMMOutput`, with ``interaction_tokens`` and (q4 added) ``loss_scores``.
        """
        image_map = as_token_map(image_tokens, grid_shape)  # (1, D, h, w)
        # 1. Image patch pyramid; its raw tokens are the score map's image side.
        pyramid = self.pyramid(image_map)  # S x (1, D, h_s, w_s)
        raw = [level[0].flatten(1).T for level in pyramid]  # S x (n_s, D), row-major
        # 2. One Gaussian per level 0 / 1, sampled into the interaction's tokens.
        gaussians = estimate_per_scale(self.uncertainty, pyramid)
        tokens = [r if g is None else g.tokens for r, g in zip(raw, gaussians.outputs, strict=True)]
        # 3. The shared interaction module, once per level, q_k -> q_{k+1}.
        point_sets, attended = [point_feats], []  # q1: (M, D)
        if self.interaction is not None:
            levels = [0, 1] + ([2] if self.level2_interaction and not self.training else [])
            for s in levels:
                _, q = self.interaction(tokens[s], point_sets[-1])  # (n_s, D), (M, D)
                point_sets.append(q)
                attended.append(tokens[s])
        # 4. Initial and final score maps on the raw tokens.
        scores = self.score_maps(torch.cat(raw), point_sets)  # (K, T, M), (T, M)
        in_loss = min(len(point_sets), 3)  # q1..q3: the released loss never sees q4
        loss_scores = None
        if len(point_sets) > in_loss:
            loss_scores = reduce_maps(scores.initial[:in_loss], self.score_maps.reduce)  # (T, M)
        attended = attended if self.interaction is not None else None
        return UHMMOutput.from_parts(
            pyramid, gaussians, scores, interaction_tokens=attended, loss_scores=loss_scores
        )


__all__ = ["RELEASED_SCALES", "ReleasedUHMM"]
