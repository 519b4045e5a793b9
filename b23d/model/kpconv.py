"""Rigid KPConv (Thomas et al., ICCV 2019) and the KPConv-FPN blocks, computed as 2D3D-MATR computes them.

The blocks and their submodule names are the reference's, so a 2D3D-MATR state dict loads unchanged:
``KPConvBlock`` (KPConv -> GroupNorm -> LeakyReLU), ``KPResidualBlock`` (unary -> KPConv block -> unary,
plus a shortcut that max-pools the neighbourhood when strided), ``UnaryBlock`` (Linear -> GroupNorm ->
LeakyReLU) and inverse-squared-distance interpolation for the decoder. GroupNorm groups and the LeakyReLU
slope follow :mod:`b23d.model.norm`. Neighbour index tensors come from :mod:`b23d.model.point_pyramid` and
are padded with the index ``len(support)``.

Reference semantics that are easy to miss (docs/REFERENCE.md):

- every KPConv layer has its own kernel points (a random rotation about z and a small jitter of one
  optimised disposition), stored as a buffer so that imported weights keep them;
- padding neighbours sit at 1e6 (no kernel point reaches them) with zero features;
- the sum over neighbours is divided by the number of neighbours whose *input feature row sums to more
  than zero* (at least 1), and the bias is added after that division;
- the strided shortcut is a max over the subsampling neighbourhood in which padding entries count as zero
  rows.
"""

from __future__ import annotations

import math
import warnings
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor, nn

from b23d.model.norm import group_norm, leaky_relu
from b23d.precision import full_precision

KERNEL_RATIO = 0.66  # KPConv: mean distance of the outer kernel points, as a fraction of the radius
KERNEL_JITTER = 0.01  # std of the Gaussian jitter of each kernel point, as a fraction of the radius
PADDING_DISTANCE = 1e6  # where padding neighbours sit: beyond every kernel point's influence
INTERPOLATION_EPS = 1e-8  # of the decoder's inverse-squared-distance weights and their normalisation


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


def kernel_points(radius: float, num_points: int = 15, generator: torch.Generator | None = None) -> Tensor:
    """One KPConv layer's kernel: the fixed-centre disposition, jittered and rotated about z at random.

    As KPConv's ``load_kernels`` (fixed centre): add Gaussian noise of std ``KERNEL_JITTER``, scale by
    ``radius``, rotate by a uniform angle about z. The randomness comes from torch's generator (the
    global one unless ``generator`` is given), so a model built after ``torch.manual_seed`` is
    reproducible. An imported model loads its kernel points instead.

    Returns:
        (num_points, 3) float32 on the CPU; row 0 is the (jittered) centre.
    """
    if num_points < 2:
        raise ValueError(f"kernel_size must be >= 2 (a centre and one outer point), got {num_points}")
    # On the CPU explicitly, so that a model built under a meta / CUDA default device draws the same.
    cpu = torch.device("cpu")
    unit = torch.from_numpy(_unit_kernel_disposition(num_points).copy())  # (K, 3) float64
    theta = float(torch.rand((), generator=generator, dtype=torch.float64, device=cpu)) * 2.0 * math.pi
    c, s = math.cos(theta), math.sin(theta)
    rotation = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64, device=cpu)
    noise = torch.randn(num_points, 3, generator=generator, dtype=torch.float64, device=cpu) * KERNEL_JITTER
    return (((unit + noise) * radius) @ rotation).float()


def _pad(x: Tensor, value: float = 0.0) -> Tensor:
    """(N, C) -> (N + 1, C): append the padding row indexed by N."""
    return torch.cat([x, x.new_full((1, x.shape[1]), value)], dim=0)


