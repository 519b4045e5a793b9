"""Uncertainty estimation layer: a diagonal Gaussian per image patch, and the entropy loss L_sig.

How we read the paper (docs/DESIGN.md section 2): each patch token of a pyramid scale gets its own Gaussian
``N(mu, diag(sigma^2))``. ``mu`` is the patch feature (``mean_kernel > 1``: its local average over a
``k x k`` neighbourhood); ``sigma^2 = softplus(conv(x)) + eps``. In training the layer outputs the
reparameterised sample ``mu + eps * sigma`` with ``eps ~ N(0, I)``: the paper writes ``mu + eps Sigma``,
which we read with ``Sigma`` as the standard deviation (the square root of the diagonal covariance), the
only reading under which the sample follows ``N(mu, Sigma)``. In eval mode it outputs ``mu``
(deterministic).

Entropy of one patch: ``q = 0.5 * log det(2 pi e Sigma) = 0.5 * sum_d log(2 pi e sigma_d^2)``. A layer's
``q^(x)`` is the *mean* over its patches, so the threshold gamma of ``L_sig = max(0, gamma - sum_x q^(x))``
does not depend on the image size. It does depend on the width D and the number of layers: the hinge sits
at the per-channel variance :func:`hinge_variance` ``(gamma, D, layers)``, and that floor is what sets
the training noise. Measured on synth-small (64 channels, patch features of RMS 0.7-1.1): gamma = 15 (floor
std 0.26) kept the coarse loss at its equal-distance plateau while overfitting one pair, and switching
that noise on after the matches were learned undid them; a floor of std 0.1 learns as fast as the
baseline without uncertainty. Nothing in L_sig bounds the variance from above: at that plateau the
matching loss itself raises it (noise shrinks every similarity, and negatives outnumber positives).

Released-code switches (docs/DESIGN.md section 4): ``entropy_with_e=False`` (the ``e`` dropped) and
:func:`per_level_uncertainty_loss` (one hinge per level). The released layer itself (the global mean with
dropout, the map-sized variance convolution, sampling at eval) is
:class:`b23d.model.released_uncertainty.MapUncertainty`; ``mean_mode="global"`` here averages the map
but is refused where its features feed the score map (:class:`b23d.model.uhmm.UHMM`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from b23d.model.container import TensorContainer

MEAN_MODES = ("patch", "global")
# A variance of 1 / (2 pi e) has zero entropy per channel: the default start sits at the hinge's knee.
ZERO_ENTROPY_VARIANCE = 1.0 / (2.0 * math.pi * math.e)


def gaussian_entropy(variance: torch.Tensor, dim: int = 1, with_e: bool = True) -> torch.Tensor:
    """Differential entropy of diagonal Gaussians, ``0.5 * sum_d log(2 pi e sigma_d^2)`` over ``dim``.

    (1, D, h, w) variance maps give (1, h, w) per-patch entropies; (N, D) with ``dim=-1`` gives (N,).
    ``with_e=False`` drops the ``e`` as the released code does.
    """
    constant = math.log(2.0 * math.pi * (math.e if with_e else 1.0))
    if variance.dtype in (torch.float16, torch.bfloat16):  # a sum of D logs: at least fp32
        variance = variance.float()
    return 0.5 * (constant + variance.log()).sum(dim=dim)


def layer_entropy(variance: torch.Tensor, with_e: bool = True) -> torch.Tensor:
    """``q^(x)`` of one layer: the mean per-patch entropy of a (1, D, h, w) variance map -> scalar."""
    return gaussian_entropy(variance, dim=1, with_e=with_e).mean()


def total_entropy(variances: Sequence[torch.Tensor], with_e: bool = True) -> torch.Tensor:
    """``sum_x q^(x)`` over the layers' (1, D, h_x, w_x) variance maps -> scalar."""
    return torch.stack([layer_entropy(v, with_e) for v in variances]).sum()


def hinge_variance(gamma: float, dim: int, num_layers: int, with_e: bool = True) -> float:
    """The per-channel variance at which ``num_layers`` layers of ``dim`` channels have total entropy
    ``gamma``: where L_sig's hinge sits. A variance below it is penalised; nothing penalises one above."""
    if dim < 1 or num_layers < 1:
        raise ValueError(f"hinge_variance: dim ({dim}) and num_layers ({num_layers}) must be >= 1")
    return math.exp(2.0 * gamma / (dim * num_layers)) / (2.0 * math.pi * (math.e if with_e else 1.0))


