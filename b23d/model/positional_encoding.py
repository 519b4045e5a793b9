"""Fourier positional embeddings of normalised pixel coordinates (2D) and centred 3D points.

``gamma(x) = [x, sin(2^k pi x), cos(2^k pi x)]_{k < L}`` per coordinate (NeRF style, L = 10 as in
2D3D-MATR), followed by a linear projection to the transformer width.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def normalize_pixel_coordinates(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(N, 2) pixel coordinates (u, v) -> (N, 2) in [-1, 1] (image borders at +-1, as grid_sample's
    ``align_corners=False``; integer coordinates are pixel centres, see :mod:`b23d.geometry`)."""
    size = uv.new_tensor([width, height])
    return (2.0 * uv + 1.0) / size - 1.0


class FourierEmbedding(nn.Module):
    """(N, d) coordinates -> (N, d * (2 L + 1)) Fourier features (input, then sin and cos per frequency)."""

    def __init__(self, num_frequencies: int = 10) -> None:
        super().__init__()
        self.num_frequencies = num_frequencies
        freqs = math.pi * 2.0 ** torch.arange(num_frequencies, dtype=torch.float32)
        self.register_buffer("frequencies", freqs, persistent=False)

    def output_dim(self, input_dim: int) -> int:
        return input_dim * (2 * self.num_frequencies + 1)

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        """(N, d) -> (N, d * (2 L + 1))."""
        angles = coords[..., None] * self.frequencies.to(coords.dtype)  # (N, d, L)
        return torch.cat([coords, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)


class PositionalEncoding(nn.Module):
    """Fourier embedding of ``input_dim``-d coordinates projected to ``output_dim`` channels.

    ``center=True`` subtracts the coordinates' mean first (the 3D points: translation-invariant
    embedding); pixel coordinates are expected already normalised (:func:`normalize_pixel_coordinates`).
    """

    def __init__(
        self, input_dim: int, output_dim: int, num_frequencies: int = 10, center: bool = False
    ) -> None:
        super().__init__()
        self.center = center
        self.embedding = FourierEmbedding(num_frequencies)
        self.proj = nn.Linear(self.embedding.output_dim(input_dim), output_dim)

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        """(N, input_dim) -> (N, output_dim)."""
        if self.center and coords.shape[0] > 0:
            coords = coords - coords.mean(dim=0, keepdim=True)
        return self.proj(self.embedding(coords))  # (N, D)
