"""The total training loss L = w_c L_coarse + w_f L_fine + w_sig L_sig + w_d L_d (paper, Model Training).

An optional ``+ w_fp L_fine_patch`` (:mod:`b23d.losses.fine_patch_loss`, not in the paper) has weight 0 in
every preset; it is then computed without a graph, for its recall only.

:class:`B23DLoss` turns a training-mode :class:`b23d.model.outputs.B23DOutput` and its
:class:`b23d.data.sample.PairSample` into :class:`LossTerms`. Ground truth is built here, from the sample,
never inside the model's forward. A term whose module is off (no uncertainty layer, no AMAM, eval mode)
is a zero tensor, not missing, so logs keep one schema across ablations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from b23d.config import ModelConfig
from b23d.data.sample import PairSample
from b23d.losses.coarse_loss import coarse_loss
from b23d.losses.fine_loss import fine_loss
from b23d.losses.fine_patch_loss import fine_patch_loss
from b23d.losses.targets import (
    FineTargets,
    PatchTargets,
    PointPatchesLike,
    build_fine_targets,
    build_patch_candidates,
    build_patch_targets,
)
from b23d.model.amam import domain_loss
from b23d.model.container import map_tensors
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.outputs import B23DOutput
from b23d.model.uncertainty import per_level_uncertainty_loss, uncertainty_loss


@dataclass
class LossTerms:
    """Every term as a () tensor (unweighted; ``total`` applies the weights) plus diagnostics for logs."""

    total: torch.Tensor
    coarse: torch.Tensor
    fine: torch.Tensor
    fine_patch: torch.Tensor  # L_fine_patch, detached when its weight is 0
    sigma: torch.Tensor  # L_sig
    domain: torch.Tensor  # L_d
    num_patch_pairs: int  # ground-truth patch pairs with overlap > 0
    num_positive_patch_pairs: int  # ... above the positive overlap (coarse positives)
    num_fine_correspondences: int  # ground-truth pixel-point correspondences of the pair
    num_fine_sampled: int  # of which the fine loss used
    fine_recall: float  # nan when the sample held no positive
    fine_patch_recall: float  # the same against the pixel's own patch (what test-time matching faces)
    domain_accuracy: float  # nan without AMAM
    # Share of the final score map's entries taken from each initial map (the element-wise max's winner):
    # a map that wins everywhere while staying flat is how the full model's coarse matching stalls.
    score_map_shares: tuple[float, ...] = ()

    def scalars(self) -> dict[str, float]:
        """Plain floats for logging; the total is under ``"loss"``."""
        terms = {
            "loss": self.total,
            "coarse": self.coarse,
            "fine": self.fine,
            "fine_patch": self.fine_patch,
            "sigma": self.sigma,
        }
        return {
            **{name: float(value.detach()) for name, value in (terms | {"domain": self.domain}).items()},
            "patch_pairs": float(self.num_patch_pairs),
            "positive_patch_pairs": float(self.num_positive_patch_pairs),
            "fine_correspondences": float(self.num_fine_correspondences),
            "fine_sampled": float(self.num_fine_sampled),
            "fine_recall": self.fine_recall,
            "fine_patch_recall": self.fine_patch_recall,
            "domain_accuracy": self.domain_accuracy,
            **{f"score_map_share_{k}": share for k, share in enumerate(self.score_map_shares)},
        }


class B23DLoss(nn.Module):
    """Args:
    config: the model's configuration (``loss`` section, ``uhmm.gamma``, the image layout).
    pixel_stride: pixel grid of the patch-overlap ground truth (see :mod:`b23d.losses.targets`); None
        takes the model's (its patch layout's), the reference's stride 2.
    negatives_from_min, reference_padding: 2D3D-MATR's code behaviour, see the coarse / circle losses.

    ``config.variant == "released"`` computes the released code's losses: L_coarse on the fused map of
    q1..q3 (:attr:`b23d.model.uhmm.UHMMOutput.coarse_loss_scores`) over every patch (no depth mask) with
    2D3D-MATR's circle-loss padding (``reference_padding`` forced on), and L_sig as one hinge per
    level (:func:`b23d.model.uncertainty.per_level_uncertainty_loss`).
    """

    def __init__(
        self,
        config: ModelConfig,
        *,
        pixel_stride: int | None = None,
        negatives_from_min: bool = False,
        reference_padding: bool = False,
    ) -> None:
        super().__init__()
        self.config = config.loss
        self.gamma = config.uhmm.gamma
        self.pixel_stride = config.layout.pixel_stride if pixel_stride is None else pixel_stride
        self.negatives_from_min = negatives_from_min
        self.released = config.variant == "released"
        self.reference_padding = reference_padding or self.released

    def targets(self, output: B23DOutput, sample: PairSample) -> tuple[PatchTargets, FineTargets]:
        """Ground truth of the points the network saw (``output.points``) and its patches."""
        return self.targets_for(sample, output.points, output.point_patches, output.layout)

    @torch.no_grad()
    def targets_for(
        self, sample: PairSample, points: torch.Tensor, patches: PointPatchesLike, layout: ImagePatchLayout
    ) -> tuple[PatchTargets, FineTargets]:
        """Ground truth of (N0, 3) ``points`` and their point-to-node ``patches``, without a forward pass
        (what a DataLoader worker computes ahead of the step, see :mod:`b23d.train_data`)."""
        patch = build_patch_targets(
            sample,
            points,
            patches,
            layout,
            radius_3d=self.config.overlap_radius_3d,
            radius_2d=self.config.overlap_radius_2d,
            pixel_stride=self.pixel_stride,
        )
        fine = build_fine_targets(sample, points, radius_3d=self.config.fine_positive_radius_3d)
        return patch, fine

    def forward(
        self,
        output: B23DOutput,
        sample: PairSample,
        targets: tuple[PatchTargets, FineTargets] | None = None,
        generator: torch.Generator | None = None,
    ) -> LossTerms:
        """Args:
        output: a forward pass on ``sample`` (training mode for L_sig sampling and L_d).
        sample: the pair, with its ground truth.
        targets: precomputed :meth:`targets` (built here when None).
        generator: CPU generator for the fine loss's correspondence sampling.
        """
        # fp32 island: under bf16 autocast the network's features arrive in bf16; distances, circle-loss
        # log-sum-exps and the entropy hinge are computed in fp32 whatever the forward pass ran in.
        with torch.autocast(output.scores.device.type, enabled=False):
            return self._terms(map_tensors(output, _to_fp32), sample, targets, generator)

    def _terms(
        self,
        output: B23DOutput,
        sample: PairSample,
        targets: tuple[PatchTargets, FineTargets] | None,
        generator: torch.Generator | None,
    ) -> LossTerms:
        config = self.config
        patch_targets, fine_targets = self.targets(output, sample) if targets is None else targets
        zero = output.scores.new_zeros(())

        # 1. L_coarse on the final (T, M) score map (released: every patch, q1..q3 only).
        coarse = coarse_loss(
            output.uhmm.coarse_loss_scores,
            patch_targets,
            config,
            negatives_from_min=self.negatives_from_min,
            reference_padding=self.reference_padding,
            token_masks=None if self.released else output.token_masks,
        )
        # 2. L_fine on the full-resolution features of sampled ground-truth correspondences.
        fine = fine_loss(
            output.backbone.image_fine,
            output.backbone.point_fine,
            fine_targets,
            config,
            generator=generator,
            reference_padding=self.reference_padding,
        )
        # 2b. L_fine_patch, the same features against each pixel's own patch (measured even at weight 0).
        # Candidates of L_fine's sample only: building them for every correspondence costs ~15x more.
        sampled = fine_targets.select(fine.sampled)
        candidates = build_patch_candidates(sample, output.points, output.point_patches, sampled)
        with torch.set_grad_enabled(torch.is_grad_enabled() and config.fine_patch_weight > 0):
            fine_patch = fine_patch_loss(
                output.backbone.image_fine,
                output.backbone.point_fine,
                sampled,
                candidates,
                config,
                torch.arange(len(sampled), device=sampled.pixels.device),
            )
        # 3. L_sig = max(0, gamma - sum_x q^(x)) over the scales with an uncertainty layer, if any
        # (released: sum_x max(0, gamma - q^(x))).
        levels = [s for s, v in enumerate(output.uhmm.variances) if v is not None]
        if self.released:
            sigma = per_level_uncertainty_loss(output.uhmm.entropies, self.gamma, levels)
        else:
            sigma = uncertainty_loss(output.uhmm.entropies, self.gamma) if levels else zero
        # 4. L_d, training mode with AMAM only.
        domain, accuracy = zero, float("nan")
        if output.amam is not None:
            domain = domain_loss(output.amam.logits, output.amam.labels)
            accuracy = float(output.amam.accuracy)

        total = (
            config.coarse_weight * coarse.loss
            + config.fine_weight * fine.loss
            + (config.fine_patch_weight * fine_patch.loss if config.fine_patch_weight else zero)
            + config.sigma_weight * sigma
            + config.domain_weight * domain
        )
        return LossTerms(
            total=total,
            coarse=coarse.loss,
            fine=fine.loss,
            fine_patch=fine_patch.loss,
            sigma=sigma,
            domain=domain,
            num_patch_pairs=len(patch_targets),
            num_positive_patch_pairs=coarse.num_positives,
            num_fine_correspondences=len(fine_targets),
            num_fine_sampled=fine.num_sampled,
            fine_recall=fine.recall,
            fine_patch_recall=fine_patch.recall,
            domain_accuracy=accuracy,
            score_map_shares=_winner_shares(output.uhmm.initial_scores),
        )


def _to_fp32(tensor: torch.Tensor) -> torch.Tensor:
    """Reduced-precision floats -> float32 (differentiably); everything else as it is."""
    return tensor.float() if tensor.dtype in (torch.bfloat16, torch.float16) else tensor


def _winner_shares(initial_scores: torch.Tensor) -> tuple[float, ...]:
    """(K, T, M) initial maps -> K shares of the entries where each map is the maximum (nan if empty)."""
    count = initial_scores.shape[0]
    if initial_scores[0].numel() == 0:
        return (float("nan"),) * count
    # max().indices, not argmax(): the same first-maximum index, but torch's CPU argmax over a short
    # leading dim runs ~15x slower (55 ms a step on a (3, 1008, 239) map; benchmarks/profile_step.py).
    winners = initial_scores.detach().max(dim=0).indices.flatten()  # (T * M,)
    shares = torch.bincount(winners, minlength=count).float() / winners.numel()
    return tuple(float(s) for s in shares)


__all__ = ["B23DLoss", "LossTerms"]
