"""ResNet-FPN image backbone, as 2D3D-MATR builds it (docs/REFERENCE.md).

Encoder: a 7x7 stride-2 stem and three stages of two residual blocks at 1/2, 1/4 and 1/8 of the input
resolution (base, 2 base, 4 base channels; base 128 in the paper's size). Decoder: an additive top-down FPN
(1/8 -> 1/4 -> 1/2) whose last sum is upsampled to the full input resolution before its final 3x3 conv and
the 1x1 output projection, so the fine features are H x W.

Submodule names are the reference's (``encoder1`` ... ``out_proj``), so a 2D3D-MATR ``img_backbone.*``
state dict loads with the prefix stripped. Reference details that a state dict does not record:

- every convolution keeps its bias, also in front of a GroupNorm; blocks run conv -> norm -> act;
- GroupNorm groups and the LeakyReLU slope follow :mod:`b23d.model.norm`;
- the decoder's lateral 1x1 convs, its last 3x3 conv of each level and ``out_proj`` have neither norm
  nor activation;
- the identity branch of a stride-2 residual block is a 3x3 stride-2 conv + GroupNorm;
- every resize is bilinear with ``align_corners=True``.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

from b23d.model.norm import group_norm, leaky_relu

NUM_BLOCKS = (2, 2, 2)  # residual blocks in the 1/2, 1/4 and 1/8 stages


class ConvBlock(nn.Module):
    """Conv2d (with bias) -> optional GroupNorm -> optional LeakyReLU; the reference's ``ConvBlock``."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        kernel_size: int = 3,
        stride: int = 1,
        norm: bool = True,
        act: bool = True,
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_dim, out_dim, kernel_size, stride=stride, padding=kernel_size // 2)
        self.norm = group_norm(out_dim) if norm else None
        self.act = leaky_relu() if act else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(1, C_in, H, W) -> (1, C_out, ceil(H / stride), ceil(W / stride))."""
        x = self.conv(x)
        if self.norm is not None:
            x = self.norm(x)
        if self.act is not None:
            x = self.act(x)
        return x


class BasicBlock(nn.Module):
    """ResNet basic block: act(norm(conv(act(norm(conv(x))))) + identity(x)).

    The identity is the input itself at stride 1 and equal widths, else a 3x3 strided conv + GroupNorm.
    """

    def __init__(self, in_dim: int, out_dim: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = ConvBlock(in_dim, out_dim, 3, stride)
        self.conv2 = ConvBlock(out_dim, out_dim, 3, act=False)
        self.identity = (
            nn.Identity()
            if stride == 1 and in_dim == out_dim
            else ConvBlock(in_dim, out_dim, 3, stride, act=False)
        )
        self.act = leaky_relu()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(1, C_in, H, W) -> (1, C_out, ceil(H / stride), ceil(W / stride))."""
        return self.act(self.conv2(self.conv1(x)) + self.identity(x))


def _stage(in_dim: int, out_dim: int, num_blocks: int, stride: int) -> nn.Sequential:
    blocks = [BasicBlock(in_dim, out_dim, stride)]
    blocks += [BasicBlock(out_dim, out_dim) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


def _resize(x: torch.Tensor, size: tuple[int, int] | torch.Size) -> torch.Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)


