"""Grid subsampling, radius neighbours, the voxel pyramid and neighbour-limit calibration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from b23d.config import PointBackboneConfig
from b23d.data.dataset import PairDataset
from b23d.model.point_pyramid import (
    PointPyramid,
    build_point_pyramid,
    calibrate_neighbor_limits,
    calibrate_neighbor_limits_on_root,
    grid_subsample,
    radius_neighbors,
)


def _cloud(n: int, seed: int = 0, extent: float = 1.0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(0.0, extent, (n, 3))).float()


def _lattice(spacing: float, size: int) -> torch.Tensor:
    """(size * size, 3) points of a square lattice in the z = 0 plane."""
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    return torch.from_numpy(np.stack([i.ravel() * spacing, j.ravel() * spacing, np.zeros(i.size)], 1)).float()


def _brute_force_neighbors(queries: torch.Tensor, support: torch.Tensor, radius: float, limit: int) -> list:
    distances = torch.cdist(queries.double(), support.double())
    rows = []
    for row in distances:
        inside = torch.nonzero(row < radius).flatten()
        rows.append(inside[torch.argsort(row[inside])][:limit].tolist())
    return rows


# --- grid subsampling -------------------------------------------------------------------------------------


def test_grid_subsample_gives_one_barycentre_per_occupied_voxel():
    points = _cloud(2000, extent=0.5)
    voxel = 0.1
    result = grid_subsample(points, voxel)

    keys = np.floor(points.double().numpy() / voxel).astype(np.int64)
    expected = {}
    for key, point in zip(map(tuple, keys), points.double().numpy(), strict=True):
        expected.setdefault(key, []).append(point)
    expected = np.array(sorted(np.mean(v, axis=0).tolist() for v in expected.values()))
    assert result.shape == (len(expected), 3)
    got = np.array(sorted(result.double().numpy().tolist()))
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_grid_subsample_barycentre_of_one_voxel_and_dtype():
    points = torch.tensor([[0.01, 0.02, 0.03], [0.03, 0.04, 0.05], [0.05, 0.0, 0.01]], dtype=torch.float64)
    result = grid_subsample(points, 0.1)
    assert result.dtype == torch.float64
    torch.testing.assert_close(result, points.mean(dim=0, keepdim=True))


def test_grid_subsample_is_the_float32_sequential_barycentre():
    points = torch.tensor([[0.1, 0.2, 0.3], [0.7, 0.1, 0.2], [0.3, 0.3, 0.1]], dtype=torch.float32) * 0.09
    result = grid_subsample(points, 0.1)
    data = points.numpy()
    total = (data[0] + data[1]) + data[2]  # float32, input order
    np.testing.assert_array_equal(result.numpy()[0], total * (np.float32(1.0) / np.float32(3.0)))


def test_grid_subsample_negative_coordinates_split_at_zero():
    points = torch.tensor([[-0.01, 0.0, 0.0], [0.01, 0.0, 0.0]])
    assert len(grid_subsample(points, 0.1)) == 2  # floor puts -0.01 and 0.01 in different voxels


# --- radius neighbours ------------------------------------------------------------------------------------


@pytest.mark.parametrize("limit", [1, 5, 40])
def test_radius_neighbors_matches_brute_force(limit):
    support, queries = _cloud(400, seed=1), _cloud(120, seed=2)
    radius = 0.15
    result = radius_neighbors(queries, support, radius, limit)
    expected = _brute_force_neighbors(queries, support, radius, limit)

    assert result.dtype == torch.long and result.shape[0] == len(queries)
    assert result.shape[1] == min(limit, max(len(r) for r in expected))  # all-padding columns trimmed
    for row, want in zip(result.tolist(), expected, strict=True):
        assert row[: len(want)] == want  # nearest first, within radius, at most `limit`
        assert all(i == len(support) for i in row[len(want) :])  # padding


def _float32_reference(queries: torch.Tensor, support: torch.Tensor, radius: float, limit: int) -> np.ndarray:
    """The reference's search written out: float32 (dx^2 + dy^2) + dz^2 < r * r, nearest first, ties by
    index, min(limit, largest count) columns, padded with len(support)."""
    q, s = queries.numpy().astype(np.float32), support.numpy().astype(np.float32)
    d = q[:, None, :] - s[None]
    sq = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]
    r2 = np.float32(radius) * np.float32(radius)
    rows = [
        sorted(np.flatnonzero(row < r2).tolist(), key=lambda j, row=row: (row[j], j))[:limit] for row in sq
    ]
    width = max(1, max(len(r) for r in rows))
    return np.array([r + [len(s)] * (width - len(r)) for r in rows])


def test_radius_neighbors_equal_the_float32_reference_with_ties():
    lattice = _lattice(0.025, 12)  # many exactly equal distances
    jittered = _cloud(300, seed=3, extent=0.3)
    for queries, support, radius, limit in (
        (lattice, lattice, 0.0625, 40),
        (lattice[::3], lattice, 0.0625, 9),  # the cut falls inside a ring of equal distances
        (jittered, jittered, 0.05, 10),
    ):
        expected = _float32_reference(queries, support, radius, limit)
        np.testing.assert_array_equal(radius_neighbors(queries, support, radius, limit).numpy(), expected)


def test_radius_neighbors_decide_at_the_float32_boundary():
    # A neighbour at exactly r: the float64 tree (searching slightly past r) proposes it, and the float32
    # test d^2 < r * r rejects it; one float32 step closer it is inside.
    support = torch.tensor([[0.0, 0.0, 0.0], [np.float32(0.3), 0.0, 0.0]])
    assert radius_neighbors(support[:1], support, float(np.float32(0.3)), 4).tolist() == [[0]]
    inside = torch.tensor([[0.0, 0.0, 0.0], [float(np.nextafter(np.float32(0.3), np.float32(0))), 0.0, 0.0]])
    assert radius_neighbors(inside[:1], inside, float(np.float32(0.3)), 4).tolist() == [[0, 1]]


def test_radius_neighbors_query_without_neighbours_is_all_padding():
    support = _cloud(50)
    result = radius_neighbors(torch.tensor([[10.0, 10.0, 10.0]]), support, 0.1, 8)
    assert result.tolist() == [[50]]


def test_radius_neighbors_radius_is_strict():
    support = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.25, 0.0, 0.0]], dtype=torch.float64)
    result = radius_neighbors(support[:1], support, 0.5, 3)
    assert result.tolist() == [[0, 2]]  # the point at exactly 0.5 is outside


# --- pyramid ----------------------------------------------------------------------------------------------


def test_build_point_pyramid_shapes_and_semantics():
    points = _cloud(3000, extent=1.0)
    limits = [20, 20, 20, 20]
    pyramid = build_point_pyramid(points, 4, 0.05, 0.0625, limits)

    assert isinstance(pyramid, PointPyramid) and pyramid.num_stages == 4
    assert pyramid.points[0] is points
    lengths = pyramid.lengths
    assert lengths[0] == 3000 and all(a > b for a, b in zip(lengths, lengths[1:], strict=False))
    torch.testing.assert_close(pyramid.points[1], grid_subsample(points, 0.05))
    torch.testing.assert_close(pyramid.points[3], grid_subsample(pyramid.points[2], 0.2))
    assert len(pyramid.neighbors) == 4 and len(pyramid.subsampling) == 3 and len(pyramid.upsampling) == 3

    for level in range(4):
        neighbors = pyramid.neighbors[level]
        assert neighbors.shape[0] == lengths[level] and neighbors.shape[1] <= limits[level]
        assert int(neighbors.max()) <= lengths[level]
        torch.testing.assert_close(neighbors[:, 0], torch.arange(lengths[level]))  # itself, distance 0
    for level in range(3):
        radius = 0.0625 * 2**level
        sub = pyramid.subsampling[level]
        assert sub.shape[0] == lengths[level + 1] and sub.shape[1] <= limits[level]
        expected = _brute_force_neighbors(pyramid.points[level + 1][:20], pyramid.points[level], radius, 20)
        for row, want in zip(sub[:20].tolist(), expected, strict=True):
            assert row[: len(want)] == want
        up = pyramid.upsampling[level]  # level l in level l + 1, radius 2 r, limit of level l + 1
        assert up.shape[0] == lengths[level] and up.shape[1] <= limits[level + 1]
        expected = _brute_force_neighbors(
            pyramid.points[level][:20], pyramid.points[level + 1], 2 * radius, 20
        )
        for row, want in zip(up[:20].tolist(), expected, strict=True):
            assert len(want) > 0 and row[: len(want)] == want


def test_build_point_pyramid_takes_given_level_points():
    points = _cloud(2000)
    ours = build_point_pyramid(points, 3, 0.1, 0.125, [20, 20, 20])
    generator = torch.Generator().manual_seed(0)
    shuffled = [points] + [p[torch.randperm(len(p), generator=generator)] for p in ours.points[1:]]
    given = build_point_pyramid(points, 3, 0.1, 0.125, [20, 20, 20], level_points=shuffled)
    assert all(torch.equal(a, b) for a, b in zip(given.points, shuffled, strict=True))
    # Same graphs up to the renaming of the points: compare neighbour coordinates.
    for level in range(3):
        pad = lambda p: torch.cat([p, torch.full((1, 3), -1.0)])  # noqa: E731
        a = pad(ours.points[level])[ours.neighbors[level]].sum(1)
        order = torch.cdist(ours.points[level], given.points[level]).argmin(0)  # given row -> our row
        b = pad(given.points[level])[given.neighbors[level]].sum(1)
        torch.testing.assert_close(b, a[order])
    with pytest.raises(ValueError, match="level_points"):
        build_point_pyramid(points, 3, 0.1, 0.125, [20, 20, 20], level_points=shuffled[:2])
    with pytest.raises(ValueError, match="input points"):
        build_point_pyramid(points, 3, 0.1, 0.125, [20, 20, 20], level_points=[points + 1.0, *shuffled[1:]])


def test_pyramid_to_device_copies_every_level():
    pyramid = build_point_pyramid(_cloud(300), 3, 0.1, 0.125, [10, 10, 10])
    moved = pyramid.to("cpu")
    assert moved is not pyramid and moved.lengths == pyramid.lengths
    assert (moved.voxel_size, moved.search_radius) == (0.1, 0.125)
    for name in ("points", "neighbors", "subsampling", "upsampling"):
        for a, b in zip(getattr(moved, name), getattr(pyramid, name), strict=True):
            torch.testing.assert_close(a, b)


def test_single_stage_pyramid_has_no_sampling_lists():
    pyramid = build_point_pyramid(_cloud(100), 1, 0.05, 0.1, [8])
    assert pyramid.num_stages == 1 and pyramid.subsampling == [] and pyramid.upsampling == []


@pytest.mark.parametrize(
    ("points", "kwargs", "message"),
    [
        (torch.zeros(10, 2), {}, r"\(N, 3\)"),
        (torch.zeros(0, 3), {}, "empty"),
        (torch.tensor([[0.0, float("nan"), 0.0]]), {}, "NaN"),
        (torch.zeros(10, 3), {"neighbor_limits": [10, 10]}, "neighbor_limits"),
        (torch.zeros(10, 3), {"voxel_size": 0.0}, "voxel_size"),
        (torch.zeros(10, 3), {"search_radius": -1.0}, "search_radius"),
        (torch.zeros(10, 3), {"neighbor_limits": [10, 0, 10, 10]}, "limit"),
    ],
)
def test_build_point_pyramid_rejects_bad_input(points, kwargs, message):
    args = {
        "num_stages": 4,
        "voxel_size": 0.05,
        "search_radius": 0.0625,
        "neighbor_limits": [10] * 4,
    } | kwargs
    with pytest.raises(ValueError, match=message):
        build_point_pyramid(points, **args)


# --- calibration ------------------------------------------------------------------------------------------


def test_calibration_on_a_lattice_gives_the_interior_count():
    # Spacing 0.025, radius 0.0625: lattice offsets with i^2 + j^2 < 6.25 -> 21 points. Edge points have
    # fewer, but with 80 % interior points the 0.8 quantile is the interior count.
    lattice = _lattice(0.025, 60)
    limits = calibrate_neighbor_limits([lattice], num_stages=1, voxel_size=0.05, search_radius=0.0625)
    assert limits == [21]
    counts = (torch.cdist(lattice, lattice) < 0.0625).sum(dim=1)
    assert float((counts <= 21).float().mean()) >= 0.8 > float((counts <= 20).float().mean())


def test_calibration_returns_sensible_limits_per_level():
    clouds = [_cloud(1500, seed=s).numpy() for s in range(2)]  # numpy input is accepted
    limits = calibrate_neighbor_limits(clouds, num_stages=4, voxel_size=0.05, search_radius=0.0625)
    assert len(limits) == 4 and all(isinstance(x, int) and x >= 1 for x in limits)
    full = calibrate_neighbor_limits(clouds, 4, 0.05, 0.0625, keep_ratio=1.0)
    low = calibrate_neighbor_limits(clouds, 4, 0.05, 0.0625, keep_ratio=0.3)
    assert all(a <= b <= c for a, b, c in zip(low, limits, full, strict=True))
    # keep_ratio 1 covers every neighbourhood: the largest one of the cloud
    pyramid = build_point_pyramid(torch.from_numpy(clouds[0]), 4, 0.05, 0.0625, [10_000] * 4)
    largest = [n.shape[1] for n in pyramid.neighbors]
    assert calibrate_neighbor_limits(clouds[:1], 4, 0.05, 0.0625, keep_ratio=1.0) == largest


def test_calibration_stops_after_sample_threshold():
    consumed = []

    def clouds():
        for seed in range(10):
            consumed.append(seed)
            yield _cloud(500, seed=seed)

    calibrate_neighbor_limits(clouds(), 2, 0.1, 0.125, sample_threshold=0)
    assert consumed == [0]


DEMO_ROOT = Path(__file__).resolve().parents[1] / "assets" / "demo"


def test_calibration_on_a_prepared_root_reads_augmented_subsampled_clouds():
    config = PointBackboneConfig(max_points=3000)
    limits = calibrate_neighbor_limits_on_root(DEMO_ROOT, config, split="test", sample_threshold=500, seed=4)
    dataset = PairDataset(DEMO_ROOT, "test", augment=True, max_points=3000, seed=4)
    clouds = [dataset[i].points for i in range(2)]  # the coarsest level passes 500 within two clouds
    assert all(len(c) == 3000 for c in clouds)
    assert limits == calibrate_neighbor_limits(clouds, 4, 0.05, 0.0625, sample_threshold=500)
    with pytest.raises(FileNotFoundError, match="train"):
        calibrate_neighbor_limits_on_root(DEMO_ROOT, config)  # the demo root has a test split only


def test_calibration_rejects_bad_arguments():
    with pytest.raises(ValueError, match="empty"):
        calibrate_neighbor_limits([], 4, 0.05, 0.0625)
    with pytest.raises(ValueError, match="keep_ratio"):
        calibrate_neighbor_limits([_cloud(10)], 4, 0.05, 0.0625, keep_ratio=1.5)
