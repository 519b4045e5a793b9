"""Point-to-node partition (Li, Chen and Lee 2018; GeoTransformer): the point patches of the coarse nodes.

As the reference's ``point_to_node_partition``: every point joins its nearest node, by the squared
distance ``|x|^2 - 2 x.y + |y|^2`` clamped at 0 (the lower node index on exact ties); a node's patch lists
its points by increasing distance (that same value), at most ``max_points`` of them; the table is
``min(max_points, largest node)`` wide and padded with the point count ``N``. A node is valid when more
than ``min_points`` points chose it (2D3D-MATR: 5).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor


@dataclass
class PointPatches:
    """The partition of ``N`` points among ``M`` nodes; ``K = min(max_points, largest node)``."""

    point_to_node: Tensor  # (N,) int64 nearest node of every point
    node_sizes: Tensor  # (M,) int64 points assigned to each node (before truncation to K)
    node_masks: Tensor  # (M,) bool node_sizes > min_points
    knn_indices: Tensor  # (M, K) int64 each patch's points, nearest to the node first, padded with N
    knn_masks: Tensor  # (M, K) bool knn_indices < N

    def to(self, device: torch.device | str) -> PointPatches:
        """Copy with every tensor moved to ``device``."""
        return PointPatches(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


@torch.no_grad()
def point_to_node_partition(
    points: Tensor,
    nodes: Tensor,
    max_points: int = 128,
    min_points: int = 5,
    chunk_size: int = 16384,
) -> PointPatches:
    """Assign every point to its nearest node and list each node's points, nearest first.

    Distances are computed per chunk of ``chunk_size`` points (memory O(chunk_size * M)) with the
    reference's expansion, uncentred, so that near-equal distances compare as the reference compares
    them; one sort then groups the points by node and distance (exactly equal distances by point index;
    the reference's ``topk`` leaves their order unspecified).

    Args:
        points: (N, 3) float, e.g. pyramid level 0.
        nodes: (M, 3) float, e.g. the coarsest pyramid level.
        max_points: largest patch size (128).
        min_points: a node is valid with more than this many points (5).
        chunk_size: points per distance chunk.

    Returns:
        :class:`PointPatches` on ``points.device``, ``K = min(max_points, largest node)``.
    """
    for name, value in (("points", points), ("nodes", nodes)):
        if value.ndim != 2 or value.shape[1] != 3 or len(value) == 0:
            raise ValueError(
                f"point_to_node_partition: {name} must be a non-empty (N, 3) tensor, got {tuple(value.shape)}"
            )
    if max_points < 1:
        raise ValueError(f"point_to_node_partition: max_points must be >= 1, got {max_points}")
    num_points, num_nodes, device = len(points), len(nodes), points.device
    nodes = nodes.to(points)

    # 1. Nearest node and its squared distance: (|x|^2 - 2 x.y) + |y|^2, clamped at 0, as the reference.
    node_sq = nodes.square().sum(dim=1)  # (M,)
    point_to_node, distances = [], []
    with torch.autocast(device.type, enabled=False):  # fp16 would reorder near-equal distances
        for chunk in points.split(chunk_size):
            # In place, with the reference's rounding: -2 xy + |x|^2 is x2 - 2 xy exactly, then + |y|^2.
            sq = (chunk @ nodes.t()).mul_(-2.0).add_(chunk.square().sum(dim=1, keepdim=True)).add_(node_sq)
            best, index = sq.clamp_(min=0.0).min(dim=1)  # (n,); the first minimum: lower node on ties
            distances.append(best)
            point_to_node.append(index)
    point_to_node, distances = torch.cat(point_to_node), torch.cat(distances)  # (N,), (N,)

    # 2. Group points by node, nearest first: sort by distance, then stably by node.
    order = torch.sort(distances, stable=True).indices  # (N,)
    order = order[torch.sort(point_to_node[order], stable=True).indices]  # (N,)
    sorted_nodes = point_to_node[order]  # (N,) non-decreasing
    node_sizes = torch.bincount(point_to_node, minlength=num_nodes)  # (M,)
    starts = torch.cumsum(node_sizes, dim=0) - node_sizes  # (M,) first slot of each node in `order`
    rank = torch.arange(num_points, device=device) - starts[sorted_nodes]  # (N,) position inside its patch

    # 3. Scatter the first K of each group into the padded (M, K) table.
    width = min(max_points, int(node_sizes.max()))
    keep = rank < width
    knn_indices = torch.full((num_nodes, width), num_points, dtype=torch.long, device=device)
    knn_indices[sorted_nodes[keep], rank[keep]] = order[keep]
    return PointPatches(
        point_to_node=point_to_node,
        node_sizes=node_sizes,
        node_masks=node_sizes > min_points,
        knn_indices=knn_indices,
        knn_masks=knn_indices < num_points,
    )
