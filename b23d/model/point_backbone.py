"""KPConv-FPN (KPFCNN), the point-cloud backbone of 2D3D-MATR and B2-3Dnet.

Encoder: stage 0 runs a KPConv block and a residual block on the input points; every later stage ``l``
starts with a strided residual block (level ``l - 1`` -> level ``l``, at the radius of level ``l - 1``),
then two residual blocks at radius ``init_radius * 2**l``. Stage widths default to
``init_dim * 2**(l + 1)`` (128/256/512/1024 for ``init_dim = 64``). Decoder: from the coarsest level
down to level 0, nearest upsampling, concatenation with the encoder features of that level and a unary
block (a plain linear layer at level 0, giving ``output_dim``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from b23d.model.kpconv import ConvBlock, LastUnaryBlock, ResidualBlock, UnaryBlock, nearest_upsample
from b23d.model.point_pyramid import PointPyramid


class PointFeatures(NamedTuple):
    """KPConvFPN output (unpacks as ``coarse, fine``)."""

    coarse: Tensor  # (N_{L-1}, stage_dims[-1]) encoder features at the coarsest level (the nodes)
    fine: Tensor  # (N_0, output_dim) decoder features at level 0


class KPConvFPN(nn.Module):
    """KPConv-FPN point backbone.

    Args:
        input_dim: input feature width (1: a constant, geometry only).
        output_dim: width of the fine (level 0) output.
        init_dim: width of the first KPConv block; sets the default stage widths.
        kernel_size: kernel points per KPConv (15).
        init_radius: conv radius of level 0 (0.0625 m); doubles per level. Must match the pyramid's
            ``search_radius``.
        init_sigma: kernel point influence distance at level 0 (0.05 m); doubles per level.
        group_norm: GroupNorm group count (reduced to gcd(group_norm, channels) for narrow layers).
        num_stages: number of pyramid levels used (>= 2).
        stage_dims: output width of each encoder stage; default ``init_dim * 2**(l + 1)``.
    """

    def __init__(
        self,
        input_dim: int = 1,
        output_dim: int = 128,
        init_dim: int = 64,
        kernel_size: int = 15,
        init_radius: float = 0.0625,
        init_sigma: float = 0.05,
        group_norm: int = 32,
        num_stages: int = 4,
        stage_dims: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"KPConvFPN: num_stages must be >= 2, got {num_stages}")
        dims = (
            list(stage_dims)
            if stage_dims is not None
            else [init_dim * 2 ** (l + 1) for l in range(num_stages)]
        )
        if len(dims) != num_stages:
            raise ValueError(f"KPConvFPN: stage_dims needs {num_stages} widths, got {len(dims)}")
        self.num_stages, self.input_dim, self.output_dim = num_stages, input_dim, output_dim
        self.init_radius = init_radius
        self.stage_dims = tuple(dims)

        def block(c_in: int, c_out: int, level: int, strided: bool = False) -> ResidualBlock:
            radius, sigma = init_radius * 2**level, init_sigma * 2**level
            return ResidualBlock(c_in, c_out, kernel_size, radius, sigma, group_norm, strided=strided)

        self.stem = ConvBlock(input_dim, init_dim, kernel_size, init_radius, init_sigma, group_norm)
        self.encoder = nn.ModuleList([nn.ModuleList([block(init_dim, dims[0], 0)])])
        for level in range(1, num_stages):
            self.encoder.append(
                nn.ModuleList(
                    [
                        block(dims[level - 1], dims[level - 1], level - 1, strided=True),
                        block(dims[level - 1], dims[level], level),
                        block(dims[level], dims[level], level),
                    ]
                )
            )
        # decoder[l] maps [upsampled level l + 1, encoder level l] to level l's width.
        self.decoder = nn.ModuleList(
            [LastUnaryBlock(dims[1] + dims[0], output_dim)]
            + [UnaryBlock(dims[l + 1] + dims[l], dims[l], group_norm) for l in range(1, num_stages - 1)]
        )

    @property
    def coarse_dim(self) -> int:
        return self.stage_dims[-1]

    def forward(self, features: Tensor, pyramid: PointPyramid) -> PointFeatures:
        """
        Args:
            features: (N_0, input_dim) per-point input features (2D3D-MATR: ones).
            pyramid: the cloud's :class:`PointPyramid` with ``num_stages`` levels, built with
                ``search_radius == init_radius``.

        Returns:
            :class:`PointFeatures`: ``coarse`` (N_{L-1}, stage_dims[-1]), ``fine`` (N_0, output_dim).
        """
        if pyramid.num_stages != self.num_stages:
            raise ValueError(
                f"KPConvFPN: expected a {self.num_stages}-level pyramid, got {pyramid.num_stages}"
            )
        if not math.isclose(pyramid.search_radius, self.init_radius):
            raise ValueError(
                f"KPConvFPN: pyramid search_radius {pyramid.search_radius:g} differs from the conv "
                f"init_radius {self.init_radius:g}"
            )
        if tuple(features.shape) != (pyramid.lengths[0], self.input_dim):
            expected = (pyramid.lengths[0], self.input_dim)
            raise ValueError(f"KPConvFPN: features must be {expected}, got {tuple(features.shape)}")
        points, neighbors, subsampling = pyramid.points, pyramid.neighbors, pyramid.subsampling

        # 1. Kernel weights, once per neighbourhood graph: the blocks on one graph share radius and sigma.
        conv_weights = [
            self.encoder[l][-1].kpconv.kernel_weights(points[l], points[l], neighbors[l])
            for l in range(self.num_stages)
        ]  # L x (N_l, K, H_l)
        sub_weights = [
            self.encoder[l][0].kpconv.kernel_weights(points[l], points[l - 1], subsampling[l - 1])
            for l in range(1, self.num_stages)
        ]  # (L - 1) x (N_l, K, H_{l-1})

        # 2. Encoder: level 0 at full resolution, then strided down one level per stage.
        x = self.stem(features, points[0], points[0], neighbors[0], conv_weights[0])  # (N_0, init_dim)
        skips = []
        for level, blocks in enumerate(self.encoder):
            for block in blocks:
                if block.strided:  # (N_l, C_{l-1})
                    x = block(
                        x, points[level], points[level - 1], subsampling[level - 1], sub_weights[level - 1]
                    )
                else:  # (N_l, C_l)
                    x = block(x, points[level], points[level], neighbors[level], conv_weights[level])
            skips.append(x)
        coarse = x  # (N_{L-1}, C_{L-1})

        # 3. Decoder: upsample, concatenate the skip connection, unary block, down to level 0.
        for level in range(self.num_stages - 2, -1, -1):
            up = nearest_upsample(x, pyramid.upsampling[level])  # (N_l, C_{l+1})
            x = self.decoder[level](torch.cat([up, skips[level]], dim=1))  # (N_l, C_l); level 0: output_dim
        return PointFeatures(coarse=coarse, fine=x)
