"""Self / cross attention between image patch tokens and point-cloud nodes (as in 2D3D-MATR).

Both modalities are projected to ``hidden_dim`` and get a Fourier positional embedding (the coarse grid's
``linspace(0, 1)`` coordinates, centred 3D nodes); then blocks ``("self", "cross") x 3`` and one output
projection shared by both modalities. Each block is one post-norm layer (multi-head attention, then a 2x
feed-forward) whose weights both modalities share, as in 2D3D-MATR. A self block updates the image tokens,
then the point tokens; a cross block updates the image tokens from the points, then the point tokens from
the *already updated* image tokens (the reference's order, docs/REFERENCE.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from b23d.model.positional_encoding import PositionalEncoding

BLOCK_KINDS = ("self", "cross")


class MultiHeadAttention(nn.Module):
    """softmax(Q K^T / sqrt(d_k)) V with Q from ``query`` and K, V from ``source``, ``num_heads`` heads."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"num_heads: {num_heads} does not divide the feature width {dim}")
        self.num_heads = num_heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        # (N, D) -> (1, H, N, D / H): 4-D inputs reach the fused (flash) kernels, on the CPU too.
        return x.unflatten(-1, (self.num_heads, -1)).transpose(0, 1)[None]

    def forward(self, query: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """(Nq, D) queries attend to (Ns, D) sources -> (Nq, D). No sources gives zeros."""
        if source.shape[0] == 0:
            return query.new_zeros(query.shape)
        q, k, v = (
            self._split(self.q_proj(query)),
            self._split(self.k_proj(source)),
            self._split(self.v_proj(source)),
        )
        out = F.scaled_dot_product_attention(q, k, v)[0]  # (H, Nq, D / H)
        return self.out_proj(out.transpose(0, 1).flatten(-2))  # (Nq, D)


class AttentionLayer(nn.Module):
    """Post-norm residual attention: ``LN(x + Dropout(MHA(x, source)))``."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.attention = MultiHeadAttention(dim, num_heads)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """(N, D), (Ns, D) -> (N, D)."""
        return self.norm(x + self.dropout(self.attention(x, source)))


class FeedForward(nn.Module):
    """Post-norm residual MLP ``LN(x + Dropout(W2 ReLU(W1 x)))``, hidden layer ``ratio`` times wider."""

    def __init__(self, dim: int, ratio: int = 2, dropout: float = 0.0) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, ratio * dim), nn.ReLU(), nn.Linear(ratio * dim, dim))
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N, D)."""
        return self.norm(x + self.dropout(self.mlp(x)))


class TransformerLayer(nn.Module):
    """Attention layer then feed-forward: one self or cross block for one modality."""

    def __init__(self, dim: int, num_heads: int, ffn_ratio: int = 2, dropout: float = 0.0) -> None:
        super().__init__()
        self.attention = AttentionLayer(dim, num_heads, dropout)
        self.feed_forward = FeedForward(dim, ffn_ratio, dropout)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """(N, D), (Ns, D) -> (N, D)."""
        return self.feed_forward(self.attention(x, source))


class CrossModalTransformer(nn.Module):
    """Project, positionally encode and jointly refine image patch tokens and point-cloud nodes.

    Args:
        image_input_dim: channels of the coarse image features (4 * image base width).
        point_input_dim: channels of the coarse point features.
        hidden_dim: transformer width D (paper size: 256).
        num_heads: attention heads.
        blocks: sequence of "self" / "cross".
        ffn_ratio: feed-forward hidden width as a multiple of D.
        dropout: dropout in attention and feed-forward residual branches.
        num_frequencies: Fourier frequencies L of the positional embeddings.
    """

    def __init__(
        self,
        image_input_dim: int,
        point_input_dim: int,
        hidden_dim: int = 256,
        num_heads: int = 4,
        blocks: Sequence[str] = ("self", "cross") * 3,
        ffn_ratio: int = 2,
        dropout: float = 0.0,
        num_frequencies: int = 10,
    ) -> None:
        super().__init__()
        bad = [kind for kind in blocks if kind not in BLOCK_KINDS]
        if bad:
            raise ValueError(f"blocks: unknown block kind(s) {bad}; expected 'self' or 'cross'")
        self.blocks = tuple(blocks)
        self.hidden_dim = hidden_dim
        self.image_proj = nn.Linear(image_input_dim, hidden_dim)
        self.point_proj = nn.Linear(point_input_dim, hidden_dim)
        self.image_pos = PositionalEncoding(2, hidden_dim, num_frequencies)
        self.point_pos = PositionalEncoding(3, hidden_dim, num_frequencies, center=True)
        self.layers = nn.ModuleList(
            TransformerLayer(hidden_dim, num_heads, ffn_ratio, dropout) for _ in self.blocks
        )
        self.out_proj = nn.Linear(hidden_dim, hidden_dim)

    def forward(
        self,
        img_feats: torch.Tensor,
        img_coords: torch.Tensor,
        pts_feats: torch.Tensor,
        pts_coords: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine both token sets.

        Args:
            img_feats: (Ni, Ci) coarse image patch features.
            img_coords: (Ni, 2) token positions on the coarse grid
                (:func:`b23d.model.positional_encoding.grid_coordinates`).
            pts_feats: (Np, Cp) coarse point (node) features.
            pts_coords: (Np, 3) node positions in metres; centred here before the embedding.

        Returns:
            img: (Ni, D) and pts: (Np, D).
        """
        # 1. Common width plus positional embeddings.
        img = self.image_proj(img_feats) + self.image_pos(img_coords)  # (Ni, D)
        pts = self.point_proj(pts_feats) + self.point_pos(pts_coords)  # (Np, D)
        # 2. Self / cross blocks.
        for kind, layer in zip(self.blocks, self.layers, strict=True):
            if kind == "self":
                img, pts = layer(img, img), layer(pts, pts)
            else:
                img = layer(img, pts)
                pts = layer(pts, img)  # attends to the image tokens this block just updated
        # 3. Shared output projection.
        return self.out_proj(img), self.out_proj(pts)  # (Ni, D), (Np, D)
