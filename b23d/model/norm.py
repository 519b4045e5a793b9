"""Normalisation and activation shared by every 2D3D-MATR-derived block (docs/REFERENCE.md).

The reference picks a GroupNorm's group count from its width: the largest of 32, 16, 8, 4, 2 that divides
the width and leaves at least 8 channels per group (16 -> 2, 32 -> 4, 64 -> 8, 128 -> 16, >= 256 -> 32).
Its activations are LeakyReLU with slope 0.2. Neither is stored in a state dict, so both live here once.
"""

from __future__ import annotations

from torch import nn

LEAKY_SLOPE = 0.2  # negative slope of every LeakyReLU in the reference
GROUP_CHOICES = (32, 16, 8, 4, 2)
MIN_GROUP_CHANNELS = 8


def reference_groups(channels: int) -> int:
    """GroupNorm group count of a ``channels``-wide layer, by the reference's rule."""
    for groups in GROUP_CHOICES:
        if channels % groups == 0 and channels // groups >= MIN_GROUP_CHANNELS:
            return groups
    raise ValueError(
        f"GroupNorm: no group count in {GROUP_CHOICES} divides {channels} channels with at least "
        f"{MIN_GROUP_CHANNELS} channels per group; use a width of 16 or more that is a multiple of 2"
    )


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm over ``channels`` with the reference's group count (eps 1e-5, affine)."""
    return nn.GroupNorm(reference_groups(channels), channels)


def leaky_relu() -> nn.LeakyReLU:
    return nn.LeakyReLU(LEAKY_SLOPE)


__all__ = ["LEAKY_SLOPE", "group_norm", "leaky_relu", "reference_groups"]
