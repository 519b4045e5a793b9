"""The lightweight three-stage CNN that turns the transformer's image tokens into a patch pyramid.

Scale 0 is the coarse patch grid (h, w) itself; scales 1 and 2 halve it twice, matching the 20 / 40 /
80 px patches of :class:`b23d.model.image_patches.ImagePatchLayout` (24x32, 12x16, 6x8 at 480x640).
"""

from __future__ import annotations

import torch
from torch import nn

from b23d.model.image_backbone import BasicBlock, ConvNormAct


class ImagePatchPyramid(nn.Module):
    """(1, D, h, w) -> [(1, D, h, w), (1, D, h/2, w/2), (1, D, h/4, w/4)]: 1x1 conv, two stride-2 blocks."""

    num_scales = 3

    def __init__(self, dim: int, norm_groups: int = 32) -> None:
        super().__init__()
        self.stage0 = ConvNormAct(dim, dim, kernel_size=1, norm_groups=norm_groups)
        self.stage1 = BasicBlock(dim, dim, stride=2, norm_groups=norm_groups)
        self.stage2 = BasicBlock(dim, dim, stride=2, norm_groups=norm_groups)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(1, D, h, w) with h, w multiples of 4 -> three maps (1, D, h / 2^s, w / 2^s), s = 0, 1, 2."""
        if x.dim() != 4 or x.shape[0] != 1:
            raise ValueError(f"image tokens: expected a map of shape (1, D, h, w), got {tuple(x.shape)}")
        if x.shape[-2] % 4 or x.shape[-1] % 4:
            raise ValueError(f"image patch grid {tuple(x.shape[-2:])}: both sides must be multiples of 4")
        f0 = self.stage0(x)  # (1, D, h, w)
        f1 = self.stage1(f0)  # (1, D, h/2, w/2)
        f2 = self.stage2(f1)  # (1, D, h/4, w/4)
        return [f0, f1, f2]
