"""Voxel pyramid of a point cloud and the radius-neighbour graphs KPConv-FPN runs on.

Mirrors GeoTransformer's / 2D3D-MATR's pre-computation. Level 0 is the input cloud (the data code has
already subsampled it randomly); level ``l >= 1`` holds the barycentres of the occupied voxels of size
``voxel_size * 2**(l - 1)`` of level ``l - 1`` (0.05, 0.1, 0.2 m for the reference's 4 levels; the
reference spells this as ``init_voxel_size = 0.025`` doubled before the first subsampling). The conv
radius of level ``l`` is ``search_radius * 2**l`` (0.0625 m at level 0). Per level:

- ``neighbors[l]``: level ``l`` -> level ``l``, radius ``r_l``, at most ``neighbor_limits[l]``;
- ``subsampling[l]``: level ``l + 1`` queries in level ``l``, radius ``r_l``, at most ``neighbor_limits[l]``;
- ``upsampling[l]``: level ``l`` queries in level ``l + 1``, radius ``2 r_l``, the nearest point only (all
  that nearest upsampling reads; the reference stores ``neighbor_limits[l + 1]`` and uses column 0).

Neighbour lists follow KPConv: nearest first, padded with the *shadow* index ``len(support)``; columns
that are shadow in every row are dropped, so ``H <= limit``. The radius search runs on the CPU (SciPy's
cKDTree) whatever the input's device; the results are moved back to it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

_LEVEL_FIELDS = ("points", "neighbors", "subsampling", "upsampling")


@dataclass
class PointPyramid:
    """Points and neighbour indices of every level; ``L`` = number of levels, ``N_l`` = points at level l.

    All index tensors are int64 and use the shadow index (the support's length) as padding.
    """

    points: list[Tensor]  # L x (N_l, 3) float
    neighbors: list[Tensor]  # L x (N_l, H_l), indices into level l
    subsampling: list[Tensor]  # (L - 1) x (N_{l+1}, H_l), indices into level l
    upsampling: list[Tensor]  # (L - 1) x (N_l, 1), indices into level l + 1
    voxel_size: float  # voxel size of level 1; doubles per level
    search_radius: float  # conv radius of level 0; doubles per level

    @property
    def num_stages(self) -> int:
        return len(self.points)

    @property
    def lengths(self) -> list[int]:
        """Number of points per level."""
        return [len(p) for p in self.points]

    def to(self, device: torch.device | str) -> PointPyramid:
        """Copy with every tensor moved to ``device``."""
        moved = {name: [t.to(device) for t in getattr(self, name)] for name in _LEVEL_FIELDS}
        return replace(self, **moved)


def _check_points(points: Tensor, name: str) -> None:
    if not isinstance(points, Tensor) or points.ndim != 2 or points.shape[1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"{name}: expected a (N, 3) tensor, got {shape}")
    if len(points) == 0:
        raise ValueError(f"{name}: empty point cloud")
    if not torch.isfinite(points).all():
        raise ValueError(f"{name}: contains NaN or infinite coordinates")


def grid_subsample(points: Tensor, voxel_size: float) -> Tensor:
    """Barycentre of the points of every occupied voxel (voxel ``floor(p / voxel_size)``).

    Args:
        points: (N, 3) float.
        voxel_size: voxel edge length, > 0.

    Returns:
        (M, 3) barycentres, one per occupied voxel, ordered by voxel (x, then y, then z); same device
        and dtype as ``points``.
    """
    _check_points(points, "grid_subsample points")
    if not voxel_size > 0:
        raise ValueError(f"grid_subsample: voxel_size must be > 0, got {voxel_size}")
    coords = torch.floor(points / voxel_size).long()  # (N, 3)
    coords = coords - coords.min(dim=0).values
    extent = coords.max(dim=0).values + 1  # (3,)
    keys = (coords[:, 0] * extent[1] + coords[:, 1]) * extent[2] + coords[:, 2]  # (N,) one int per voxel
    _, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    sums = points.new_zeros(len(counts), 3).index_add_(0, inverse, points)  # (M, 3)
    return sums / counts.unsqueeze(1).to(points.dtype)


def radius_neighbors(queries: Tensor, support: Tensor, radius: float, limit: int) -> Tensor:
    """KPConv radius neighbours: per query, the ``limit`` nearest support points closer than ``radius``.

    Runs on the CPU (cKDTree on float64 copies); the result is on ``queries.device``.

    Args:
        queries: (M, 3) float.
        support: (N, 3) float.
        radius: search radius (strict: distance < radius).
        limit: maximum neighbours per query, >= 1.

    Returns:
        (M, H) int64, H = min(limit, largest neighbour count) (at least 1); each row nearest first, padded
        with the shadow index N.
    """
    _check_points(queries, "radius_neighbors queries")
    _check_points(support, "radius_neighbors support")
    if not radius > 0:
        raise ValueError(f"radius_neighbors: radius must be > 0, got {radius}")
    if int(limit) < 1:
        raise ValueError(f"radius_neighbors: limit must be >= 1, got {limit}")
    tree = cKDTree(support.detach().cpu().double().numpy())
    _, indices = tree.query(
        queries.detach().cpu().double().numpy(), k=int(limit), distance_upper_bound=radius
    )
    indices = indices.reshape(len(queries), int(limit))  # k = 1 returns a flat array
    width = max(int((indices < len(support)).sum(axis=1).max()), 1)  # valid entries form a prefix
    return torch.from_numpy(np.ascontiguousarray(indices[:, :width])).long().to(queries.device)


def grid_pyramid_points(points: Tensor, num_stages: int, voxel_size: float) -> list[Tensor]:
    """The ``num_stages`` point levels: ``points``, then voxel barycentres at voxel_size * 2**(l - 1)."""
    _check_points(points, "point pyramid points")
    if num_stages < 1:
        raise ValueError(f"num_stages must be >= 1, got {num_stages}")
    levels = [points]
    for level in range(1, num_stages):
        levels.append(grid_subsample(levels[-1], voxel_size * 2 ** (level - 1)))
    return levels


def build_point_pyramid(
    points: Tensor,
    num_stages: int,
    voxel_size: float,
    search_radius: float,
    neighbor_limits: Sequence[int],
) -> PointPyramid:
    """Voxel pyramid and neighbour graphs of one cloud (see the module docstring for the layout).

    Args:
        points: (N, 3) float, level 0.
        num_stages: number of levels L (4 in the reference).
        voxel_size: voxel size of level 1 (0.05 m); doubles per level.
        search_radius: conv radius of level 0 (0.0625 m); doubles per level.
        neighbor_limits: L maximum neighbour counts, e.g. from :func:`calibrate_neighbor_limits`.

    Returns:
        The :class:`PointPyramid`, on ``points.device``.
    """
    if len(neighbor_limits) != num_stages:
        raise ValueError(
            f"neighbor_limits: expected {num_stages} limits (one per stage), got {len(neighbor_limits)}"
        )
    if not search_radius > 0:
        raise ValueError(f"search_radius must be > 0, got {search_radius}")
    levels = grid_pyramid_points(points, num_stages, voxel_size)
    neighbors, subsampling, upsampling = [], [], []
    for level in range(num_stages):
        radius, limit = search_radius * 2**level, neighbor_limits[level]
        neighbors.append(radius_neighbors(levels[level], levels[level], radius, limit))
        if level + 1 < num_stages:
            subsampling.append(radius_neighbors(levels[level + 1], levels[level], radius, limit))
            upsampling.append(radius_neighbors(levels[level], levels[level + 1], 2 * radius, 1))
    return PointPyramid(levels, neighbors, subsampling, upsampling, voxel_size, search_radius)


def calibrate_neighbor_limits(
    point_clouds: Iterable[Tensor | np.ndarray],
    num_stages: int,
    voxel_size: float,
    search_radius: float,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
) -> list[int]:
    """KPConv's neighbour-limit calibration: the count that covers ``keep_ratio`` of the neighbourhoods.

    Histograms the conv neighbourhood sizes of every level over the clouds, stopping once every level
    has seen more than ``sample_threshold`` neighbourhoods (or the clouds run out). Level ``l``'s limit
    is the smallest ``c`` such that at least ``keep_ratio`` of its neighbourhoods hold ``<= c`` points.

    Args:
        point_clouds: (N, 3) clouds as the model receives them (already subsampled like level 0).
        num_stages, voxel_size, search_radius: as for :func:`build_point_pyramid`.
        keep_ratio: in (0, 1].
        sample_threshold: neighbourhoods per level after which sampling stops.

    Returns:
        ``num_stages`` limits, each >= 1.
    """
    if not 0 < keep_ratio <= 1:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    hists = [np.zeros(1, dtype=np.int64) for _ in range(num_stages)]
    seen = 0
    for cloud in point_clouds:
        points = cloud if isinstance(cloud, Tensor) else torch.from_numpy(np.asarray(cloud))
        levels = grid_pyramid_points(points.detach().cpu().double(), num_stages, voxel_size)
        for level, level_points in enumerate(levels):
            data = level_points.numpy()
            radius = np.nextafter(search_radius * 2**level, 0.0)  # strict "<", as radius_neighbors
            counts = cKDTree(data).query_ball_point(data, radius, return_length=True)
            hist = np.bincount(counts)
            if len(hist) > len(hists[level]):
                hist[: len(hists[level])] += hists[level]
                hists[level] = hist
            else:
                hists[level][: len(hist)] += hist
        seen += 1
        if min(int(h.sum()) for h in hists) > sample_threshold:
            break
    if seen == 0:
        raise ValueError("calibrate_neighbor_limits: point_clouds is empty")
    limits = []
    for hist in hists:
        cumulative = np.cumsum(hist)
        covered = cumulative >= keep_ratio * cumulative[-1]
        limits.append(max(int(np.argmax(covered)), 1))
    return limits
