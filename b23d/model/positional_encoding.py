"""Fourier positional embeddings of the coarse image grid (2D) and the centred point nodes (3D).

As 2D3D-MATR: ``gamma(x) = [x, sin(2^0 x), cos(2^0 x), sin(2^1 x), cos(2^1 x), ...]`` with L = 10
frequencies and no pi, each sin / cos taken of all coordinates at once (42 values for pixels, 63 for
points), then a linear projection to the transformer width. Image token positions are the coarse grid
as a ``linspace(0, 1)`` meshgrid in (row, col) order, both ends included; point positions are the nodes
minus their mean (docs/REFERENCE.md).
"""

from __future__ import annotations

import torch
from torch import nn


def _on_default_device(values: torch.Tensor) -> torch.Tensor:
    # Constants are computed on the CPU, then moved: arange / linspace on the meta device (the shape check
    # of b23d.state_shapes.expected_state_shapes) run through Python decompositions that take ~5 s to load.
    return values.to(torch.get_default_device())


def grid_coordinates(rows: int, cols: int) -> torch.Tensor:
    """(rows * cols, 2) row-major (row, col) positions of a token grid, each axis ``linspace(0, 1)``."""
    axes = (torch.linspace(0, 1, rows, device="cpu"), torch.linspace(0, 1, cols, device="cpu"))
    r, c = torch.meshgrid(*axes, indexing="ij")
    return _on_default_device(torch.stack([r, c], dim=-1).reshape(-1, 2))


class FourierEmbedding(nn.Module):
    """(N, d) coordinates -> (N, d * (2 L + 1)): the input, then sin and cos of every frequency in turn."""

    def __init__(self, num_frequencies: int = 10) -> None:
        super().__init__()
        self.num_frequencies = num_frequencies
        self.register_buffer(
            "frequencies",
            _on_default_device(2.0 ** torch.arange(num_frequencies, dtype=torch.float32, device="cpu")),
            persistent=False,
        )

    def output_dim(self, input_dim: int) -> int:
        return input_dim * (2 * self.num_frequencies + 1)

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        """(N, d) -> (N, d * (2 L + 1))."""
        angles = coords[:, None, :] * self.frequencies.to(coords.dtype)[None, :, None]  # (N, L, d)
        waves = torch.stack([angles.sin(), angles.cos()], dim=2)  # (N, L, 2, d)
        return torch.cat([coords, waves.flatten(1)], dim=-1)


class PositionalEncoding(nn.Module):
    """Fourier embedding of ``input_dim``-d coordinates projected to ``output_dim`` channels.

    ``center=True`` subtracts the coordinates' mean first (the point nodes: a translation-invariant
    embedding); grid coordinates come from :func:`grid_coordinates`.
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
