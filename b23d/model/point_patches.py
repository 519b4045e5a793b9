"""Point-to-node partition (Li, Chen and Lee 2018; GeoTransformer): the point patches of the coarse nodes.

Every point joins its nearest node; a node's patch is the (at most ``max_points``) assigned points
nearest to it. A node is valid when more than ``min_points`` points chose it (2D3D-MATR: 5).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor


@dataclass
class PointPatches:
    """The partition of ``N`` points among ``M`` nodes; ``K = max_points``."""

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
    chunk_size: int = 8192,
) -> PointPatches:
    """Assign every point to its nearest node and gather each node's nearest assigned points.

    Vectorised: point-node distances by matmul in chunks of ``chunk_size`` points (memory
    O(chunk_size * M)), then one sort groups the points by node, nearest first (exact distances). Ties
    are broken by point index.

    Args:
        points: (N, 3) float, e.g. pyramid level 0.
        nodes: (M, 3) float, e.g. the coarsest pyramid level.
        max_points: patch size K (128).
        min_points: a node is valid with more than this many points (5).
        chunk_size: points per distance chunk.

    Returns:
        :class:`PointPatches` on ``points.device``.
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

    # 1. Nearest node of every point: |p|^2 - 2 p.n + |n|^2 as one matmul per chunk, centred on the nodes
    # to keep float32 cancellation small; then the exact distance to the chosen node.
    centre = nodes.mean(dim=0)
    points_c, nodes_c = points - centre, nodes - centre  # (N, 3), (M, 3)
    node_sq = nodes_c.square().sum(dim=1)  # (M,); |p|^2 is the same for every node of a row: left out
    with torch.autocast(device.type, enabled=False):  # fp16 would reorder near-equal distances
        point_to_node = torch.cat(
            [
                torch.addmm(node_sq, chunk, nodes_c.t(), alpha=-2.0).argmin(dim=1)
                for chunk in points_c.split(chunk_size)
            ]
        )  # (N,)
    distances = (points_c - nodes_c[point_to_node]).square().sum(dim=1)  # (N,)

    # 2. Group points by node, nearest first: sort by distance, then stably by node.
    order = torch.sort(distances, stable=True).indices  # (N,)
    order = order[torch.sort(point_to_node[order], stable=True).indices]  # (N,)
    sorted_nodes = point_to_node[order]  # (N,) non-decreasing
    node_sizes = torch.bincount(point_to_node, minlength=num_nodes)  # (M,)
    starts = torch.cumsum(node_sizes, dim=0) - node_sizes  # (M,) first slot of each node in `order`
    rank = torch.arange(num_points, device=device) - starts[sorted_nodes]  # (N,) position inside its patch

    # 3. Scatter the first K of each group into the padded (M, K) table.
    keep = rank < max_points
    knn_indices = torch.full((num_nodes, max_points), num_points, dtype=torch.long, device=device)
    knn_indices[sorted_nodes[keep], rank[keep]] = order[keep]
    return PointPatches(
        point_to_node=point_to_node,
        node_sizes=node_sizes,
        node_masks=node_sizes > min_points,
        knn_indices=knn_indices,
        knn_masks=knn_indices < num_points,
    )