def _gather(feats: Tensor, indices: Tensor, fill: float = 0.0) -> Tensor:
    """Rows of ``feats`` with a padding row of ``fill``: (N, C), (M, H) -> (M, H, C).

    ``index_select`` rather than advanced indexing: on the CPU its backward (index_add) is several
    times faster than index_put with accumulation."""
    padded = _pad(feats, fill)  # (N + 1, C)
    return padded.index_select(0, indices.reshape(-1)).view(*indices.shape, feats.shape[1])


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear correlation ``max(0, 1 - d / sigma)``.

    State: ``weights`` (K, C_in, C_out), ``bias`` (C_out,) and the buffer ``kernel_points`` (K, 3).

    Args:
        in_channels, out_channels: feature widths.
        kernel_size: number of kernel points K (15).
        radius: conv radius; the outer kernel points sit at mean distance 0.66 * radius from the centre.
        sigma: influence distance of a kernel point.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float
    ) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.radius, self.sigma = radius, sigma
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))  # (K, C_in, C_out)
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.register_buffer("kernel_points", kernel_points(radius, kernel_size))  # (K, 3)
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    @property
    def kernel_size(self) -> int:
        return self.weights.shape[0]

    @torch.no_grad()
    def kernel_weights(self, q_points: Tensor, s_points: Tensor, neighbor_indices: Tensor) -> Tensor:
        """Influence ``max(0, 1 - |x - k| / sigma)`` of each kernel point ``k`` on each neighbour offset.

        Differences are taken explicitly (no |x|^2 - 2 x.k + |k|^2 expansion): the expansion cancels
        badly near a kernel point and would move the result off the reference's. Geometry only: no
        gradient flows to the coordinates.

        Args:
            q_points: (M, 3) query points.
            s_points: (N, 3) support points.
            neighbor_indices: (M, H) int64 into the support, padded with N.

        Returns:
            (M, K, H) influences, contiguous; zero for padding neighbours.
        """
        neighbors = _gather(s_points, neighbor_indices, PADDING_DISTANCE)  # (M, H, 3)
        # One contiguous (M, H) plane per axis: broadcasting from the strided (M, H, 3) view cost 3x more.
        offsets = (neighbors - q_points.unsqueeze(1)).permute(2, 0, 1).contiguous()  # (3, M, H)
        kernel = self.kernel_points.to(offsets.dtype)  # (K, 3)
        with torch.autocast(offsets.device.type, enabled=False):
            # Per axis, straight into the (M, K, H) layout the matmul wants: (dx^2 + dy^2) + dz^2, as the
            # reference sums its (M, H, K, 3) differences, but about 3x faster than reducing that tensor.
            axes = [offsets[i, :, None, :] - kernel[:, i, None] for i in range(3)]  # 3 x (M, K, H)
            weights = (axes[0].square_() + axes[1].square_()).add_(axes[2].square_())  # squared distances
        # 1 - d / sigma, clamped at 0, in place and with the reference's operations (bit for bit).
        return weights.sqrt_().div_(self.sigma).neg_().add_(1.0).clamp_(min=0.0)  # (M, K, H)

    def forward(
        self, s_feats: Tensor, q_points: Tensor, s_points: Tensor, neighbor_indices: Tensor
    ) -> Tensor:
        """
        Args:
            s_feats: (N, C_in) support features.
            q_points: (M, 3) query points.
            s_points: (N, 3) support points.
            neighbor_indices: (M, H) int64 into the support, padded with N.

        Returns:
            (M, C_out) output features.
        """
        kernel_weights = self.kernel_weights(q_points, s_points, neighbor_indices)  # (M, K, H)
        kernel_weights = kernel_weights.to(s_feats.dtype)

        # 1. Gather the neighbours' features; the padding row is zeros.
        neighbor_feats = _gather(s_feats, neighbor_indices)  # (M, H, C_in)

        # 2. Influence-weighted sum of the neighbours' features, per kernel point.
        weighted = kernel_weights @ neighbor_feats  # (M, K, C_in)

        # 3. Every kernel point's weights at once: one matmul over (kernel point, input channel) pairs.
        out = weighted.flatten(1) @ self.weights.reshape(-1, self.out_channels)  # (M, C_out)

        # 4. The reference's normalisation: neighbours whose feature row sums to > 0, at least one.
        num_active = (neighbor_feats.detach().sum(-1) > 0).sum(-1, keepdim=True).clamp(min=1)  # (M, 1)
        return out / num_active.to(out.dtype) + self.bias

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"radius={self.radius:g}, sigma={self.sigma:g}"
        )


class PointGroupNorm(nn.Module):
    """GroupNorm over the points of one cloud, treated as a single sample: (N, C) in and out.

    Each group's statistics run over all N points and the group's channels. The inner ``norm`` is an
    :class:`~torch.nn.GroupNorm` with the reference's group count (state-dict names ``norm.weight`` /
    ``norm.bias``, as in the reference).
    """

    def __init__(self, num_channels: int) -> None:
        super().__init__()
        self.norm = group_norm(num_channels)

    def forward(self, x: Tensor) -> Tensor:
        """(N, C) -> (N, C)."""
        return self.norm(x.t().unsqueeze(0)).squeeze(0).t()  # via (1, C, N)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU (the activation optional): (N, C_in) -> (N, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, has_relu: bool = True) -> None:
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)
        self.norm = PointGroupNorm(out_channels)
        self.leaky_relu = leaky_relu() if has_relu else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        """(N, C_in) -> (N, C_out)."""
        return self.leaky_relu(self.norm(self.mlp(x)))


class KPConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU: (N, C_in) support features -> (M, C_out) query features."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float
    ) -> None:
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, kernel_size, radius, sigma)
        self.norm = PointGroupNorm(out_channels)
        self.leaky_relu = leaky_relu()

    def forward(
        self, s_feats: Tensor, q_points: Tensor, s_points: Tensor, neighbor_indices: Tensor
    ) -> Tensor:
        """(N, C_in) -> (M, C_out); arguments as :meth:`KPConv.forward`."""
        return self.leaky_relu(self.norm(self.conv(s_feats, q_points, s_points, neighbor_indices)))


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
    """Max over each neighbourhood, padding entries counting as zero rows: (N, C), (M, H) -> (M, C)."""
    return _MaxPool.apply(feats, neighbor_indices)


