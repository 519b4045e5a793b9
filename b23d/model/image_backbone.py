"""ResNet-FPN image backbone (as in 2D3D-MATR): coarse features for patch matching, fine for pixels.

Encoder: a 7x7 stride-2 stem and three residual stages at 1/2, 1/4 and 1/8 of the input resolution with
``base_dim``, ``2 * base_dim`` and ``4 * base_dim`` channels (128 / 256 / 512 in the paper's size).
Decoder: a top-down FPN that fuses 1/8 -> 1/4 -> 1/2 and projects to ``output_dim`` fine features at
full resolution. All convolutions use GroupNorm + LeakyReLU, which behave the same at batch size 1.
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

    def __init__(self, in_dim: int, out_dim: int, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(in_dim, out_dim, kernel_size, stride=stride, padding=kernel_size // 2, bias=False),
            group_norm(out_dim),
            nn.LeakyReLU(0.1),
        )


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with GroupNorm + LeakyReLU; a 1x1 shortcut where shapes change."""

    def __init__(self, in_dim: int, out_dim: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = ConvNormAct(in_dim, out_dim, 3, stride)
        self.conv2 = nn.Conv2d(out_dim, out_dim, 3, padding=1, bias=False)
        self.norm2 = group_norm(out_dim)
        self.shortcut = (
            nn.Identity()
            if stride == 1 and in_dim == out_dim
            else nn.Sequential(nn.Conv2d(in_dim, out_dim, 1, stride=stride, bias=False), group_norm(out_dim))
        )
        self.act = nn.LeakyReLU(0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(1, C_in, H, W) -> (1, C_out, ceil(H / stride), ceil(W / stride))."""
        return self.act(self.norm2(self.conv2(self.conv1(x))) + self.shortcut(x))


def _stage(in_dim: int, out_dim: int, num_blocks: int, stride: int) -> nn.Sequential:
    blocks = [BasicBlock(in_dim, out_dim, stride)]
    blocks += [BasicBlock(out_dim, out_dim) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


class ImageBackbone(nn.Module):
    """ResNet-FPN: (1, C_in, H, W) image -> coarse (1, 4 * base_dim, h, w) and fine (1, output_dim, H, W).

    Args:
        input_dim: image channels (1: the reference uses mean-subtracted grayscale).
        base_dim: width of the 1/2 stage; 1/4 and 1/8 stages have 2x and 4x (paper size: 128).
        output_dim: channels of the full-resolution fine features (paper size: 128).
        num_blocks: residual blocks in the 1/2, 1/4 and 1/8 stages.
    """

    def __init__(
        self,
        input_dim: int = 1,
        base_dim: int = 128,
        output_dim: int = 128,
        num_blocks: tuple[int, int, int] = (1, 2, 2),
    ) -> None:
        super().__init__()
        if len(num_blocks) != 3 or min(num_blocks) < 1:
            raise ValueError(f"num_blocks: expected three positive block counts, got {num_blocks}")
        dims = (base_dim, 2 * base_dim, 4 * base_dim)
        self.coarse_dim = dims[2]
        self.output_dim = output_dim
        self.stem = ConvNormAct(input_dim, dims[0], kernel_size=7, stride=2)
        self.stage1 = _stage(dims[0], dims[0], num_blocks[0], stride=1)  # 1/2
        self.stage2 = _stage(dims[0], dims[1], num_blocks[1], stride=2)  # 1/4
        self.stage3 = _stage(dims[1], dims[2], num_blocks[2], stride=2)  # 1/8
        self.fuse2 = ConvNormAct(dims[2] + dims[1], dims[1])  # 1/4
        self.fuse1 = ConvNormAct(dims[1] + dims[0], dims[0])  # 1/2
        # A 1x1 projection commutes with bilinear upsampling, so it runs at 1/2 resolution (4x cheaper).
        self.head = nn.Conv2d(dims[0], output_dim, kernel_size=1)

    def forward(
        self, image: torch.Tensor, coarse_shape: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Extract coarse patch-grid features and full-resolution fine features.

        Args:
            image: (1, C_in, H, W).
            coarse_shape: (h, w) of the coarse patch grid; the 1/8 map is resized to it bilinearly.

        Returns:
            coarse: (1, 4 * base_dim, h, w).
            fine: (1, output_dim, H, W).
        """
        if image.dim() != 4 or image.shape[0] != 1:
            raise ValueError(f"image: expected shape (1, C, H, W), got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        # 1. Encoder.
        c1 = self.stage1(self.stem(image))  # (1, C1, H/2, W/2)
        c2 = self.stage2(c1)  # (1, C2, H/4, W/4)
        c3 = self.stage3(c2)  # (1, C3, H/8, W/8)
        # 2. Top-down FPN decoder.
        up = F.interpolate(c3, size=c2.shape[-2:], mode="bilinear", align_corners=False)
        d2 = self.fuse2(torch.cat([up, c2], dim=1))  # (1, C2, H/4, W/4)
        up = F.interpolate(d2, size=c1.shape[-2:], mode="bilinear", align_corners=False)
        d1 = self.fuse1(torch.cat([up, c1], dim=1))  # (1, C1, H/2, W/2)
        fine = F.interpolate(self.head(d1), size=(height, width), mode="bilinear", align_corners=False)
        # 3. Coarse features on the patch grid.
        coarse = F.interpolate(c3, size=tuple(coarse_shape), mode="bilinear", align_corners=False)
        return coarse, fine  # (1, C3, h, w), (1, C_f, H, W)
