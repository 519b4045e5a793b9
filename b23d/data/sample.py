"""The typed sample every consumer of prepared data (model, losses, metrics, viewers) receives."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch


@dataclass
class PairSample:
    """One image / point-cloud registration pair, as :class:`b23d.data.PairDataset` returns it.

    Shapes are for one pair (no batch dimension: the reference trains with batch size 1).
    """

    image: torch.Tensor  # (H, W) float32 grayscale in [0, 1], mean-subtracted as 2D3D-MATR does
    depth: torch.Tensor  # (H, W) float32 metres, 0 where invalid or beyond 6 m
    points: torch.Tensor  # (N, 3) float32 fragment points in the cloud's own frame
    intrinsics: torch.Tensor  # (3, 3) float32 pinhole matrix of `image` (scaled when resized)
    cloud_to_image: torch.Tensor  # (4, 4) float32 ground truth: cloud frame -> camera frame
    scene_name: str
    image_file: str  # relative to <root>/data, as in the metadata
    depth_file: str = ""
    cloud_file: str = ""
    overlap: float = float("nan")
    index: int = -1  # position in the split's metadata list
    rgb: torch.Tensor | None = field(default=None, repr=False)  # (H, W, 3) uint8 colour, for display

    def to(self, device: torch.device | str) -> PairSample:
        """Copy with every tensor moved to ``device``."""
        moved = {
            name: getattr(self, name).to(device)
            for name in ("image", "depth", "points", "intrinsics", "cloud_to_image")
        }
        return replace(self, **moved)


def collate_single(batch: list[PairSample]) -> PairSample:
    """DataLoader collate for batch size 1 (what the reference trains with)."""
    if len(batch) != 1:
        raise ValueError(f"B2-3Dnet trains with batch size 1; got a batch of {len(batch)}")
    return batch[0]
