"""The image patch pyramid: the transformer's image tokens as a map -> three patch scales.

2D3D-MATR's ``FeaturePyramid`` (docs/REFERENCE.md): two stride-2 residual blocks chain on the raw token
map (h x w -> h/2 x w/2 -> h/4 x w/4), and each scale then gets its own 1x1 conv (with bias, no norm).
Scale 0 is the coarse patch grid itself; the three scales match the patches of
:class:`b23d.model.image_patches.ImagePatchLayout` (24x32, 12x16, 6x8 at 480x640). Submodule names are the
reference's, so its ``img_pyramid.*`` state dict loads with the prefix stripped.
"""

from __future__ import annotations

import torch
from torch import nn

from b23d.model.image_backbone import BasicBlock
from b23d.model.norm import group_norm


class ImagePatchPyramid(nn.Module):
    """(1, D, h, w) -> [(1, D, h, w), (1, D, h/2, w/2), (1, D, h/4, w/4)].

    Args:
        dim: token width D (the transformer's output width); GroupNorm groups follow
            :func:`b23d.model.norm.reference_groups`.
    """

    num_scales = 3

    def __init__(self, dim: int) -> None:
        super().__init__()
        group_norm(dim)  # fails early, with the rule, on a width the GroupNorm rule cannot split
        self.downsample1 = BasicBlock(dim, dim, stride=2)
        self.downsample2 = BasicBlock(dim, dim, stride=2)
        self.latent_1 = nn.Conv2d(dim, dim, 1)
        self.latent_2 = nn.Conv2d(dim, dim, 1)
        self.latent_3 = nn.Conv2d(dim, dim, 1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(1, D, h, w) with h, w multiples of 4 -> three maps (1, D, h / 2^s, w / 2^s), s = 0, 1, 2."""
        dim = self.latent_1.in_channels
        if x.dim() != 4 or x.shape[0] != 1 or x.shape[1] != dim:
            raise ValueError(f"image tokens: expected a map of shape (1, {dim}, h, w), got {tuple(x.shape)}")
        if x.shape[-2] % 4 or x.shape[-1] % 4:
            raise ValueError(f"image patch grid {tuple(x.shape[-2:])}: both sides must be multiples of 4")
        x1 = self.downsample1(x)  # (1, D, h/2, w/2)
        x2 = self.downsample2(x1)  # (1, D, h/4, w/4)
        return [self.latent_1(x), self.latent_2(x1), self.latent_3(x2)]