class ImageBackbone(nn.Module):
    """ResNet-FPN: (1, C_in, H, W) image -> coarse (1, 4 base, h, w) and fine (1, C_f, H, W) maps.

    Args:
        in_channels: image channels (1: the reference feeds mean-subtracted grayscale).
        base_channels: width of the 1/2 stage; the 1/4 and 1/8 stages have 2x and 4x (paper size: 128).
        output_channels: channels C_f of the full-resolution fine features (paper size: 128).
        num_blocks: residual blocks in the 1/2, 1/4 and 1/8 stages (reference: 2, 2, 2).
    """

    def __init__(
        self,
        in_channels: int = 1,
        base_channels: int = 128,
        output_channels: int = 128,
        num_blocks: tuple[int, int, int] = NUM_BLOCKS,
    ) -> None:
        super().__init__()
        if len(num_blocks) != 3 or min(num_blocks) < 1:
            raise ValueError(f"num_blocks: expected three positive block counts, got {tuple(num_blocks)}")
        for name, value in (("in_channels", in_channels), ("output_channels", output_channels)):
            if value < 1:
                raise ValueError(f"{name}: expected a positive width, got {value}")
        c1, c2, c3 = base_channels, 2 * base_channels, 4 * base_channels
        group_norm(c1)  # fails early, with the rule, on a base width the GroupNorm rule cannot split
        self.coarse_channels = c3
        self.output_channels = output_channels
        # Encoder.
        self.encoder1 = ConvBlock(in_channels, c1, kernel_size=7, stride=2)  # 1/2
        self.encoder2 = _stage(c1, c1, num_blocks[0], 1)  # 1/2
        self.encoder3 = _stage(c1, c2, num_blocks[1], 2)  # 1/4
        self.encoder4 = _stage(c2, c3, num_blocks[2], 2)  # 1/8
        # Additive FPN decoder: lateral 1x1 convs (``*_1``), then a 3x3 block pair per level (``*_2``).
        self.decoder4_1 = ConvBlock(c3, c3, 1, norm=False, act=False)
        self.decoder3_1 = ConvBlock(c2, c3, 1, norm=False, act=False)
        self.decoder3_2 = nn.Sequential(ConvBlock(c3, c3), ConvBlock(c3, c2, norm=False, act=False))
        self.decoder2_1 = ConvBlock(c1, c2, 1, norm=False, act=False)
        self.decoder2_2 = nn.Sequential(ConvBlock(c2, c2), ConvBlock(c2, c1, norm=False, act=False))
        self.decoder1_1 = ConvBlock(c1, c1, 1, norm=False, act=False)
        self.decoder1_2 = nn.Sequential(ConvBlock(c1, c1), ConvBlock(c1, c1, norm=False, act=False))
        self.out_proj = ConvBlock(c1, output_channels, 1, norm=False, act=False)

    def feature_maps(self, image: torch.Tensor) -> list[torch.Tensor]:
        """The four decoder maps, finest first (the reference's ``img_feats_list``).

        Args:
            image: (1, C_in, H, W).

        Returns:
            [(1, C_f, H, W), (1, base, H/2, W/2), (1, 2 base, H/4, W/4), (1, 4 base, H/8, W/8)] (sides
            rounded up): the fine map (before any normalisation), the 1/2 and 1/4 decoder maps, and the
            1/8 map (the lateral 1x1 conv of the last encoder stage).
        """
        if image.dim() != 4 or image.shape[0] != 1:
            raise ValueError(f"image: expected shape (1, C, H, W), got {tuple(image.shape)}")
        # 1. Encoder.
        e1 = self.encoder1(image)  # (1, C1, H/2, W/2)
        e2 = self.encoder2(e1)  # (1, C1, H/2, W/2)
        e3 = self.encoder3(e2)  # (1, C2, H/4, W/4)
        e4 = self.encoder4(e3)  # (1, C3, H/8, W/8)
        # 2. Top-down FPN: upsample, add the lateral projection of the skip, refine.
        d3 = self.decoder4_1(e4)  # (1, C3, H/8, W/8)
        d2 = self.decoder3_2(_resize(d3, e3.shape[-2:]) + self.decoder3_1(e3))  # (1, C2, H/4, W/4)
        d1 = self.decoder2_2(_resize(d2, e2.shape[-2:]) + self.decoder2_1(e2))  # (1, C1, H/2, W/2)
        # The 1/2 sum is brought to full resolution first: the fine features are computed at H x W.
        d0 = _resize(d1 + self.decoder1_1(e1), image.shape[-2:])  # (1, C1, H, W)
        fine = self.out_proj(self.decoder1_2(d0))  # (1, C_f, H, W)
        return [fine, d1, d2, d3]

    def fine_head_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters only the fine map depends on: the decoder below 1/8 and the output projection."""
        for name, module in self.named_children():
            if name == "out_proj" or (name.startswith("decoder") and not name.startswith("decoder4")):
                yield from module.parameters()

    def forward(
        self, image: torch.Tensor, coarse_shape: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Extract coarse patch-grid features and full-resolution fine features.

        Args:
            image: (1, C_in, H, W).
            coarse_shape: (h, w) of the coarse patch grid; the 1/8 decoder map is resized to it.

        Returns:
            coarse: (1, 4 base, h, w), the 1/8 map resized bilinearly (align_corners=True).
            fine: (1, output_channels, H, W), not normalised.
        """
        fine, *_, eighth = self.feature_maps(image)
        coarse = _resize(eighth, coarse_shape)  # (1, C3, h, w)
        return coarse, fine
