"""Rigid KPConv (Thomas et al., ICCV 2019) and the KPConv-FPN blocks built from it, in plain PyTorch.

Blocks follow GeoTransformer's / 2D3D-MATR's KPConv-FPN: unary (linear + GroupNorm + LeakyReLU(0.1)),
the simple KPConv block, the residual bottleneck block (strided: its shortcut max-pools the subsampling
neighbourhood), and nearest upsampling. Neighbour index tensors come from
:mod:`b23d.model.point_pyramid` and are padded with the shadow index ``len(support)``.

Departures from the reference, on purpose:
- kernel points are one deterministic disposition (no random rotation and jitter per layer);
- the mean over neighbours divides by the number of *valid indices*; the reference counts neighbours
  whose features sum to more than zero, which depends on the features' signs;
- the kernel-point influences are geometry only and carry no gradient to the coordinates, so
  :class:`~b23d.model.point_backbone.KPConvFPN` computes them once per neighbourhood graph and shares
  them between the blocks on that graph (:meth:`KPConv.kernel_weights`).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

KERNEL_RATIO = 0.66  # KPConv: mean distance of the outer kernel points, as a fraction of the radius


@lru_cache(maxsize=8)
def _unit_kernel_disposition(num_points: int, candidates: int = 8, steps: int = 300) -> np.ndarray:
    """KPConv's kernel optimisation, made deterministic: one centre point fixed at the origin, the others
    repelling each other (potential 1/d) and attracted to the centre (5 |x|^2), by clipped gradient
    descent from seeded random starts; the lowest-energy candidate is rescaled so that the outer points
    sit at mean distance :data:`KERNEL_RATIO`. Returns (num_points, 3) float64, read-only.

    NumPy rather than torch: a few thousand tiny operations, which torch's thread pool slows down badly
    on a busy machine."""
    x = np.random.default_rng(0).uniform(-0.7, 0.7, (candidates, num_points, 3))
    x[:, 0] = 0.0
    off_diagonal = ~np.eye(num_points, dtype=bool)

    def distances(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        diff = points[:, :, None] - points[:, None]  # (B, K, K, 3) x_i - x_j
        return diff, np.sqrt(np.square(diff).sum(-1)) + ~off_diagonal  # diagonal set to 1, masked below

    step_size = 0.05
    for _ in range(steps):
        diff, dist = distances(x)
        grad = -(diff / dist[..., None] ** 3 * off_diagonal[..., None]).sum(2) + 10.0 * x  # dE/dx
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        move = np.minimum(step_size * norm, 0.05) * grad / (norm + 1e-12)
        move[:, 0] = 0.0  # the centre point stays
        x = x - move
        step_size *= 0.99
    _, dist = distances(x)
    energy = 0.5 * (off_diagonal / dist).sum((1, 2)) + 5.0 * np.square(x).sum((1, 2))
    best = x[np.argmin(energy)]  # (K, 3)
    best = best * (KERNEL_RATIO / np.linalg.norm(best[1:], axis=-1).mean())
    best.flags.writeable = False
    return best


def kernel_points(radius: float, num_points: int = 15) -> Tensor:
    """(num_points, 3) float32 rigid-KPConv kernel disposition for ``radius``; row 0 is the centre."""
    if num_points < 2:
        raise ValueError(f"kernel_size must be >= 2 (a centre and one outer point), got {num_points}")
    return torch.from_numpy(_unit_kernel_disposition(num_points) * radius).float()


def _pad_shadow(x: Tensor, value: float = 0.0) -> Tensor:
    """(N, C) -> (N + 1, C): append the shadow row indexed by N."""
    return torch.cat([x, x.new_full((1, x.shape[1]), value)], dim=0)


def _gather(feats: Tensor, indices: Tensor, fill: float = 0.0) -> Tensor:
    """Rows of ``feats`` padded with a shadow row of ``fill``: (N, C), (M, H) -> (M, H, C).

    ``index_select`` rather than advanced indexing: on the CPU its backward (index_add) is several
    times faster than index_put with accumulation."""
    padded = _pad_shadow(feats, fill)  # (N + 1, C)
    return padded.index_select(0, indices.reshape(-1)).view(*indices.shape, feats.shape[1])


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear correlation ``max(0, 1 - d / sigma)``.

    Args:
        in_channels, out_channels: feature widths.
        kernel_size: number of kernel points K (15).
        radius: conv radius; kernel points sit at mean distance 0.66 * radius from the centre.
        sigma: influence distance of a kernel point.
        bias: add a learned bias (the blocks normalise right after, so they leave it off).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.sigma = radius, sigma
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))  # (K, C_in, C_out)
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", kernel_points(radius, kernel_size))  # (K, 3)
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    @property
    def kernel_size(self) -> int:
        return self.weights.shape[0]

    @torch.no_grad()
    def kernel_weights(self, q_points: Tensor, s_points: Tensor, neighbor_indices: Tensor) -> Tensor:
        """Linear correlation ``max(0, 1 - |x - k| / sigma)`` of every neighbour offset ``x`` with every
        kernel point ``k``. Geometry only, so blocks on the same neighbourhoods share it; no gradient
        flows to the coordinates.

        Args:
            q_points: (M, 3) query points.
            s_points: (N, 3) support points.
            neighbor_indices: (M, H) int64 into the support, padded with N.

        Returns:
            (M, K, H) weights (a transposed view of an (M, H, K) tensor); zero for shadow neighbours.
        """
        # The shadow point sits far away, so every kernel point's influence on it is 0.
        offsets = _gather(s_points, neighbor_indices, fill=1e6) - q_points.unsqueeze(1)  # (M, H, 3)
        kernel = self.kernel_points.to(offsets.dtype)  # (K, 3)
        # |x - k|^2 = |x|^2 - 2 x.k + |k|^2 in one GEMM: [x, |x|^2, 1] . [-2k, 1, |k|^2]
        lifted = torch.cat(
            [offsets, offsets.square().sum(-1, keepdim=True), torch.ones_like(offsets[..., :1])], -1
        )
        lifted_kernel = torch.cat(
            [-2.0 * kernel, torch.ones_like(kernel[:, :1]), kernel.square().sum(-1, keepdim=True)], -1
        )
        with torch.autocast(offsets.device.type, enabled=False):  # the expansion cancels: keep fp32
            sq_distances = lifted.flatten(0, 1) @ lifted_kernel.t()  # (M * H, K)
        weights = sq_distances.clamp_(min=0.0).sqrt_().mul_(-1.0 / self.sigma).add_(1.0).clamp_(min=0.0)
        return weights.view(*neighbor_indices.shape, -1).transpose(1, 2)  # (M, K, H) view

    def forward(
        self,
        s_feats: Tensor,
        q_points: Tensor,
        s_points: Tensor,
        neighbor_indices: Tensor,
        kernel_weights: Tensor | None = None,
    ) -> Tensor:
        """
        Args:
            s_feats: (N, C_in) support features.
            q_points: (M, 3) query points.
            s_points: (N, 3) support points.
            neighbor_indices: (M, H) int64 into the support, padded with N.
            kernel_weights: (M, K, H) from :meth:`kernel_weights` of a KPConv with the same kernel and
                sigma on the same neighbourhoods, to skip recomputing it.

        Returns:
            (M, C_out) output features.
        """
        if kernel_weights is None:
            kernel_weights = self.kernel_weights(q_points, s_points, neighbor_indices)  # (M, K, H)

        # 1. Gather the neighbours' features; the shadow row is zeros.
        neighbor_feats = _gather(s_feats, neighbor_indices)  # (M, H, C_in)

        # 2. Influence-weighted sum of the neighbours' features, per kernel point.
        weighted = kernel_weights @ neighbor_feats  # (M, K, C_in)

        # 3. Apply every kernel point's weights: one matmul over (kernel point, input channel) pairs.
        out = weighted.flatten(1) @ self.weights.reshape(-1, self.out_channels)  # (M, C_out)

        # 4. Mean over the valid neighbours.
        num_valid = (neighbor_indices < len(s_feats)).sum(dim=1, keepdim=True).clamp(min=1)  # (M, 1)
        out = out / num_valid.to(out.dtype)
        if self.bias is not None:
            out = out + self.bias
        return out

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"radius={self.radius:g}, sigma={self.sigma:g}"
        )


class PointGroupNorm(nn.GroupNorm):
    """GroupNorm over the points of one cloud: (N, C) in and out.

    The group count is ``gcd(num_groups, num_channels)`` so narrow presets stay valid (32 groups on
    16 channels becomes 16 groups).
    """

    def __init__(self, num_groups: int, num_channels: int) -> None:
        super().__init__(math.gcd(num_groups, num_channels), num_channels)

    def forward(self, x: Tensor) -> Tensor:
        """(N, C) -> (N, C)."""
        out = F.group_norm(x.t().unsqueeze(0), self.num_groups, self.weight, self.bias, self.eps)  # (1, C, N)
        return out.squeeze(0).t()


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU(0.1) (the activation optional): (N, C_in) -> (N, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, group_norm: int, has_relu: bool = True) -> None:
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)
        self.norm = PointGroupNorm(group_norm, out_channels)
        self.leaky_relu = nn.LeakyReLU(0.1) if has_relu else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        """(N, C_in) -> (N, C_out)."""
        return self.leaky_relu(self.norm(self.mlp(x)))


class LastUnaryBlock(nn.Module):
    """The output projection: a plain linear layer, (N, C_in) -> (N, C_out)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """(N, C_in) -> (N, C_out)."""
        return self.mlp(x)