def uncertainty_loss(entropies: torch.Tensor | Sequence[torch.Tensor], gamma: float) -> torch.Tensor:
    """``L_sig = max(0, gamma - sum_x q^(x))`` from the per-layer entropies (S,) -> scalar."""
    if not isinstance(entropies, torch.Tensor):
        entropies = torch.stack(list(entropies))
    return F.relu(gamma - entropies.sum())


def per_level_uncertainty_loss(entropies: torch.Tensor, gamma: float, levels: Sequence[int]) -> torch.Tensor:
    """The released code's L_sig: ``sum_l max(0, gamma - q_l)`` over ``levels`` of the (S,) entropies, one
    hinge per level (``loss.lsig{l} = max(0, gamma - entropy{l})``) -> scalar."""
    if not levels:
        return entropies.new_zeros(())
    return F.relu(gamma - entropies[list(levels)]).sum()


@dataclass
class UncertaintyOutput(TensorContainer):
    """Per-patch Gaussian of one pyramid scale; maps (1, D, h, w)."""

    mean: torch.Tensor
    variance: torch.Tensor
    features: torch.Tensor  # reparameterised sample in training, the mean in eval mode
    entropy: torch.Tensor  # () the layer's q^(x): mean per-patch entropy


def _inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


class UncertaintyEstimation(nn.Module):
    """One uncertainty estimation layer for one pyramid scale.

    Args:
        dim: feature channels D.
        kernel_size: kernel of the variance convolution (odd).
        mean_mode: "patch" (per-patch mean, the paper) or "global" (one averaged vector, released code).
        mean_kernel: with "patch": 1 = the patch feature itself, k > 1 (odd) = its k x k local average.
        init_variance: variance at initialisation (the conv's bias; its weights start near zero).
        eps: floor added after the softplus so the variance never reaches zero.
        entropy_with_e: False drops the ``e`` from the entropy (released code).
    """

    def __init__(
        self,
        dim: int,
        kernel_size: int = 3,
        mean_mode: str = "patch",
        mean_kernel: int = 1,
        init_variance: float = ZERO_ENTROPY_VARIANCE,
        eps: float = 1e-6,
        entropy_with_e: bool = True,
    ) -> None:
        super().__init__()
        if mean_mode not in MEAN_MODES:
            raise ValueError(f"mean_mode: expected one of {MEAN_MODES}, got {mean_mode!r}")
        if kernel_size % 2 == 0 or mean_kernel % 2 == 0:
            raise ValueError(f"kernel_size ({kernel_size}) and mean_kernel ({mean_kernel}) must be odd")
        if init_variance <= eps:
            raise ValueError(f"init_variance: must exceed eps ({eps}), got {init_variance}")
        self.mean_mode = mean_mode
        self.mean_kernel = mean_kernel
        self.eps = eps
        self.entropy_with_e = entropy_with_e
        self.variance_conv = nn.Conv2d(dim, dim, kernel_size, padding=kernel_size // 2)
        nn.init.normal_(self.variance_conv.weight, std=1e-3)
        nn.init.constant_(self.variance_conv.bias, _inverse_softplus(init_variance - eps))

    def forward(self, x: torch.Tensor) -> UncertaintyOutput:
        """(1, D, h, w) patch features -> their Gaussians and sampled (training) or mean (eval) features."""
        # 1. Mean.
        if self.mean_mode == "global":
            mean = x.mean(dim=(-2, -1), keepdim=True).expand_as(x).contiguous()  # (1, D, h, w)
        elif self.mean_kernel > 1:
            mean = F.avg_pool2d(x, self.mean_kernel, 1, self.mean_kernel // 2, count_include_pad=False)
        else:
            mean = x  # (1, D, h, w)
        # 2. Diagonal variance.
        variance = F.softplus(self.variance_conv(x)) + self.eps  # (1, D, h, w)
        # 3. Reparameterised sample.
        if self.training:
            features = mean + torch.randn_like(mean) * variance.sqrt()  # (1, D, h, w)
        else:
            features = mean
        return UncertaintyOutput(mean, variance, features, layer_entropy(variance, self.entropy_with_e))
