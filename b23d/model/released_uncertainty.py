"""The released code's uncertainty estimation layer: one diagonal Gaussian per pyramid level.

What Czx-ustc/B23Dnet@034054b computes for level l (docs/REFERENCE.md, "The released code"):

1. Mean: the level map's per-channel global mean, ``mu1 = map.mean(dim=[1, 2])`` -> (D,).
2. Variance: a convolution whose kernel is the whole map (``i0_conv``: (24, 32), ``i1_conv``: (12, 16), no
   padding, bias initialised to zero), so one vector per level: ``act(conv(map)) + 1e-6`` with ``act``
   softplus (7-Scenes folder) or ReLU (RGB-D V2 folder).
3. Entropy: ``q_l = 0.5 (D log 2 pi + sum_d log var_d)``, no ``e`` term.
4. Tokens: ``mu2 = F.dropout(mu1, p=0.5, training=True)`` and ``eps ~ N(0, I)`` with one draw per token,
   ``tokens = mu2 + eps * sqrt(var)`` -> (n_l, D). These tokens feed the interaction stage only.

The released code draws in eval mode too; here the draws are made in training mode, or in eval mode with
``sample_at_eval=True``. Otherwise dropout is the identity and the sample is the mean, so every token is
``mu1`` and an eval forward is deterministic. :class:`ReleasedDraws` given to :meth:`MapUncertainty.inject`
replace the draws (the golden fixture's recorded dropout mask and eps), in any mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from b23d.model.container import TensorContainer
from b23d.model.uncertainty import gaussian_entropy

ACTIVATIONS = ("softplus", "relu")
DROPOUT = 0.5  # the released F.dropout's p


@dataclass
class ReleasedDraws(TensorContainer):
    """The random numbers of one level's draw: what the released code takes from torch's generator."""

    dropout_mask: torch.Tensor  # (D,) bool channels the dropout keeps (then scaled by 1 / (1 - p) = 2)
    eps: torch.Tensor  # (n, D) standard-normal draws, one row per token


@dataclass
class MapUncertaintyOutput(TensorContainer):
    """One level's Gaussian. The mean and variance are (1, D, 1, 1) maps: one value per channel for the
    whole level, broadcastable against the level's (1, D, h, w) map."""

    mean: torch.Tensor  # (1, D, 1, 1) mu1, the level's mean before dropout
    raw_variance: torch.Tensor  # (1, D, 1, 1) the variance convolution's output, before the activation
    variance: torch.Tensor  # (1, D, 1, 1) act(raw) + eps
    tokens: torch.Tensor  # (n, D) mu2 + eps * sqrt(variance), or mu1 repeated when nothing is drawn
    entropy: torch.Tensor  # () q_l


class MapUncertainty(nn.Module):
    """The released uncertainty layer of one pyramid level.

    Args:
        dim: feature channels D.
        grid_shape: (h, w) of the level's map: the variance convolution's kernel.
        activation: "softplus" (B23D.7scenes) or "relu" (B23D.rgbdv2).
        eps: added after the activation.
        sample_at_eval: draw (dropout, sample) in eval mode too, as the released code does.
    """

    def __init__(
        self,
        dim: int,
        grid_shape: tuple[int, int],
        activation: str = "softplus",
        eps: float = 1e-6,
        sample_at_eval: bool = False,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation: expected one of {ACTIVATIONS}, got {activation!r}")
        self.grid_shape = tuple(grid_shape)
        self.activation = activation
        self.eps = eps
        self.sample_at_eval = sample_at_eval
        self.variance_conv = nn.Conv2d(dim, dim, kernel_size=self.grid_shape)
        nn.init.zeros_(self.variance_conv.bias)  # as the released code initialises it
        self._injected: ReleasedDraws | None = None

    def inject(self, draws: ReleasedDraws | None) -> None:
        """Use ``draws`` instead of torch's generator in every following forward (None: draw again)."""
        self._injected = draws

    @property
    def draws(self) -> bool:
        """Whether a forward now draws: training mode, ``sample_at_eval``, or injected draws."""
        return self.training or self.sample_at_eval or self._injected is not None

    def forward(self, x: torch.Tensor) -> MapUncertaintyOutput:
        """(1, D, h, w) level map with (h, w) = ``grid_shape`` -> its Gaussian and its n = h * w tokens."""
        if x.dim() != 4 or x.shape[0] != 1 or tuple(x.shape[-2:]) != self.grid_shape:
            raise ValueError(
                f"level map: expected (1, D, {self.grid_shape[0]}, {self.grid_shape[1]}), "
                f"got {tuple(x.shape)}"
            )
        count = x.shape[-2] * x.shape[-1]
        # 1. Mean and variance, one vector for the level.
        mean = x.mean(dim=(-2, -1), keepdim=True)  # (1, D, 1, 1)
        raw = self.variance_conv(x)  # (1, D, 1, 1)
        activated = F.softplus(raw) if self.activation == "softplus" else F.relu(raw)
        variance = activated + self.eps  # (1, D, 1, 1)
        entropy = gaussian_entropy(variance.flatten(), dim=-1, with_e=False)  # ()
        # 2. Dropout on the mean, then one sample per token (the released order: dropout, then sample).
        mu = mean.flatten()  # (D,)
        if not self.draws:
            tokens = mu.expand(count, -1)  # (n, D) every token is the mean
        elif self._injected is not None:
            mask, eps = self._injected.dropout_mask.to(x.device), self._injected.eps.to(x.device, x.dtype)
            if tuple(eps.shape) != (count, mu.shape[0]):
                raise ValueError(f"injected eps: expected ({count}, {mu.shape[0]}), got {tuple(eps.shape)}")
            kept = mu * (mask.to(mu.dtype) / (1.0 - DROPOUT))  # (D,) F.dropout's output for this mask
            tokens = kept + eps * variance.flatten().sqrt()  # (n, D)
        else:
            kept = F.dropout(mu, p=DROPOUT, training=True)  # (D,)
            eps = torch.empty(count, mu.shape[0], dtype=x.dtype, device=x.device).normal_()  # (n, D)
            tokens = kept + eps * variance.flatten().sqrt()  # (n, D)
        return MapUncertaintyOutput(mean, raw, variance, tokens, entropy)


__all__ = ["ACTIVATIONS", "MapUncertainty", "MapUncertaintyOutput", "ReleasedDraws"]
