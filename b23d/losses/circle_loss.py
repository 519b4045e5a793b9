"""The general circle loss (Sun et al. 2020) on feature distances, as the paper's L_coarse and L_fine use it.

For an anchor ``i`` (a row, then a column, of the distance matrix) with positives ``P_i`` and negatives
``N_i`` (the paper's Discussion)::

    L_i = 1/gamma * log(1 + sum_{j in P_i} exp(b_p^ij (d_ij - m_p)) * sum_{k in N_i} exp(b_n^ik (m_n - d_ik)))
    b_p^ij = gamma * lambda_p^ij * max(d_ij - o_p, 0),    b_n^ik = gamma * lambda_n^ik * max(o_n - d_ik, 0)

(``b`` is the paper's ``beta``) with margins ``m_p, m_n``, optima ``o_p, o_n`` (equal to the margins in
2D3D-MATR) and per-pair scales ``lambda`` (sqrt(overlap) for coarse positives, Predator / GeoTransformer).
As in GeoTransformer and 2D3D-MATR the weights ``b`` carry no gradient, anchors need at least one positive
and one negative, and the loss is the mean over valid rows averaged with the mean over valid columns.

One deliberate difference: their ``logsumexp`` runs over the whole row, so every entry outside the
positive (negative) set adds ``exp(0) = 1`` to the positive (negative) sum. We sum over the sets only, as
the formula says; ``reference_padding=True`` restores their behaviour.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from b23d.config import CircleLossConfig

# Logit of entries outside a set: exp() underflows to 0, and unlike -inf keeps gradients finite.
_OUTSIDE = -1e4


def _directional(
    positive_logits: torch.Tensor, negative_logits: torch.Tensor, valid: torch.Tensor, dim: int, scale: float
) -> torch.Tensor | None:
    """Mean over the valid anchors along ``dim`` of softplus(lse_pos + lse_neg) / gamma; None if none."""
    if not bool(valid.any()):
        return None
    lse = torch.logsumexp(positive_logits, dim=dim) + torch.logsumexp(negative_logits, dim=dim)  # (A,)
    return (F.softplus(lse) / scale)[valid].mean()


def circle_loss(
    distances: torch.Tensor,
    positive_mask: torch.Tensor,
    negative_mask: torch.Tensor,
    config: CircleLossConfig,
    positive_scales: torch.Tensor | None = None,
    negative_scales: torch.Tensor | None = None,
    *,
    reference_padding: bool = False,
    columns: bool = True,
) -> torch.Tensor:
    """Weighted circle loss in both directions of an (R, C) distance matrix.

    Args:
        distances: (R, C) feature distances (coarse: L2, fine: squared L2).
        positive_mask, negative_mask: (R, C) bool; entries in neither set are ignored.
        config: margins, optima and log-scale gamma.
        positive_scales, negative_scales: (R, C) lambda factors (default 1).
        reference_padding: count entries outside a set as exp(0) = 1, as GeoTransformer's code does.
        columns: also average over the columns as anchors; False when a column is not one entity (each row
            has its own candidates, :mod:`b23d.losses.fine_patch_loss`).

    Returns:
        () scalar; 0 (still attached to the graph, never NaN) when no row or column has both a positive
        and a negative.
    """
    if positive_mask.shape != distances.shape or negative_mask.shape != distances.shape:
        raise ValueError(
            f"circle_loss: masks {tuple(positive_mask.shape)} / {tuple(negative_mask.shape)} must match "
            f"distances {tuple(distances.shape)}"
        )
    scale = config.log_scale
    positive_weights = (distances - config.positive_optimal).clamp_min(0.0)  # (R, C)
    negative_weights = (config.negative_optimal - distances).clamp_min(0.0)
    if positive_scales is not None:
        positive_weights = positive_weights * positive_scales
    if negative_scales is not None:
        negative_weights = negative_weights * negative_scales
    outside = 0.0 if reference_padding else _OUTSIDE
    positive_logits = (scale * positive_weights.detach() * (distances - config.positive_margin)).masked_fill(
        ~positive_mask, outside
    )  # (R, C)
    negative_logits = (scale * negative_weights.detach() * (config.negative_margin - distances)).masked_fill(
        ~negative_mask, outside
    )

    valid_rows = positive_mask.any(dim=1) & negative_mask.any(dim=1)  # (R,)
    valid_cols = positive_mask.any(dim=0) & negative_mask.any(dim=0) & columns  # (C,)
    terms = [
        term
        for term in (
            _directional(positive_logits, negative_logits, valid_rows, 1, scale),
            _directional(positive_logits, negative_logits, valid_cols, 0, scale),
        )
        if term is not None
    ]
    if not terms:
        return distances.flatten()[:0].sum()  # zero with a graph, even if distances hold NaN
    return torch.stack(terms).mean()


__all__ = ["circle_loss"]
