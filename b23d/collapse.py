"""The collapse meter: how alike a model's features are, within and across the two modalities.

A fine-feature collapse (every pixel feature nearly the same vector, every point feature too) is how a
from-scratch synth-small stalled (docs/RESULTS.md): the fine circle loss's negatives all start beyond
its negative margin, so only the positives pull, and everything is pulled together. This module turns
that into four numbers per pair, each a mean cosine similarity of L2-normalised features:

- ``pixel_pixel``: random pairs of pixels (from the pixels that have a ground-truth point);
- ``point_point``: random pairs of points (from the points that have a ground-truth pixel);
- ``pixel_point``: a random pixel with a random point, both from the correspondences;
- ``pixel_point_gt``: ground-truth corresponding pixel and point.

A healthy model has ``pixel_point_gt`` well above ``pixel_point`` (``gap``) and the within-modality
means well below 1; a collapsed one has all four near one value. The same function measures the coarse
tokens when handed patch features and ground-truth patch pairs.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class CollapseMeter:
    """Mean cosines of one pair (or the mean over pairs, :func:`mean_meter`); nan where undefined."""

    pixel_pixel: float
    point_point: float
    pixel_point: float
    pixel_point_gt: float
    pairs: int = 1  # pairs (image / cloud) averaged

    @property
    def gap(self) -> float:
        """Ground-truth minus random pixel-point cosine: how much the features discriminate."""
        return self.pixel_point_gt - self.pixel_point

    def to_dict(self) -> dict[str, float]:
        return {**asdict(self), "gap": self.gap}


def _mean_cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean cosine of rows a[i], b[i]: (S, C), (S, C) -> float (nan when S == 0)."""
    if len(a) == 0:
        return float("nan")
    return float((a * b).sum(-1).mean())


def _random_pairs(count: int, samples: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``samples`` random (i, j) with i != j from range(count): (S,), (S,) int64 (empty when count < 2)."""
    if count < 2:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    first = torch.randint(count, (samples,), generator=generator)
    second = (first + torch.randint(1, count, (samples,), generator=generator)) % count  # never first
    return first, second


@torch.no_grad()
def collapse_meter(
    pixel_features: torch.Tensor,
    point_features: torch.Tensor,
    pixel_indices: torch.Tensor,
    point_indices: torch.Tensor,
    *,
    samples: int = 1024,
    seed: int = 0,
) -> CollapseMeter:
    """The four mean cosines of one pair.

    Args:
        pixel_features: (P, C) pixel (or image patch) features, any scale (normalised here).
        point_features: (N, C) point (or node) features.
        pixel_indices, point_indices: (G,) int64 ground-truth correspondences, row ``g`` of each a pair.
        samples: random pairs drawn for each random mean.
        seed: of the random pairs, so that a checkpoint's figures are repeatable.
    """
    if pixel_features.shape[1] != point_features.shape[1]:
        raise ValueError(
            f"collapse_meter: pixel features have {pixel_features.shape[1]} channels, "
            f"point features {point_features.shape[1]}"
        )
    if pixel_indices.shape != point_indices.shape:
        raise ValueError("collapse_meter: pixel_indices and point_indices must be paired (same shape)")
    generator = torch.Generator().manual_seed(seed)
    pixel_unit = F.normalize(pixel_features.detach().float().cpu(), dim=-1)  # (P, C)
    point_unit = F.normalize(point_features.detach().float().cpu(), dim=-1)  # (N, C)
    pixel_indices, point_indices = pixel_indices.cpu(), point_indices.cpu()
    # Within a modality: pairs of distinct pixels (points), not of distinct rows: several points can
    # share a pixel.
    own_pixels, own_points = pixel_indices.unique(), point_indices.unique()
    a, b = _random_pairs(len(own_pixels), samples, generator)
    pixel_pixel = _mean_cosine(pixel_unit[own_pixels[a]], pixel_unit[own_pixels[b]])
    a, b = _random_pairs(len(own_points), samples, generator)
    point_point = _mean_cosine(point_unit[own_points[a]], point_unit[own_points[b]])
    pixels, points = pixel_unit[pixel_indices], point_unit[point_indices]  # (G, C) each
    a, b = _random_pairs(len(pixels), samples, generator)  # row a's pixel, another row's point
    pixel_point = _mean_cosine(pixels[a], points[b])
    return CollapseMeter(pixel_pixel, point_point, pixel_point, _mean_cosine(pixels, points))


def mean_meter(meters: Iterable[CollapseMeter]) -> CollapseMeter:
    """Mean of each figure over pairs, ignoring nan; ``pairs`` counts the meters."""
    meters = list(meters)

    def mean(name: str) -> float:
        values = [getattr(m, name) for m in meters if not math.isnan(getattr(m, name))]
        return sum(values) / len(values) if values else float("nan")

    return CollapseMeter(
        mean("pixel_pixel"), mean("point_point"), mean("pixel_point"), mean("pixel_point_gt"), len(meters)
    )


__all__ = ["CollapseMeter", "collapse_meter", "mean_meter"]
