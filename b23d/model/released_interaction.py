"""The released code's interaction stage (``crosstransformer``): one shared module, called once per level.

It is built like the 2D3D-MATR fusion transformer (:class:`b23d.model.transformer.CrossModalTransformer`:
input projections, positional embeddings, one layer per block, a shared output projection) and holds the
same tensors, so the released ``crosstransformer.*`` state dict loads under the transformer's renaming.
Its forward skips the input projections and the positional embeddings (their 8 tensors are stored and
never used) and runs every block as a cross block: the image tokens attend to the points, then the points
attend to the updated image tokens; the shared output projection ends it.

The released UHMM calls it with the same weights on each level: ``q2 = f(level-0 tokens, q1)``,
``q3 = f(level-1 tokens, q2)`` (RGB-D V2 at test: ``q4 = f(raw level-2 tokens, q3)``), keeping the point
output only.
"""

from __future__ import annotations

import torch

from b23d.model.transformer import CrossModalTransformer


class SharedCrossInteraction(CrossModalTransformer):
    """All-cross blocks plus the shared output projection; same constructor as its parent."""

    def forward(self, img_tokens: torch.Tensor, pts_feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[override]
        """One call of the released ``crosstransformer``.

        Args:
            img_tokens: (Ni, D) image tokens of one level (sampled or raw).
            pts_feats: (Np, D) point node features (q_k, not normalised).

        Returns:
            img: (Ni, D) (the released model discards it) and pts: (Np, D) q_{k+1}, not normalised.
        """
        img, pts = img_tokens, pts_feats
        for layer in self.layers:
            img = layer(img, pts)  # (Ni, D) image <- points
            pts = layer(pts, img)  # (Np, D) points <- the just-updated image tokens
        return self.out_proj(img), self.out_proj(pts)  # (Ni, D), (Np, D)


__all__ = ["SharedCrossInteraction"]
