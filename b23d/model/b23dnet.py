"""B2-3Dnet (AAAI 2025): image-to-point-cloud registration with uncertainty-aware hierarchical matching.

The network, step by step as in the paper's Method section:

1. Backbones: ResNet-FPN on the grayscale image, KPConv-FPN on the point pyramid (constant-1 features).
2. Positional encoding + self/cross attention on coarse image patches and point nodes (f_i', f_p').
3. AMAM on the transformer outputs: gradient reversal + domain classifier (training only).
4. UHMM: three-scale image patch pyramid, per-scale uncertainty, interaction stage, score maps.
5. Coarse matching: mutual top-k on the final score map.
6. Fine matching inside the matched patch pairs, duplicates across scales removed.
7. PnP + RANSAC on the fine matches (eval mode only, when ``config.estimate_pose``).

Ground truth is never read here; :mod:`b23d.losses` combines the output with the sample's. Each stage is
a named submodule (``image_backbone``, ``point_backbone``, ``transformer``, ``amam``, ``uhmm``,
``coarse_matching``, ``fine_matching``, ``pose_estimator``), and :class:`B23DOutput` holds exactly what each
returns, so forward hooks see the same objects as the output.

``config.variant == "released"`` builds the released code's UHMM (:mod:`b23d.model.released_uhmm`) and
gives AMAM the pyramid tokens (:meth:`B23DNet.amam_inputs`); everything else is shared.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch
from torch import nn

from b23d.config import ModelConfig, get_config
from b23d.data.sample import PairSample
from b23d.model.amam import AMAM
from b23d.model.coarse_matching import CoarseMatching
from b23d.model.fine_matching import FineMatching
from b23d.model.image_backbone import ImageBackbone
from b23d.model.image_patches import token_depth_masks
from b23d.model.outputs import B23DOutput, BackboneFeatures, FineMatches, TransformerFeatures
from b23d.model.point_backbone import KPConvFPN
from b23d.model.point_patches import point_to_node_partition
from b23d.model.point_pyramid import PointPyramid, build_point_pyramid
from b23d.model.pose import PnPRansac
from b23d.model.positional_encoding import grid_coordinates
from b23d.model.released_uhmm import ReleasedUHMM
from b23d.model.transformer import CrossModalTransformer
from b23d.model.uhmm import UHMM, UHMMOutput
from b23d.model.uncertainty import hinge_variance

# The named submodules of the pipeline's stages, in order; each one's forward output is the matching
# field of B23DOutput (``amam`` is None when disabled and runs in training only).
STAGE_MODULES = (
    "image_backbone",
    "point_backbone",
    "transformer",
    "amam",
    "uhmm",
    "coarse_matching",
    "fine_matching",
    "pose_estimator",
)


class B23DNet(nn.Module):
    """B2-3Dnet for one image / point-cloud pair at a time (batch size 1, as the reference trains).

    Runs on whatever device its parameters are on; the sample is moved there.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        layout = config.layout
        ib, pb, tr = config.image_backbone, config.point_backbone, config.transformer
        self.image_backbone = ImageBackbone(
            in_channels=ib.in_channels,
            base_channels=ib.base_channels,
            output_channels=ib.output_channels,
            num_blocks=ib.num_blocks,
        )
        self.point_backbone = KPConvFPN(
            input_dim=pb.in_channels,
            output_dim=pb.output_channels,
            init_dim=pb.init_channels,
            kernel_size=pb.kernel_size,
            init_radius=pb.init_radius,
            init_sigma=pb.init_sigma,
            num_stages=pb.num_stages,
            stage_dims=pb.widths,
        )
        self.transformer = CrossModalTransformer(
            image_input_dim=ib.coarse_channels,
            point_input_dim=pb.coarse_channels,
            hidden_dim=tr.hidden,
            num_heads=tr.heads,
            blocks=tr.blocks,
            ffn_ratio=tr.ffn_ratio,
            dropout=tr.dropout,
            num_frequencies=tr.pe_frequencies,
        )
        self.amam = (
            AMAM(tr.hidden, grl_lambda=config.amam.grl_lambda, hidden_dims=config.amam.hidden)
            if config.amam.enabled
            else None
        )
        self.uhmm = _released_uhmm(config) if config.variant == "released" else _paper_uhmm(config)
        self.coarse_matching = CoarseMatching(config.matching)
        self.fine_matching = FineMatching(config.matching, layout)
        self.pose_estimator = PnPRansac.from_config(config.pose)
        # Patch-grid constants, as buffers so they follow the model to its device.
        self.register_buffer("token_coords", grid_coordinates(*config.coarse_shape), persistent=False)
        self.register_buffer("token_scales", torch.from_numpy(layout.token_scales), persistent=False)

    def fine_head_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters only the fine features depend on (the backbones' decoders below the coarse
        level and their output projections): what ``OptimConfig.fine_lr_scale`` trains faster."""
        yield from self.image_backbone.fine_head_parameters()
        yield from self.point_backbone.fine_head_parameters()

    @property
    def device(self) -> torch.device:
        return self.token_scales.device

    def amam_inputs(
        self, transformer: TransformerFeatures, uhmm: UHMMOutput
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """AMAM's (image, point) features: the transformer's (h * w, D) image tokens and (M, D) nodes
        (paper, f'_i and f'_p); released variant: the (T, D) pyramid tokens before normalisation instead
        of the transformer's image tokens (``cat(pcd_feats_c, all_img_feats_c)`` in the released code)."""
        if self.config.variant == "released":
            return torch.cat([level[0].flatten(1).T for level in uhmm.pyramid]), transformer.points
        return transformer.image, transformer.points

    def forward(
        self, sample: PairSample, pyramid: PointPyramid | None = None, match_fine: bool | None = None
    ) -> B23DOutput:
        """Register one pair.

        Args:
            sample: image (H, W) mean-subtracted grayscale with H, W = ``config.image_size``; depth (H, W)
                (only which pixels have depth is read: patches without are not matched); points (N, 3) in
                the cloud frame; intrinsics (3, 3) (used by the pose step only).
            pyramid: the point pyramid of ``sample.points``, when built beforehand (a data-loader worker,
                or the reference's own pyramid); built here when None.
            match_fine: run step 6, fine matching; None: in eval mode only (no loss reads the fine
                matches, and they cost ~3 % of a synth-small training step).

        Returns:
            :class:`B23DOutput`; ``amam`` only in training mode, ``pose`` only in eval mode, ``fine``
            empty when fine matching did not run.
        """
        config, layout = self.config, self.config.layout
        sample = self._check(sample).to(self.device)
        points, point_input_indices = self._subsample(sample.points)  # (N0, 3)
        pb, m = config.point_backbone, config.matching

        # 1. Backbones.
        if pyramid is None:
            with torch.no_grad():
                pyramid = build_point_pyramid(
                    points, pb.num_stages, pb.voxel_size, pb.init_radius, pb.neighbor_limits
                )
        else:
            pyramid = pyramid.to(self.device)
            if pyramid.lengths[0] != len(points):
                raise ValueError(
                    f"pyramid: level 0 holds {pyramid.lengths[0]} points, the sample {len(points)} (after "
                    f"subsampling to at most {pb.max_points})"
                )
        nodes = pyramid.points[-1]  # (M, 3)
        patches = point_to_node_partition(points, nodes, m.node_max_points, m.node_min_points)
        image_coarse, image_fine = self.image_backbone(
            sample.image[None, None], config.coarse_shape
        )  # (1, Ci, h, w), (1, Cf, H, W)
        point_feats = self.point_backbone(points.new_ones(len(points), pb.in_channels), pyramid)
        backbone = BackboneFeatures(image_coarse, image_fine, point_feats.coarse, point_feats.fine)

        # 2. Positional encoding + self / cross attention.
        image_tokens = image_coarse[0].flatten(1).T  # (h*w, Ci), row-major like the layout
        image_t, points_t = self.transformer(
            image_tokens, self.token_coords, point_feats.coarse, nodes
        )  # (h*w, D), (M, D)
        transformer = TransformerFeatures(image_t, points_t)

        # 3. AMAM (training only: inference does not need it). The released variant's AMAM reads the patch
        # pyramid, so it runs after step 4 (its released code also runs it at eval, feeding nothing).
        amam = None
        released_amam = self.amam is not None and self.training and config.variant == "released"
        if self.amam is not None and self.training and not released_amam:
            amam = self.amam(image_t, points_t)

        # 4. UHMM: patch pyramid, uncertainty, interaction, score maps.
        uhmm = self.uhmm(image_t, points_t, grid_shape=config.coarse_shape)  # scores (T, M)
        if released_amam:
            amam = self.amam(*self.amam_inputs(transformer, uhmm))

        # 5. Coarse matching, over the image patches with depth and the nodes with enough points.
        token_masks = token_depth_masks(layout, sample.depth)  # (T,)
        coarse = self.coarse_matching(
            uhmm.scores.detach(), self.token_scales, patches.node_masks, token_masks
        )

        # 6. Fine matching.
        if match_fine or (match_fine is None and not self.training):
            fine = self.fine_matching(
                coarse,
                image_fine.detach(),
                point_feats.fine.detach(),
                points,
                patches.knn_indices,
                patches.knn_masks,
            )
        else:
            fine = FineMatches.empty(self.device)

        # 7. Pose (eval only).
        pose_estimate, pose = None, None
        if config.estimate_pose and not self.training:
            pose_estimate = self.pose_estimator(fine.pixels, fine.points, sample.intrinsics)
            pose = pose_estimate.transform

        return B23DOutput(
            layout=layout,
            points=points,
            point_input_indices=point_input_indices,
            point_pyramid=pyramid,
            point_patches=patches,
            token_masks=token_masks,
            backbone=backbone,
            transformer=transformer,
            amam=amam,
            uhmm=uhmm,
            coarse=coarse,
            fine=fine,
            pose_estimate=pose_estimate,
            pose=pose,
        )

    @torch.no_grad()
    def predict(self, sample: PairSample, pyramid: PointPyramid | None = None) -> B23DOutput:
        """Eval-mode inference without the autograd graph (deterministic for a fixed input)."""
        was_training = self.training
        self.eval()
        try:
            return self(sample, pyramid)
        finally:
            self.train(was_training)

    def _check(self, sample: PairSample) -> PairSample:
        height, width = self.config.image_size
        if tuple(sample.image.shape) != (height, width):
            raise ValueError(
                f"sample {sample.image_file or '<unnamed>'}: image is {tuple(sample.image.shape)}, the model "
                f"expects (H, W) = ({height}, {width}); resize it or build the model with that image_size"
            )
        if sample.points.ndim != 2 or sample.points.shape[1] != 3 or len(sample.points) == 0:
            raise ValueError(
                f"sample {sample.cloud_file or '<unnamed>'}: points must be a non-empty (N, 3) tensor, "
                f"got {tuple(sample.points.shape)}"
            )
        return sample

    def _subsample(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """At most ``max_points`` points. The data code subsamples randomly already; this fallback is a
        fixed-seed choice so that inference stays deterministic."""
        limit = self.config.point_backbone.max_points
        if len(points) <= limit:
            return points, None
        generator = torch.Generator().manual_seed(0)
        keep = torch.randperm(len(points), generator=generator)[:limit].sort().values.to(points.device)
        return points[keep], keep


def _paper_uhmm(config: ModelConfig) -> UHMM:
    """Our reading of the paper's UHMM for ``config`` (variant "paper")."""
    tr, uh = config.transformer, config.uhmm
    return UHMM(
        tr.hidden,
        num_heads=uh.heads,
        use_interaction=uh.use_interaction,
        use_uncertainty=uh.use_uncertainty,
        uncertainty_scales=uh.uncertainty_scales,
        reduce=uh.score_reduce,
        mean_mode=uh.mean_mode,
        mean_kernel=uh.mean_kernel,
        variance_kernel=uh.variance_kernel,
        # Start at L_sig's hinge: below it the hinge's gradient is large and Adam overshoots it.
        init_variance=hinge_variance(
            uh.gamma, tr.hidden, max(len(set(uh.uncertainty_scales)), 1), uh.entropy_with_e
        ),
        variance_eps=uh.variance_eps,
        entropy_with_e=uh.entropy_with_e,
        norm_groups=uh.norm_groups,
    )


def _released_uhmm(config: ModelConfig) -> ReleasedUHMM:
    """The released code's UHMM for ``config`` (variant "released"); its interaction module is built from
    the fusion transformer's settings, as the released code builds its ``crosstransformer``."""
    ib, pb, tr, uh = config.image_backbone, config.point_backbone, config.transformer, config.uhmm
    return ReleasedUHMM(
        tr.hidden,
        config.layout.grid_shapes,
        {
            "image_input_dim": ib.coarse_channels,
            "point_input_dim": pb.coarse_channels,
            "num_heads": tr.heads,
            "blocks": tr.blocks,
            "ffn_ratio": tr.ffn_ratio,
            "dropout": tr.dropout,
            "num_frequencies": tr.pe_frequencies,
        },
        use_interaction=uh.use_interaction,
        use_uncertainty=uh.use_uncertainty,
        variance_activation=uh.variance_activation,
        variance_eps=uh.variance_eps,
        sample_at_eval=uh.sample_at_eval,
        level2_interaction=uh.level2_interaction,
        reduce=uh.score_reduce,
    )


def build_model(preset: str = "synth-small", ablation: str = "full", **overrides: Any) -> B23DNet:
    """B2-3Dnet for a named preset and ablation, with overrides (see :func:`b23d.config.get_config`)."""
    return B23DNet(get_config(preset, ablation, **overrides))


__all__ = ["STAGE_MODULES", "B23DNet", "build_model"]
