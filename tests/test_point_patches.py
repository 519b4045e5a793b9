"""Point-to-node partition, with the reference's semantics (b23d.model.point_patches)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from b23d.model.point_patches import PointPatches, point_to_node_partition


def _cloud(n: int, seed: int = 0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(0.0, 1.0, (n, 3))).float()


def _check_partition(points, nodes, patches: PointPatches, max_points: int, min_points: int) -> None:
    num_points, num_nodes = len(points), len(nodes)
    distances = torch.cdist(points.double(), nodes.double())  # (N, M)
    nearest = distances.argmin(dim=1)
    torch.testing.assert_close(patches.point_to_node, nearest)
    torch.testing.assert_close(patches.node_sizes, torch.bincount(nearest, minlength=num_nodes))
    torch.testing.assert_close(patches.node_masks, patches.node_sizes > min_points)
    width = min(max_points, int(patches.node_sizes.max()))  # the reference trims to the largest node
    assert patches.knn_indices.shape == (num_nodes, width)
    torch.testing.assert_close(patches.knn_masks, patches.knn_indices < num_points)

    for node in range(num_nodes):
        row = patches.knn_indices[node]
        members = row[patches.knn_masks[node]]
        assigned = torch.nonzero(nearest == node).flatten()
        assert len(members) == min(len(assigned), width)
        assert bool((row[len(members) :] == num_points).all())  # valid entries first, then padding
        assert bool((nearest[members] == node).all())  # only points that chose this node
        member_dist = distances[members, node]
        # Nearest first; the reference ranks by the float32 expansion |x|^2 - 2 x.y + |y|^2, whose rounding
        # may swap members whose distances agree to ~1e-7.
        assert bool((member_dist[1:] >= member_dist[:-1] - 1e-6).all())
        if len(assigned) > max_points:  # the kept ones are the nearest of all assigned
            dropped = assigned[~torch.isin(assigned, members)]
            assert float(distances[dropped, node].min()) >= float(member_dist.max())


def test_partition_against_brute_force():
    points, nodes = _cloud(3000), _cloud(40, seed=1)
    patches = point_to_node_partition(points, nodes, max_points=64, min_points=5)
    _check_partition(points, nodes, patches, 64, 5)
    assert (patches.node_sizes > 64).any()  # the truncation path is exercised


def test_every_point_in_exactly_one_patch_when_nothing_is_truncated():
    points, nodes = _cloud(500), _cloud(20, seed=1)
    patches = point_to_node_partition(points, nodes, max_points=128, chunk_size=97)  # several chunks
    _check_partition(points, nodes, patches, 128, 5)
    members = patches.knn_indices[patches.knn_masks]
    assert sorted(members.tolist()) == list(range(len(points)))


def test_fewer_points_than_max_points_and_an_empty_node():
    points = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.05, 0.01, 0.0], [1.0, 1.0, 1.0]])
    nodes = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.1], [50.0, 50.0, 50.0]])  # the last is empty
    patches = point_to_node_partition(points, nodes, max_points=8, min_points=1)
    assert patches.knn_indices.shape == (3, 3)  # as wide as the largest node, not max_points
    assert patches.knn_indices[0].tolist() == [0, 2, 1]
    assert patches.knn_indices[1].tolist() == [3, 4, 4]
    assert bool((patches.knn_indices[2] == 4).all()) and not patches.knn_masks[2].any()
    assert patches.node_sizes.tolist() == [3, 1, 0]
    assert patches.node_masks.tolist() == [True, False, False]  # valid: more than min_points


def test_min_points_threshold_is_strict():
    points = torch.rand(6, 3) * 0.01
    nodes = torch.zeros(1, 3)
    assert point_to_node_partition(points, nodes, min_points=5).node_masks.tolist() == [True]
    assert point_to_node_partition(points, nodes, min_points=6).node_masks.tolist() == [False]


def test_nearest_node_uses_the_clamped_expansion_and_the_lower_index_on_ties():
    points = torch.tensor([[0.5, 0.0, 0.0], [2.0, 0.0, 0.0]])
    nodes = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])  # point 0 is equidistant
    patches = point_to_node_partition(points, nodes)
    assert patches.point_to_node.tolist() == [0, 2]
    # Far from the origin the float32 expansion rounds both distances to the same value: a tie, lower node.
    far = torch.tensor([[1000.0, 0.0, 0.0]])
    assert point_to_node_partition(
        far, torch.tensor([[1000.0, 0.0, 0.001], [1000.0, 0.0, 0.0]])
    ).point_to_node.tolist() == [0]


def test_partition_is_deterministic_on_ties():
    points = torch.zeros(10, 3)  # ten points at the same distance from node 0
    nodes = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    patches = point_to_node_partition(points, nodes, max_points=4)
    assert patches.knn_indices[0].tolist() == [0, 1, 2, 3]  # ties broken by point index
    assert patches.node_sizes.tolist() == [10, 0]


def test_patches_to_device():
    patches = point_to_node_partition(_cloud(100), _cloud(5, seed=1))
    moved = patches.to("cpu")
    assert moved is not patches
    torch.testing.assert_close(moved.knn_indices, patches.knn_indices)


@pytest.mark.parametrize(
    ("points", "nodes", "message"),
    [
        (torch.zeros(0, 3), torch.zeros(2, 3), "points"),
        (torch.zeros(5, 3), torch.zeros(0, 3), "nodes"),
        (torch.zeros(5, 2), torch.zeros(2, 3), "points"),
    ],
)
def test_partition_rejects_bad_input(points, nodes, message):
    with pytest.raises(ValueError, match=message):
        point_to_node_partition(points, nodes)
    with pytest.raises(ValueError, match="max_points"):
        point_to_node_partition(torch.zeros(5, 3), torch.zeros(2, 3), max_points=0)
