"""KPConv-FPN (KPFCNN), the point-cloud backbone of 2D3D-MATR and B2-3Dnet, block for block the reference's.

Encoder (``L`` stages, widths ``stage_dims``, default ``init_dim * 2**(s + 1)``: 128/256/512/1024 for
``init_dim = 64``):

- ``encoder1_1`` KPConv block and ``encoder1_2`` residual block on the level-0 points;
- for every later stage ``s`` (1-based): ``encoder{s}_1`` strided residual block (level ``s - 2`` ->
  level ``s - 1`` through the ``subsampling`` neighbourhoods, at the finer level's radius), then
  ``encoder{s}_2`` and ``encoder{s}_3`` at radius ``init_radius * 2**(s - 1)``.

Decoder, from the coarsest level down: ``decoder{s}`` interpolates the coarser features onto level
``s - 1`` (inverse squared distance over the ``upsampling`` neighbours), concatenates [upsampled, skip]
and runs a unary block to that level's width; ``out_proj`` (Linear) maps level 0 to ``output_dim``.
The names are the reference's, so ``state_dict()`` equals 2D3D-MATR's ``pcd_backbone.*`` with the prefix
stripped.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from b23d.model.kpconv import KPConvBlock, KPResidualBlock, UnaryBlock, knn_interpolate
from b23d.model.point_pyramid import PointPyramid


@dataclass
class PointFeatures:
    """KPConvFPN output."""

    coarse: Tensor  # (N_{L-1}, stage_dims[-1]) encoder features at the coarsest level (the nodes)
    fine: Tensor  # (N_0, output_dim) out_proj features at level 0
    # L tensors, finest first (the reference's pcd_feats_list): fine, the decoder outputs at levels
    # 1..L-2 (N_l, stage_dims[l]), coarse.
    levels: list[Tensor]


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
        num_stages: number of pyramid levels used (>= 2).
        stage_dims: output width of each encoder stage; default ``init_dim * 2**(s + 1)``. Every width
            and its quarter (the residual blocks' middle width) must suit the reference GroupNorm rule
            (:func:`b23d.model.norm.reference_groups`): ``init_dim >= 32`` with the default widths.
    """

    def __init__(
        self,
        input_dim: int = 1,
        output_dim: int = 128,
        init_dim: int = 64,
        kernel_size: int = 15,
        init_radius: float = 0.0625,
        init_sigma: float = 0.05,
        num_stages: int = 4,
        stage_dims: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"KPConvFPN: num_stages must be >= 2, got {num_stages}")
        dims = (
            list(stage_dims)
            if stage_dims is not None
            else [init_dim * 2 ** (s + 1) for s in range(num_stages)]
        )
        if len(dims) != num_stages:
            raise ValueError(f"KPConvFPN: stage_dims needs {num_stages} widths, got {len(dims)}")
        self.num_stages, self.input_dim, self.output_dim = num_stages, input_dim, output_dim
        self.init_radius = init_radius
        self.stage_dims = tuple(dims)

        def residual(c_in: int, c_out: int, level: int, strided: bool = False) -> KPResidualBlock:
            radius, sigma = init_radius * 2**level, init_sigma * 2**level
            return KPResidualBlock(c_in, c_out, kernel_size, radius, sigma, strided=strided)

        # Registration order = the reference's state-dict order.
        self.encoder1_1 = KPConvBlock(input_dim, init_dim, kernel_size, init_radius, init_sigma)
        self.encoder1_2 = residual(init_dim, dims[0], 0)
        for level in range(1, num_stages):
            stage = level + 1
            self.add_module(
                f"encoder{stage}_1", residual(dims[level - 1], dims[level - 1], level - 1, strided=True)
            )
            self.add_module(f"encoder{stage}_2", residual(dims[level - 1], dims[level], level))
            self.add_module(f"encoder{stage}_3", residual(dims[level], dims[level], level))
        for level in range(
            num_stages - 2, -1, -1
        ):  # decoder{level + 1}: [level + 1 upsampled, level] -> level
            self.add_module(f"decoder{level + 1}", UnaryBlock(dims[level + 1] + dims[level], dims[level]))
        self.out_proj = nn.Linear(dims[0], output_dim)

    @property
    def coarse_dim(self) -> int:
        return self.stage_dims[-1]

    def encoder_blocks(self, level: int) -> list[nn.Module]:
        """The encoder blocks whose output lives on ``level`` (0-based), in order."""
        names = ["encoder1_1", "encoder1_2"] if level == 0 else [f"encoder{level + 1}_{b}" for b in (1, 2, 3)]
        return [getattr(self, name) for name in names]

    def decoder(self, level: int) -> UnaryBlock:
        """The decoder unary whose output lives on ``level`` (0-based, < num_stages - 1)."""
        return getattr(self, f"decoder{level + 1}")

    def fine_head_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters only the fine output depends on: the decoder and the output projection."""
        for name, module in self.named_children():
            if name == "out_proj" or name.startswith("decoder"):
                yield from module.parameters()

    def forward(self, features: Tensor, pyramid: PointPyramid) -> PointFeatures:
        """
        Args:
            features: (N_0, input_dim) per-point input features (2D3D-MATR: ones).
            pyramid: the cloud's :class:`PointPyramid` with ``num_stages`` levels, built with
                ``search_radius == init_radius``.

        Returns:
            :class:`PointFeatures`: ``coarse`` (N_{L-1}, stage_dims[-1]), ``fine`` (N_0, output_dim) and
            every level's output, finest first.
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

        # 1. Encoder: level 0 at full resolution, then one strided block down per stage.
        x = features  # (N_0, input_dim)
        skips = []
        for level in range(self.num_stages):
            for block in self.encoder_blocks(level):
                if getattr(block, "strided", False):  # level - 1 -> level
                    x = block(x, points[level], points[level - 1], subsampling[level - 1])  # (N_l, C_{l-1})
                else:
                    x = block(x, points[level], points[level], neighbors[level])  # (N_l, C_l)
            skips.append(x)
        coarse = x  # (N_{L-1}, C_{L-1})

        # 2. Decoder: interpolate, concatenate [upsampled, skip], unary, down to level 0.
        levels = [coarse]
        for level in range(self.num_stages - 2, -1, -1):
            up = knn_interpolate(
                points[level], points[level + 1], x, pyramid.upsampling[level]
            )  # (N_l, C_{l+1})
            x = self.decoder(level)(torch.cat([up, skips[level]], dim=1))  # (N_l, C_l)
            levels.append(x)
        fine = self.out_proj(x)  # (N_0, output_dim)
        levels[-1] = fine
        return PointFeatures(coarse=coarse, fine=fine, levels=levels[::-1])
