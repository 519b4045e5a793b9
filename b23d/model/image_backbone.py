"""ResNet-FPN image backbone (as in 2D3D-MATR): coarse features for patch matching, fine for pixels.

Encoder: a 7x7 stride-2 stem and three residual stages at 1/2, 1/4 and 1/8 of the input resolution
(128 / 256 / 512 channels in the paper's size). Decoder: a top-down FPN that fuses 1/8 -> 1/4 -> 1/2 and
projects to ``output_channels`` fine features at full resolution. All convolutions use GroupNorm +
LeakyReLU, which behave the same at batch size 1.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def group_norm(channels: int, max_groups: int = 32) -> nn.GroupNorm:
    """GroupNorm with the largest group count <= ``max_groups`` that divides ``channels``."""
    return nn.GroupNorm(math.gcd(channels, max_groups), channels)


class ConvNormAct(nn.Sequential):
    """Conv2d (no bias) -> GroupNorm -> LeakyReLU(0.1)."""

    def __init__(
        self, in_dim: int, out_dim: int, kernel_size: int = 3, stride: int = 1, norm_groups: int = 32
    ) -> None:
        super().__init__(
            nn.Conv2d(in_dim, out_dim, kernel_size, stride=stride, padding=kernel_size // 2, bias=False),
            group_norm(out_dim, norm_groups),
            nn.LeakyReLU(0.1),
        )


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with GroupNorm + LeakyReLU; a 1x1 shortcut where shapes change."""

    def __init__(self, in_dim: int, out_dim: int, stride: int = 1, norm_groups: int = 32) -> None:
        super().__init__()
        self.conv1 = ConvNormAct(in_dim, out_dim, 3, stride, norm_groups)
        self.conv2 = nn.Conv2d(out_dim, out_dim, 3, padding=1, bias=False)
        self.norm2 = group_norm(out_dim, norm_groups)
        self.shortcut = (
            nn.Identity()
            if stride == 1 and in_dim == out_dim
            else nn.Sequential(
                nn.Conv2d(in_dim, out_dim, 1, stride=stride, bias=False), group_norm(out_dim, norm_groups)
            )
        )
        self.act = nn.LeakyReLU(0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(1, C_in, H, W) -> (1, C_out, ceil(H / stride), ceil(W / stride))."""
        return self.act(self.norm2(self.conv2(self.conv1(x))) + self.shortcut(x))


def _stage(in_dim: int, out_dim: int, num_blocks: int, stride: int, norm_groups: int) -> nn.Sequential:
    blocks = [BasicBlock(in_dim, out_dim, stride, norm_groups)]
    blocks += [BasicBlock(out_dim, out_dim, 1, norm_groups) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


class ImageBackbone(nn.Module):
    """ResNet-FPN: (1, C_in, H, W) image -> coarse (1, channels[2], h, w) and fine (1, C_f, H, W) maps.

    Args:
        in_channels: image channels (1: the reference uses mean-subtracted grayscale).
        channels: widths of the 1/2, 1/4 and 1/8 stages (paper size: 128, 256, 512).
        output_channels: channels C_f of the full-resolution fine features (paper size: 128).
        norm_groups: GroupNorm groups (reduced to a divisor of each width).
        num_blocks: residual blocks in the 1/2, 1/4 and 1/8 stages.
    """

    def __init__(
        self,
        in_channels: int = 1,
        channels: tuple[int, int, int] = (128, 256, 512),
        output_channels: int = 128,
        norm_groups: int = 32,
        num_blocks: tuple[int, int, int] = (1, 2, 2),
    ) -> None:
        super().__init__()
        if len(channels) != 3 or len(num_blocks) != 3 or min(num_blocks) < 1:
            raise ValueError(
                f"channels / num_blocks: expected three widths and three positive block counts, "
                f"got {channels} / {num_blocks}"
            )
        c1, c2, c3 = channels
        g = norm_groups
        self.coarse_channels = c3
        self.output_channels = output_channels
        self.stem = ConvNormAct(in_channels, c1, kernel_size=7, stride=2, norm_groups=g)
        self.stage1 = _stage(c1, c1, num_blocks[0], 1, g)  # 1/2
        self.stage2 = _stage(c1, c2, num_blocks[1], 2, g)  # 1/4
        self.stage3 = _stage(c2, c3, num_blocks[2], 2, g)  # 1/8
        self.fuse2 = ConvNormAct(c3 + c2, c2, norm_groups=g)  # 1/4
        self.fuse1 = ConvNormAct(c2 + c1, c1, norm_groups=g)  # 1/2
        # A 1x1 projection commutes with bilinear upsampling, so it runs at 1/2 resolution (4x cheaper).
        self.head = nn.Conv2d(c1, output_channels, kernel_size=1)

    def forward(
        self, image: torch.Tensor, coarse_shape: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Extract coarse patch-grid features and full-resolution fine features.

        Args:
            image: (1, C_in, H, W).
            coarse_shape: (h, w) of the coarse patch grid; the 1/8 map is resized to it bilinearly.

        Returns:
            coarse: (1, channels[2], h, w).
            fine: (1, output_channels, H, W).
        """
        if image.dim() != 4 or image.shape[0] != 1:
            raise ValueError(f"image: expected shape (1, C, H, W), got {tuple(image.shape)}")
        # 1. Encoder.
        c1 = self.stage1(self.stem(image))  # (1, C1, H/2, W/2)
        c2 = self.stage2(c1)  # (1, C2, H/4, W/4)
        c3 = self.stage3(c2)  # (1, C3, H/8, W/8)
        # 2. Top-down FPN decoder.
        d2 = self.fuse2(torch.cat([_resize(c3, c2.shape[-2:]), c2], dim=1))  # (1, C2, H/4, W/4)
        d1 = self.fuse1(torch.cat([_resize(d2, c1.shape[-2:]), c1], dim=1))  # (1, C1, H/2, W/2)
        fine = _resize(self.head(d1), image.shape[-2:])  # (1, C_f, H, W)
        # 3. Coarse features on the patch grid.
        coarse = _resize(c3, coarse_shape)  # (1, C3, h, w)
        return coarse, fine
