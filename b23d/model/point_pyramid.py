"""Voxel pyramid of a point cloud and the radius-neighbour graphs KPConv-FPN runs on, as 2D3D-MATR has them.

Level 0 is the input cloud (the data code has already subsampled it randomly); level ``l >= 1`` holds the
barycentres of the occupied voxels of size ``voxel_size * 2**(l - 1)`` of level ``l - 1`` (0.05, 0.1,
0.2 m for the reference's 4 levels; the reference spells this as a base voxel of 0.025 m doubled before
every subsampling). The conv radius of level ``l`` is ``r_l = search_radius * 2**l`` (0.0625 m at level
0). Per level, with ``limit_l = neighbor_limits[l]``:

- ``neighbors[l]``: level ``l`` queries in level ``l``, radius ``r_l``, at most ``limit_l``;
- ``subsampling[l]``: level ``l + 1`` queries in level ``l``, radius ``r_l``, at most ``limit_l``;
- ``upsampling[l]``: level ``l`` queries in level ``l + 1``, radius ``2 r_l``, at most ``limit_{l+1}``.

Neighbour semantics are the reference's: a support point is a neighbour iff, in float32,
``(dx^2 + dy^2) + dz^2 < r^2`` (strict); each row runs from the nearest neighbour outwards; a table is
``min(limit, largest count)`` wide and keeps the closest ``limit``; padding is the index ``len(support)``.
Rows with exactly equal distances order them by support index (the reference's order there is its
kd-tree's; only the float summation order depends on it). Grid subsampling reproduces the reference's
float32 barycentres, ordered by voxel key; the reference's order (that of a hash map) is not reproduced,
so :func:`build_point_pyramid` also accepts the level points ready-made. Everything runs on the CPU
(NumPy and SciPy's cKDTree) whatever the input's device; the results are moved back to it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

if TYPE_CHECKING:
    from b23d.config import PointBackboneConfig

_LEVEL_FIELDS = ("points", "neighbors", "subsampling", "upsampling")
_RADIUS_SLACK = 1e-6  # relative: the float64 tree search reaches past r; the float32 test then decides
_RANK_SLACK = 4  # extra nearest candidates, so that float64 vs float32 rounding cannot move the limit cut


@dataclass
class PointPyramid:
    """Points and neighbour indices of every level; ``L`` = number of levels, ``N_l`` = points at level l.

    All index tensors are int64 and use the support's length as padding.
    """

    points: list[Tensor]  # L x (N_l, 3) float
    neighbors: list[Tensor]  # L x (N_l, H_l), indices into level l
    subsampling: list[Tensor]  # (L - 1) x (N_{l+1}, H_l), indices into level l
    upsampling: list[Tensor]  # (L - 1) x (N_l, H_{l+1}'), indices into level l + 1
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


def _float32(points: Tensor) -> np.ndarray:
    return np.ascontiguousarray(points.detach().cpu().numpy(), dtype=np.float32)


def grid_subsample(points: Tensor, voxel_size: float) -> Tensor:
    """Barycentre of the points of every occupied voxel, computed as the reference does, in float32.

    Voxels are counted from ``origin = floor(min / v) * v`` (per axis); a point's voxel is
    ``floor((p - origin) / v)``; a barycentre is the float32 sum of its points in input order times
    ``float32(1 / count)``.

    Args:
        points: (N, 3) float.
        voxel_size: voxel edge length, > 0.

    Returns:
        (M, 3) barycentres, one per occupied voxel, ordered by voxel (x slowest, z fastest); same device
        and dtype as ``points``.
    """
    _check_points(points, "grid_subsample points")
    if not voxel_size > 0:
        raise ValueError(f"grid_subsample: voxel_size must be > 0, got {voxel_size}")
    data, v = _float32(points), np.float32(voxel_size)
    origin = np.floor(data.min(axis=0) / v) * v  # (3,)
    coords = np.floor((data - origin) / v).astype(np.int64)  # (N, 3)
    extent = coords.max(axis=0) + 1  # (3,)
    keys = (coords[:, 0] * extent[1] + coords[:, 1]) * extent[2] + coords[:, 2]  # (N,) one int per voxel
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3), dtype=np.float32)
    np.add.at(sums, inverse.reshape(-1), data)  # sequential, in input order
    centres = sums * (np.float32(1.0) / counts.astype(np.float32))[:, None]
    return torch.from_numpy(centres).to(device=points.device, dtype=points.dtype)


def radius_neighbors(queries: Tensor, support: Tensor, radius: float, limit: int) -> Tensor:
    """Radius neighbours with the reference's semantics (module docstring): nearest first, float32 strict.

    A float64 kd-tree proposes the ``limit + 4`` nearest candidates within a slightly larger radius; the
    reference's float32 distance then decides membership and order (ties by support index).

    Args:
        queries: (M, 3) float.
        support: (N, 3) float.
        radius: search radius (strict: squared distance < radius^2, in float32).
        limit: maximum neighbours per query, >= 1.

    Returns:
        (M, H) int64 on ``queries.device``, H = min(limit, largest neighbour count) (at least 1); each
        row nearest first, padded with N.
    """
    _check_points(queries, "radius_neighbors queries")
    _check_points(support, "radius_neighbors support")
    if not radius > 0:
        raise ValueError(f"radius_neighbors: radius must be > 0, got {radius}")
    if int(limit) < 1:
        raise ValueError(f"radius_neighbors: limit must be >= 1, got {limit}")
    limit = int(limit)
    q, s = _float32(queries), _float32(support)
    num_support = len(s)
    k = min(limit + _RANK_SLACK, num_support)
    tree = cKDTree(s.astype(np.float64))
    _, indices = tree.query(
        q.astype(np.float64), k=k, distance_upper_bound=float(radius) * (1.0 + _RADIUS_SLACK)
    )
    indices = indices.reshape(len(q), k)  # k = 1 returns a flat array; missing entries are num_support

    # The reference's float32 test and order: (dx^2 + dy^2) + dz^2 < r * r.
    padded = np.concatenate([s, np.zeros((1, 3), dtype=np.float32)])
    delta = q[:, None, :] - padded[indices]  # (M, k, 3)
    sq = delta * delta
    sq_distances = (sq[..., 0] + sq[..., 1]) + sq[..., 2]  # (M, k) float32
    r32 = np.float32(radius)
    inside = (indices < num_support) & (sq_distances < r32 * r32)
    # One sort by (distance, index): non-negative float32 bits order like the floats, so the key
    # (bits << 32) | index sorts by distance, ties by support index; padding (inf) goes last.
    bits = np.where(inside, sq_distances, np.float32(np.inf)).view(np.int32).astype(np.int64)
    keys = np.sort((bits << 32) | np.where(inside, indices, num_support), axis=1)
    indices = keys & 0xFFFFFFFF
    width = max(min(limit, int(inside.sum(axis=1).max())), 1)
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
    level_points: Sequence[Tensor] | None = None,
) -> PointPyramid:
    """Voxel pyramid and neighbour graphs of one cloud (see the module docstring for the layout).

    Args:
        points: (N, 3) float, level 0.
        num_stages: number of levels L (4 in the reference).
        voxel_size: voxel size of level 1 (0.05 m); doubles per level.
        search_radius: conv radius of level 0 (0.0625 m); doubles per level.
        neighbor_limits: L maximum neighbour counts, e.g. from :func:`calibrate_neighbor_limits`.
        level_points: the L levels ready-made (level 0 = ``points``), e.g. another implementation's grid
            subsampling, whose point order differs from ours; only the neighbour graphs are computed.

    Returns:
        The :class:`PointPyramid`, on ``points.device``.
    """
    if len(neighbor_limits) != num_stages:
        raise ValueError(
            f"neighbor_limits: expected {num_stages} limits (one per stage), got {len(neighbor_limits)}"
        )
    if not search_radius > 0:
        raise ValueError(f"search_radius must be > 0, got {search_radius}")
    if level_points is None:
        levels = grid_pyramid_points(points, num_stages, voxel_size)
    else:
        if len(level_points) != num_stages:
            raise ValueError(f"level_points: expected {num_stages} levels, got {len(level_points)}")
        for level, level_cloud in enumerate(level_points):
            _check_points(level_cloud, f"level_points[{level}]")
        if level_points[0].shape != points.shape or not torch.equal(level_points[0].to(points), points):
            raise ValueError("level_points[0] must be the input points")
        levels = [p.to(points) for p in level_points]
    neighbors, subsampling, upsampling = [], [], []
    for level in range(num_stages):
        radius, limit = search_radius * 2**level, neighbor_limits[level]
        neighbors.append(radius_neighbors(levels[level], levels[level], radius, limit))
        if level + 1 < num_stages:
            subsampling.append(radius_neighbors(levels[level + 1], levels[level], radius, limit))
            upsampling.append(
                radius_neighbors(levels[level], levels[level + 1], 2 * radius, neighbor_limits[level + 1])
            )
    return PointPyramid(levels, neighbors, subsampling, upsampling, voxel_size, search_radius)


def calibrate_neighbor_limits(
    point_clouds: Iterable[Tensor | np.ndarray],
    num_stages: int,
    voxel_size: float,
    search_radius: float,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
) -> list[int]:
    """Neighbour limits as the reference calibrates them (vision3d's ``calibrate_neighbors_pack_mode``).

    The sizes of the ``neighbors`` neighbourhoods of every level are histogrammed over the clouds in
    order, up to a cap ``ceil(4/3 pi (search_radius / base_voxel + 1)^3)`` with ``base_voxel =
    voxel_size / 2`` (180 bins for the reference; a neighbourhood reaching the cap is not counted).
    Sampling stops once every level has seen more than ``sample_threshold`` neighbourhoods. Level
    ``l``'s limit is the number of sizes whose cumulative share stays below ``keep_ratio``: the smallest
    size that covers ``keep_ratio`` of its neighbourhoods.

    Args:
        point_clouds: (N, 3) clouds as the model receives them (the reference: its training samples,
            randomly subsampled to ``max_points`` and augmented).
        num_stages, voxel_size, search_radius: as for :func:`build_point_pyramid`.
        keep_ratio: in (0, 1].
        sample_threshold: neighbourhoods per level after which sampling stops.

    Returns:
        ``num_stages`` limits, each >= 1.
    """
    if not 0 < keep_ratio <= 1:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    num_bins = math.ceil(4.0 / 3.0 * math.pi * (search_radius / (voxel_size / 2.0) + 1.0) ** 3)
    hists = np.zeros((num_stages, num_bins), dtype=np.int64)
    seen = 0
    for cloud in point_clouds:
        points = cloud if isinstance(cloud, Tensor) else torch.from_numpy(np.asarray(cloud))
        levels = grid_pyramid_points(points.detach().cpu().float(), num_stages, voxel_size)
        for level, level_points in enumerate(levels):
            neighbors = radius_neighbors(level_points, level_points, search_radius * 2**level, num_bins)
            counts = (neighbors < len(level_points)).sum(dim=1).numpy()
            hists[level] += np.bincount(counts, minlength=num_bins)[:num_bins]
        seen += 1
        if hists.sum(axis=1).min() > sample_threshold:
            break
    if seen == 0:
        raise ValueError("calibrate_neighbor_limits: point_clouds is empty")
    cumulative = np.cumsum(hists, axis=1)  # (L, bins)
    limits = (cumulative < keep_ratio * cumulative[:, -1:]).sum(axis=1)
    return [max(int(limit), 1) for limit in limits]


def calibrate_neighbor_limits_on_root(
    root: str | os.PathLike[str],
    config: PointBackboneConfig,
    split: str = "train",
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
    seed: int = 0,
) -> list[int]:
    """:func:`calibrate_neighbor_limits` on a prepared root, on the clouds the reference calibrates on.

    The reference calibrates at start-up on its training set as training sees it: each fragment
    randomly subsampled to ``max_points`` and augmented, in dataset order, until every level has more
    than ``sample_threshold`` neighbourhoods (a few fragments).

    Args:
        root: a prepared root (``metadata/<split>.pkl`` and ``data/``, docs/DATA.md).
        config: the point backbone whose pyramid is calibrated (stages, voxel, radius, max_points).
        split: the split to read (the reference: its training split).
        keep_ratio, sample_threshold: as for :func:`calibrate_neighbor_limits`.
        seed: seed of the subsampling and augmentation draws.

    Returns:
        ``config.num_stages`` limits.
    """
    from b23d.data.dataset import PairDataset  # the data layer, only for this entry point

    dataset = PairDataset(root, split, augment=True, max_points=config.max_points, seed=seed)
    clouds = (dataset[index].points for index in range(len(dataset)))
    return calibrate_neighbor_limits(
        clouds, config.num_stages, config.voxel_size, config.init_radius, keep_ratio, sample_threshold
    )
