"""The typed sample every consumer of a pair (model, losses, metrics, viewers) receives.

A pair from a prepared root carries its ground truth (metric depth and the cloud -> camera pose); a user's
own pair (:func:`b23d.data.user_pair.read_user_pair`) may carry neither, and then ``depth`` and
``cloud_to_image`` are None. The model never reads them; whatever needs them calls
:meth:`PairSample.require_ground_truth`, which refuses such a pair in one line.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch


class MissingGroundTruthError(ValueError):
    """A consumer that needs ground truth (losses, metrics) got a pair without it."""


@dataclass
class PairSample:
    """One image / point-cloud registration pair, as :class:`b23d.data.PairDataset` returns it.

    Shapes are for one pair (no batch dimension: the reference trains with batch size 1).
    """

    image: torch.Tensor  # (H, W) float32 grayscale in [0, 1], mean-subtracted as 2D3D-MATR does
    depth: torch.Tensor | None  # (H, W) float32 metres, 0 where invalid or beyond 6 m; None: not measured
    points: torch.Tensor  # (N, 3) float32 fragment points in the cloud's own frame
    intrinsics: torch.Tensor  # (3, 3) float32 pinhole matrix of `image` (scaled when resized)
    cloud_to_image: torch.Tensor | None  # (4, 4) float32 ground truth: cloud -> camera; None: unknown
    scene_name: str
    image_file: str  # relative to <root>/data, as in the metadata
    depth_file: str = ""
    cloud_file: str = ""
    overlap: float = float("nan")
    index: int = -1  # position in the split's metadata list
    rgb: torch.Tensor | None = field(default=None, repr=False)  # (H, W, 3) uint8 colour, for display

    @property
    def has_ground_truth(self) -> bool:
        """Both the depth and the ground-truth pose are known (what losses and all metrics need)."""
        return self.depth is not None and self.cloud_to_image is not None

    def require_ground_truth(self, consumer: str) -> None:
        """Raise :class:`MissingGroundTruthError` (one line naming ``consumer``) unless
        :attr:`has_ground_truth`."""
        missing = [name for name in ("depth", "cloud_to_image") if getattr(self, name) is None]
        if missing:
            raise MissingGroundTruthError(
                f"{consumer}: pair {self.image_file or '<unnamed>'} has no ground truth "
                f"({' and '.join(missing)} unknown); it needs the depth and the ground-truth pose"
            )

    def to(self, device: torch.device | str) -> PairSample:
        """Copy with every tensor moved to ``device`` (absent ground truth stays None)."""
        moved = {
            name: getattr(self, name).to(device)
            for name in ("image", "depth", "points", "intrinsics", "cloud_to_image")
            if getattr(self, name) is not None
        }
        return replace(self, **moved)


def collate_single(batch: list[PairSample]) -> PairSample:
    """DataLoader collate for batch size 1 (what the reference trains with)."""
    if len(batch) != 1:
        raise ValueError(f"B2-3Dnet trains with batch size 1; got a batch of {len(batch)}")
    return batch[0]