class _WeightedRows(torch.autograd.Function):
    """``out[m] = sum_h w[m, h] x[cols[m, h]]`` as a sparse (M, N) matrix times ``x``, both ways.

    Gathering the (M, H, C) neighbour features first, as the reference does, costs ~10x more on the CPU
    at the decoder's widths (a (2939, 35, 512) gather at the golden size). Every row has H entries, so
    the forward matrix is CSR without sorting; the backward uses its transpose in COO form."""

    @staticmethod
    def forward(ctx, x: Tensor, cols: Tensor, values: Tensor) -> Tensor:
        ctx.save_for_backward(cols, values)
        ctx.num_cols, ctx.dtype = len(x), x.dtype
        num_rows, width = cols.shape
        crow = torch.arange(0, num_rows * width + 1, width, device=cols.device)
        with warnings.catch_warnings():  # torch flags sparse CSR as beta; matmul with it is stable
            warnings.simplefilter("ignore", UserWarning)
            matrix = torch.sparse_csr_tensor(
                crow, cols.flatten(), values.flatten(), (num_rows, len(x)), check_invariants=False
            )
        # In float32 whatever autocast made of x: the sparse kernels have no bf16 version, and the
        # interpolation weights are float32 anyway.
        with full_precision(x.device):
            return (matrix @ x.float()).to(x.dtype)  # (M, C)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:
        cols, values = ctx.saved_tensors
        rows = torch.arange(len(cols), device=cols.device).repeat_interleave(cols.shape[1])
        transposed = torch.sparse_coo_tensor(
            torch.stack([cols.flatten(), rows]),
            values.flatten(),
            (ctx.num_cols, len(grad)),
            check_invariants=False,
        )
        with full_precision(grad.device):
            return torch.sparse.mm(transposed, grad.float().contiguous()).to(ctx.dtype), None, None


def knn_interpolate(q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor) -> Tensor:
    """Inverse-squared-distance interpolation over every (non-padding) neighbour, as the reference decoder.

    Weight of neighbour j: ``1 / (d_j^2 + 1e-8)``, normalised by ``sum_j w_j + 1e-8``. A query without
    neighbours gets zeros.

    Args:
        q_points: (M, 3) fine (query) points.
        s_points: (N, 3) coarse (support) points.
        s_feats: (N, C) coarse features.
        neighbor_indices: (M, H) int64 into the support, padded with N (the pyramid's ``upsampling``).

    Returns:
        (M, C) interpolated features.
    """
    with torch.no_grad():
        valid = neighbor_indices < len(s_points)  # (M, H)
        sq_distances = (
            (_gather(s_points, neighbor_indices) - q_points.unsqueeze(1)).square().sum(-1)
        )  # (M, H)
        weights = valid.to(sq_distances.dtype) / (sq_distances + INTERPOLATION_EPS)  # (M, H)
        weights = weights / (weights.sum(dim=1, keepdim=True) + INTERPOLATION_EPS)
        cols = neighbor_indices.clamp(max=len(s_points) - 1)  # padding: weight 0 on row N - 1, no compaction
    return _WeightedRows.apply(s_feats, cols, weights.float())


class KPResidualBlock(nn.Module):
    """KPConv bottleneck: unary (C_in -> C_out / 4) -> KPConv block -> unary (-> C_out, no activation),
    plus the shortcut (max-pooled over the neighbourhood when ``strided``, projected by a unary without
    activation when the widths differ), then LeakyReLU. Identity stands in for a unary whose widths
    already agree, as in the reference."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        strided: bool = False,
    ) -> None:
        super().__init__()
        mid_channels = out_channels // 4
        if mid_channels < 1:
            raise ValueError(f"KPResidualBlock: out_channels must be >= 4, got {out_channels}")
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid_channels) if in_channels != mid_channels else nn.Identity()
        self.conv = KPConvBlock(mid_channels, mid_channels, kernel_size, radius, sigma)
        self.unary2 = UnaryBlock(mid_channels, out_channels, has_relu=False)
        self.unary_shortcut = (
            UnaryBlock(in_channels, out_channels, has_relu=False)
            if in_channels != out_channels
            else nn.Identity()
        )
        self.leaky_relu = leaky_relu()

    def forward(
        self, s_feats: Tensor, q_points: Tensor, s_points: Tensor, neighbor_indices: Tensor
    ) -> Tensor:
        """(N, C_in) support features -> (M, C_out) query features; arguments as :meth:`KPConv.forward`
        (a strided block's queries are the next, coarser level and its neighbours the subsampling
        neighbourhoods)."""
        x = self.unary1(s_feats)  # (N, C_mid)
        x = self.conv(x, q_points, s_points, neighbor_indices)  # (M, C_mid)
        x = self.unary2(x)  # (M, C_out)
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats  # (M, C_in)
        return self.leaky_relu(x + self.unary_shortcut(shortcut))  # (M, C_out)


__all__ = [
    "KERNEL_RATIO",
    "KPConv",
    "KPConvBlock",
    "KPResidualBlock",
    "PointGroupNorm",
    "UnaryBlock",
    "kernel_points",
    "knn_interpolate",
    "maxpool",
]