class ConvBlock(nn.Module):
    """The simple KPConv block: KPConv -> GroupNorm -> LeakyReLU(0.1)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        group_norm: int,
    ) -> None:
        super().__init__()
        self.kpconv = KPConv(in_channels, out_channels, kernel_size, radius, sigma)
        self.norm = PointGroupNorm(group_norm, out_channels)
        self.leaky_relu = nn.LeakyReLU(0.1)

    def forward(
        self,
        s_feats: Tensor,
        q_points: Tensor,
        s_points: Tensor,
        neighbor_indices: Tensor,
        kernel_weights: Tensor | None = None,
    ) -> Tensor:
        """(N, C_in) support features -> (M, C_out) query features; arguments as :meth:`KPConv.forward`."""
        x = self.kpconv(s_feats, q_points, s_points, neighbor_indices, kernel_weights)  # (M, C_out)
        return self.leaky_relu(self.norm(x))


class _MaxPool(torch.autograd.Function):
    """Neighbourhood max whose backward scatters (M, C) gradients straight to the winning rows, instead of
    autograd's dense (M, H, C) gradient followed by the gather's backward."""

    @staticmethod
    def forward(ctx, feats: Tensor, neighbor_indices: Tensor) -> Tensor:
        pooled, winner = _gather(feats, neighbor_indices).max(dim=1)  # (M, C), (M, C) position in H
        ctx.save_for_backward(neighbor_indices.gather(1, winner))  # (M, C) support row of each max
        ctx.num_points = len(feats)
        return pooled

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        (rows,) = ctx.saved_tensors
        padded = grad.new_zeros(ctx.num_points + 1, grad.shape[1]).scatter_add_(0, rows, grad)  # (N + 1, C)
        return padded[:-1], None


def maxpool(feats: Tensor, neighbor_indices: Tensor) -> Tensor:
    """Max over each neighbourhood, the shadow row counting as zeros: (N, C), (M, H) -> (M, C)."""
    return _MaxPool.apply(feats, neighbor_indices)


def nearest_upsample(feats: Tensor, upsample_indices: Tensor) -> Tensor:
    """Copy each fine point the features of its nearest coarse point; zeros where it has none.

    Args:
        feats: (N_coarse, C).
        upsample_indices: (N_fine, H) int64 into the coarse level, nearest first, padded with N_coarse.

    Returns:
        (N_fine, C).
    """
    return _gather(feats, upsample_indices[:, :1]).squeeze(1)


class ResidualBlock(nn.Module):
    """KPConv bottleneck: unary (C_in -> C_out / 4) -> KPConv -> GroupNorm -> LeakyReLU -> unary
    (-> C_out, no activation), plus the shortcut (max-pooled over the neighbourhood when ``strided``,
    projected when the widths differ), then LeakyReLU."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        group_norm: int,
        strided: bool = False,
    ) -> None:
        super().__init__()
        mid_channels = out_channels // 4
        if mid_channels < 1:
            raise ValueError(f"ResidualBlock: out_channels must be >= 4, got {out_channels}")
        self.strided = strided
        self.unary1 = (
            UnaryBlock(in_channels, mid_channels, group_norm)
            if in_channels != mid_channels
            else nn.Identity()
        )
        self.kpconv = KPConv(mid_channels, mid_channels, kernel_size, radius, sigma)
        self.norm_conv = PointGroupNorm(group_norm, mid_channels)
        self.unary2 = UnaryBlock(mid_channels, out_channels, group_norm, has_relu=False)
        self.unary_shortcut = (
            UnaryBlock(in_channels, out_channels, group_norm, has_relu=False)
            if in_channels != out_channels
            else nn.Identity()
        )
        self.leaky_relu = nn.LeakyReLU(0.1)

    def forward(
        self,
        s_feats: Tensor,
        q_points: Tensor,
        s_points: Tensor,
        neighbor_indices: Tensor,
        kernel_weights: Tensor | None = None,
    ) -> Tensor:
        """(N, C_in) support features -> (M, C_out) query features; arguments as :meth:`KPConv.forward`
        (for a strided block the queries are the next, coarser level and the neighbours its subsampling
        neighbourhoods)."""
        x = self.unary1(s_feats)  # (N, C_mid)
        x = self.kpconv(x, q_points, s_points, neighbor_indices, kernel_weights)  # (M, C_mid)
        x = self.unary2(self.leaky_relu(self.norm_conv(x)))  # (M, C_out)
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats  # (M, C_in)
        return self.leaky_relu(x + self.unary_shortcut(shortcut))  # (M, C_out)
