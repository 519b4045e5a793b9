"""The pairs a training step consumes, with their loss targets built ahead (in a DataLoader worker).

With ``b23d train --workers N`` (N > 0) each worker loads the next pair and builds its point pyramid and
loss targets (:func:`prepare_targets`) while the current step runs; :class:`PreparedPairs` is the dataset
the DataLoader draws them from. Samples are seeded per (seed, epoch, index), so the order and content
match the in-process path (``--workers 0``).

Imports :mod:`b23d.config` and, when it builds targets, :mod:`b23d.losses` and :mod:`b23d.model`; never
:mod:`b23d.train`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.utils.data import Dataset

from b23d.config import ModelConfig


class PreparedPairs(Dataset):
    """The pairs at ``indices`` of ``dataset``, each with ``prepare(sample)``: what a DataLoader worker
    computes ahead of the training step. Item ``i`` is ``(indices[i], sample, prepare(sample))``."""

    def __init__(self, dataset, indices: list[int], prepare: Callable[[Any], Any] | None = None) -> None:
        self.dataset, self.indices, self.prepare = dataset, list(indices), prepare

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, position: int) -> tuple[int, Any, Any]:
        index = self.indices[position]
        sample = self.dataset[index]
        return index, sample, (self.prepare(sample) if self.prepare is not None else None)


def prepare_targets(config: ModelConfig, sample) -> tuple[Any, tuple[Any, Any]] | None:
    """The point pyramid and the loss targets of ``sample`` without a forward pass: the pyramid and
    point-to-node partition the network would build from the sample's points (it is handed the pyramid),
    then :meth:`B23DLoss.targets_for`.

    None when the network would subsample the points itself (more than ``max_points``): its targets then
    depend on that choice and are built after the forward pass.
    """
    from b23d.losses.total import B23DLoss
    from b23d.model.point_patches import point_to_node_partition
    from b23d.model.point_pyramid import build_point_pyramid

    pb, matching = config.point_backbone, config.matching
    if len(sample.points) > pb.max_points:
        return None
    with torch.no_grad():
        pyramid = build_point_pyramid(
            sample.points, pb.num_stages, pb.voxel_size, pb.init_radius, pb.neighbor_limits
        )
        patches = point_to_node_partition(
            sample.points, pyramid.points[-1], matching.node_max_points, matching.node_min_points
        )
        return pyramid, B23DLoss(config).targets_for(sample, sample.points, patches, config.layout)


def single_threaded_worker(_worker_id: int) -> None:
    """A DataLoader ``worker_init_fn``: one intra-op thread in each worker."""
    # The training process owns the cores' intra-op pools; a worker's own pool would only contend.
    torch.set_num_threads(1)


__all__ = ["PreparedPairs", "prepare_targets", "single_threaded_worker"]
