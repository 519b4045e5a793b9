"""Typed outputs of B2-3Dnet: every intermediate the losses and the visual debugger need.

Each stage's field holds exactly what that submodule's ``forward`` returns, so a forward hook on
``model.<stage>`` sees the same object as ``output.<stage>``. Shapes use: ``H, W`` image size; ``h, w`` the
finest patch grid (``h_s, w_s`` at scale ``s``); ``T`` image tokens of all scales (layout order, see
:class:`b23d.model.image_patches.ImagePatchLayout`); ``N0`` points the network saw; ``M`` point nodes;
``D`` transformer width; ``K`` coarse matches; ``F`` fine matches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from b23d.model.container import TensorContainer
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.score_maps import patch_distances

if TYPE_CHECKING:
    from b23d.model.amam import AMAMOutput
    from b23d.model.point_patches import PointPatches
    from b23d.model.point_pyramid import PointPyramid
    from b23d.model.pose import PoseEstimate
    from b23d.model.uhmm import UHMMOutput


@dataclass
class BackboneFeatures(TensorContainer):
    """Step 1: backbone outputs, before the transformer."""

    image_coarse: torch.Tensor  # (1, Cc_img, h, w) resized to the finest patch grid
    image_fine: torch.Tensor  # (1, Cf, H, W) full-resolution fine features (fine matching)
    point_coarse: torch.Tensor  # (M, Cc_pts) node features (last pyramid level)
    point_fine: torch.Tensor  # (N0, Cf) level-0 point features (fine matching)


@dataclass
class TransformerFeatures(TensorContainer):
    """Step 2: positional encoding + self/cross attention; what AMAM sees (f_i', f_p')."""

    image: torch.Tensor  # (h * w, D) finest-grid image tokens, row-major
    points: torch.Tensor  # (M, D) node features


@dataclass
class CoarseMatches(TensorContainer):
    """Step 5: patch-level matches from mutual top-k on the final score map."""

    image_indices: torch.Tensor  # (K,) int64 image token index (all scales, layout order)
    node_indices: torch.Tensor  # (K,) int64 point node index
    scores: torch.Tensor  # (K,) cosine similarity on the final score map
    scales: torch.Tensor  # (K,) int64 scale of each image token

    def __len__(self) -> int:
        return int(self.image_indices.shape[0])

    @property
    def distances(self) -> torch.Tensor:
        """(K,) the matching distance the threshold applies to (:func:`score_maps.patch_distances`)."""
        return patch_distances(self.scores)

    @classmethod
    def empty(cls, device: torch.device | str = "cpu") -> CoarseMatches:
        index = torch.zeros(0, dtype=torch.long, device=device)
        return cls(index, index.clone(), torch.zeros(0, device=device), index.clone())


@dataclass
class FineMatches(TensorContainer):
    """Step 6: pixel-point correspondences inside the matched patch pairs, duplicates removed."""

    pixels: torch.Tensor  # (F, 2) float (u, v) image coordinates, integer = pixel centre (b23d.geometry)
    points: torch.Tensor  # (F, 3) float points in the cloud frame
    point_indices: torch.Tensor  # (F,) int64 into the level-0 points (B23DOutput.points)
    scores: torch.Tensor  # (F,) cosine similarity of the L2-normalised fine features
    coarse_indices: torch.Tensor  # (F,) int64 the CoarseMatches entry each one came from
    scales: torch.Tensor  # (F,) int64 scale of that coarse match's image patch

    def __len__(self) -> int:
        return int(self.pixels.shape[0])

    def flat_pixels(self, width: int) -> torch.Tensor:
        """(F,) int64 row-major index ``v * width + u`` of each matched pixel."""
        uv = self.pixels.round().long()
        return uv[:, 1] * width + uv[:, 0]

    @classmethod
    def empty(cls, device: torch.device | str = "cpu") -> FineMatches:
        index = torch.zeros(0, dtype=torch.long, device=device)
        return cls(
            pixels=torch.zeros(0, 2, device=device),
            points=torch.zeros(0, 3, device=device),
            point_indices=index,
            scores=torch.zeros(0, device=device),
            coarse_indices=index.clone(),
            scales=index.clone(),
        )


@dataclass
class B23DOutput(TensorContainer):
    """Everything one forward pass of :class:`b23d.model.b23dnet.B23DNet` produces for one pair.

    Ground truth is never used to compute it; the losses combine it with a
    :class:`b23d.data.sample.PairSample`. ``amam`` is set in training mode only, ``pose_estimate`` /
    ``pose`` in eval mode with ``estimate_pose`` on.
    """

    layout: ImagePatchLayout
    points: torch.Tensor  # (N0, 3) cloud-frame points the network saw (pyramid level 0)
    point_input_indices: torch.Tensor | None  # (N0,) int64 into sample.points when subsampled, else None
    point_pyramid: PointPyramid
    point_patches: PointPatches  # point-to-node partition of `points` around the M nodes
    token_masks: torch.Tensor  # (T,) bool image tokens with depth, the ones coarse matching may use
    backbone: BackboneFeatures
    transformer: TransformerFeatures
    amam: AMAMOutput | None
    uhmm: UHMMOutput  # patch pyramid, per-scale mean / variance, initial and final score maps
    coarse: CoarseMatches
    fine: FineMatches
    pose_estimate: PoseEstimate | None
    pose: torch.Tensor | None  # (4, 4) estimated cloud -> camera transform; None if not run or failed

    # Shortcuts into the UHMM output for the debugger and the losses.
    @property
    def scores(self) -> torch.Tensor:
        """(T, M) final score map: element-wise max of the initial maps (cosine similarities)."""
        return self.uhmm.scores

    @property
    def initial_scores(self) -> tuple[torch.Tensor, ...]:
        """Initial score maps (T, M) for f_p1, f_p2, f_p3 (only f_p1 without the interaction stage)."""
        return tuple(self.uhmm.initial_scores.unbind(0))

    @property
    def patch_means(self) -> tuple[torch.Tensor | None, ...]:
        """Per scale s: (1, D, h_s, w_s) patch Gaussian means; None at scales without uncertainty."""
        return tuple(self.uhmm.means)

    @property
    def patch_variances(self) -> tuple[torch.Tensor | None, ...]:
        """Per scale s: (1, D, h_s, w_s) diagonal variances; None at scales without uncertainty."""
        return tuple(self.uhmm.variances)

    @property
    def variance_maps(self) -> tuple[torch.Tensor | None, ...]:
        """Per scale s: (h_s, w_s) channel-mean variance, the per-patch uncertainty to display."""
        return tuple(self.uhmm.variance_maps)

    @property
    def entropies(self) -> torch.Tensor:
        """(S,) per-scale entropy q^(x) (zeros without uncertainty); L_sig uses their sum."""
        return self.uhmm.entropies


__all__ = [
    "B23DOutput",
    "BackboneFeatures",
    "CoarseMatches",
    "FineMatches",
    "TransformerFeatures",
]
