"""Adversarial Modal Alignment Module (AMAM): gradient reversal + a domain classifier (training only).

The transformer's image tokens (label 1) and point nodes (label 0) pass a gradient reversal layer into a
three-layer classifier ``{128, 64, 2}``. Minimising the classifier's cross-entropy trains the classifier
to tell the modalities apart while the reversed gradient ``-lambda dL_d/dx`` trains everything upstream
to make them indistinguishable. (The released code never adds L_d to the loss it backpropagates, so
AMAM has no effect there; docs/DESIGN.md section 4.) A two-logit softmax cross-entropy equals the paper's
binary cross-entropy on ``d = softmax(logits)[1]``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from b23d.model.container import TensorContainer

IMAGE_LABEL = 1
POINT_LABEL = 0


class _ReverseGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, lambda_: float) -> torch.Tensor:
        ctx.lambda_ = lambda_
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return -ctx.lambda_ * grad, None


def reverse_gradient(x: torch.Tensor, lambda_: float) -> torch.Tensor:
    """Identity forward; multiplies the incoming gradient by ``-lambda_`` backward."""
    return _ReverseGradient.apply(x, lambda_)


class GradientReversal(nn.Module):
    """Gradient reversal layer (GRL) with coefficient ``lambda_`` (paper: best in 0.001-0.1)."""

    def __init__(self, lambda_: float = 0.01) -> None:
        super().__init__()
        self.lambda_ = lambda_

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., C) -> (..., C), unchanged."""
        return reverse_gradient(x, self.lambda_)

    def extra_repr(self) -> str:
        return f"lambda_={self.lambda_}"


class DomainClassifier(nn.Sequential):
    """Linear layers input_dim -> *hidden_dims -> 2, ReLU between (paper: 128, 64, 2): (N, C) -> (N, 2)."""

    def __init__(self, input_dim: int, hidden_dims: Sequence[int] = (128, 64)) -> None:
        widths = [input_dim, *hidden_dims]
        layers: list[nn.Module] = []
        for w_in, w_out in itertools.pairwise(widths):
            layers += [nn.Linear(w_in, w_out), nn.ReLU()]
        super().__init__(*layers, nn.Linear(widths[-1], 2))


@dataclass
class AMAMOutput(TensorContainer):
    logits: torch.Tensor  # (Ni + Np, 2) image tokens first, then point nodes
    labels: torch.Tensor  # (Ni + Np,) int64: 1 = image, 0 = point
    accuracy: torch.Tensor  # () float, fraction classified correctly (no gradient)


def domain_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """L_d: mean cross-entropy of (N, 2) domain logits against (N,) labels -> scalar."""
    return F.cross_entropy(logits, labels)


class AMAM(nn.Module):
    """Gradient reversal then domain classification of image vs point features.

    Args:
        input_dim: feature width D of the transformer outputs.
        grl_lambda: gradient reversal coefficient lambda.
        hidden_dims: classifier hidden widths (paper: 128, 64).
    """

    def __init__(
        self, input_dim: int, grl_lambda: float = 0.01, hidden_dims: Sequence[int] = (128, 64)
    ) -> None:
        super().__init__()
        self.grl = GradientReversal(grl_lambda)
        self.classifier = DomainClassifier(input_dim, hidden_dims)

    def forward(self, img_feats: torch.Tensor, pts_feats: torch.Tensor) -> AMAMOutput:
        """Classify each feature's modality through the GRL.

        Args:
            img_feats: (Ni, D) image tokens f_i'.
            pts_feats: (Np, D) point nodes f_p'.

        Returns:
            :class:`AMAMOutput`; ``domain_loss(out.logits, out.labels)`` is L_d.
        """
        feats = self.grl(torch.cat([img_feats, pts_feats]))  # (Ni + Np, D)
        logits = self.classifier(feats)  # (Ni + Np, 2)
        labels = torch.cat(
            [
                torch.full((img_feats.shape[0],), IMAGE_LABEL, dtype=torch.long, device=logits.device),
                torch.full((pts_feats.shape[0],), POINT_LABEL, dtype=torch.long, device=logits.device),
            ]
        )  # (Ni + Np,)
        with torch.no_grad():
            accuracy = (logits.argmax(dim=-1) == labels).float().mean()
        return AMAMOutput(logits, labels, accuracy)
