"""The point side of 2D3D-MATR, stage by stage against the golden fixture (tests/data/reference_2d3dmatr).

Pyramid (levels as sets, neighbour tables exactly up to the order of exactly tied distances), the
KPConv-FPN backbone with the reference's weights on the reference's pyramid, and the point-to-node
partition. Float tolerances are the fixture's (``compare``); each check prints its max abs / relative error.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from b23d.model.point_backbone import KPConvFPN
from b23d.model.point_patches import point_to_node_partition
from b23d.model.point_pyramid import (
    PointPyramid,
    build_point_pyramid,
    calibrate_neighbor_limits,
    grid_pyramid_points,
    grid_subsample,
)
from tests.support.reference_fixture import (
    compare,
    load_outputs,
    load_pair,
    load_reference_weights,
    reference_config,
)

NUM_STAGES = 4
VOXEL_SIZE, SEARCH_RADIUS = 0.05, 0.0625  # the reference's level-1 voxel and level-0 radius


@pytest.fixture(scope="module")
def pair() -> dict[str, np.ndarray]:
    return load_pair()


@pytest.fixture(scope="module")
def outputs() -> dict[str, np.ndarray]:
    return load_outputs()


def _levels(pair) -> list[torch.Tensor]:
    return [torch.from_numpy(pair[f"pyramid.points.{i}"]) for i in range(NUM_STAGES)]


def _sorted_rows(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


def _sq_distances(queries: np.ndarray, support: np.ndarray, table: np.ndarray) -> np.ndarray:
    """The reference's float32 (dx^2 + dy^2) + dz^2 along each row of a neighbour table (inf = padding)."""
    padded = np.concatenate([support, np.full((1, 3), np.inf, dtype=np.float32)])
    d = queries[:, None, :] - padded[table]
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]


def test_reference_config_is_the_one_these_tests_assume():
    derived = reference_config()["derived"]
    assert derived["grid_subsampling_voxel_sizes_levels_1_2_3"] == [
        VOXEL_SIZE,
        2 * VOXEL_SIZE,
        4 * VOXEL_SIZE,
    ]
    assert derived["neighbor_search_radii_levels_0_1_2_3"][0] == SEARCH_RADIUS


def test_grid_subsampling_gives_the_reference_levels_as_sets(pair):
    reference = _levels(pair)
    ours = grid_pyramid_points(reference[0], NUM_STAGES, VOXEL_SIZE)
    assert [len(p) for p in ours] == [len(p) for p in reference] == [8000, 6555, 2939, 841]
    for level in range(1, NUM_STAGES):
        # Bitwise, from the reference's previous level (a barycentre's float32 sum follows input order).
        from_reference = grid_subsample(reference[level - 1], VOXEL_SIZE * 2 ** (level - 1)).numpy()
        np.testing.assert_array_equal(_sorted_rows(from_reference), _sorted_rows(reference[level].numpy()))
        # From our own previous level, whose order differs: the same points up to float32 summation order.
        error = np.abs(_sorted_rows(ours[level].numpy()) - _sorted_rows(reference[level].numpy())).max()
        print(f"pyramid.points.{level}: as a set, max abs error {error:.3g} (from our own level {level - 1})")
        assert error <= 4 * np.finfo(np.float32).eps * np.abs(reference[level].numpy()).max()


def test_neighbour_tables_equal_the_reference(pair):
    reference = _levels(pair)
    limits = pair["pyramid.neighbor_limits"].tolist()
    pyramid = build_point_pyramid(
        reference[0], NUM_STAGES, VOXEL_SIZE, SEARCH_RADIUS, limits, level_points=reference
    )
    points = [p.numpy() for p in reference]
    tables = {
        "neighbors": [(i, i) for i in range(NUM_STAGES)],  # (query level, support level)
        "subsampling": [(i + 1, i) for i in range(NUM_STAGES - 1)],
        "upsampling": [(i, i + 1) for i in range(NUM_STAGES - 1)],
    }
    for name, levels in tables.items():
        for i, (query_level, support_level) in enumerate(levels):
            key = f"pyramid.{name}.{i}"
            ours, golden = getattr(pyramid, name)[i].numpy(), pair[key]
            assert ours.shape == golden.shape, f"{key}: shape {ours.shape} != {golden.shape}"
            differ = np.flatnonzero((ours != golden).any(axis=1))
            # Where the order differs, the rows hold the same neighbours at the same float32 distances:
            # only exactly tied distances are ordered differently (the reference's kd-tree order).
            q, s = points[query_level][differ], points[support_level]
            np.testing.assert_array_equal(np.sort(ours[differ], axis=1), np.sort(golden[differ], axis=1))
            np.testing.assert_array_equal(
                _sq_distances(q, s, ours[differ]), _sq_distances(q, s, golden[differ])
            )
            print(f"{key}: {golden.shape}, identical except {len(differ)} rows reordered within exact ties")
            if name != "subsampling":  # the fixture has ties in the subsampling tables only
                assert len(differ) == 0, key


def test_calibration_reproduces_the_reference_limits_on_the_pair(pair):
    limits = calibrate_neighbor_limits([pair["points"]], NUM_STAGES, VOXEL_SIZE, SEARCH_RADIUS)
    assert limits == pair["pyramid.neighbor_limits"].tolist() == [6, 23, 41, 35]


def _reference_pyramid(pair) -> PointPyramid:
    def tables(name: str, count: int) -> list[torch.Tensor]:
        return [torch.from_numpy(pair[f"pyramid.{name}.{i}"]) for i in range(count)]

    return PointPyramid(
        points=_levels(pair),
        neighbors=tables("neighbors", NUM_STAGES),
        subsampling=tables("subsampling", NUM_STAGES - 1),
        upsampling=tables("upsampling", NUM_STAGES - 1),
        voxel_size=VOXEL_SIZE,
        search_radius=SEARCH_RADIUS,
    )


def test_kpconv_fpn_reproduces_the_reference_backbone(pair, outputs):
    widths = reference_config()["config"]["model"]["point_backbone"]
    torch.manual_seed(1)  # a different draw than the file's: every kernel point must come from the file
    model = KPConvFPN(
        input_dim=widths["input_dim"], output_dim=widths["output_dim"], init_dim=widths["init_dim"]
    ).eval()
    model.load_state_dict(load_reference_weights("pcd_backbone."), strict=True)
    captured = {}
    model.encoder1_1.register_forward_hook(lambda module, args, out: captured.setdefault("encoder1_1", out))
    with torch.no_grad():
        out = model(torch.from_numpy(pair["feats"]), _reference_pyramid(pair))
    results = {"pcd_backbone.encoder1_1": captured["encoder1_1"]}
    results |= {f"pcd_backbone.pcd_feats_list.{i}": level for i, level in enumerate(out.levels)}
    for key, ours in results.items():
        abs_error, rel_error = compare(key, ours, outputs[key])
        line = f"{key}: max abs error {abs_error:.3g}, relative to max|golden| {rel_error:.3g}"
        if outputs[key].dtype == np.float16:  # stored rounded: also compare ours rounded the same way
            rounded = np.abs(ours.half().float().numpy() - outputs[key].astype(np.float32))
            line += f"; rounded to float16 as stored: max abs {rounded.max():.3g}, "
            line += f"{(rounded > 0).mean():.2%} of the values differ"
        print(line)
    assert out.coarse is out.levels[-1] and out.fine is out.levels[0]


def test_point_to_node_partition_reproduces_the_reference(pair, outputs):
    points, nodes = torch.from_numpy(pair["points"]), torch.from_numpy(pair["pyramid.points.3"])
    patches = point_to_node_partition(points, nodes, max_points=128, min_points=5)
    prefix = "point_to_node_partition."
    exact = {
        "point_to_node": patches.point_to_node,
        "pcd_node_sizes": patches.node_sizes,
        "pcd_node_masks": patches.node_sizes > 0,
        "pcd_node_knn_masks": patches.knn_masks,
    }
    for key, ours in exact.items():
        np.testing.assert_array_equal(ours.numpy(), outputs[prefix + key], err_msg=key)
    np.testing.assert_array_equal(patches.node_masks.numpy(), outputs["coarse_matching.pcd_node_masks"])

    # Member order: identical except where member distances tie exactly (the reference's topk order).
    ours, golden = patches.knn_indices.numpy(), outputs[prefix + "pcd_node_knn_indices"]
    assert ours.shape == golden.shape == (841, 30)
    # The reference's squared distances: the float32 expansion |x|^2 - 2 x.y + |y|^2, clamped at 0.
    matrix = (points.square().sum(1, keepdim=True) - 2.0 * points @ nodes.T + nodes.square().sum(1)).clamp(
        min=0
    )
    padded = torch.cat([matrix, torch.full((1, len(nodes)), torch.inf)]).numpy()  # (N + 1, M)
    columns = np.arange(len(nodes))[:, None]

    def sq(table: np.ndarray) -> np.ndarray:
        return padded[table, columns]  # (M, K) each member's distance to its node

    differ = ours != golden
    np.testing.assert_array_equal(np.sort(ours, axis=1), np.sort(golden, axis=1))
    np.testing.assert_array_equal(sq(ours), sq(golden), err_msg="member order differs outside exact ties")
    print(f"{prefix}pcd_node_knn_indices: identical except {int(differ.sum())} entries swapped within ties")


def test_our_own_pyramid_gives_the_reference_features_up_to_point_order(pair, outputs):
    """The production path: our grid subsampling (another point order, last-bit barycentres) and our
    radius search, then the backbone; the coarse and fine features match the reference's once each of
    our points is paired with the same reference point."""
    points = torch.from_numpy(pair["points"])
    limits = pair["pyramid.neighbor_limits"].tolist()
    pyramid = build_point_pyramid(points, NUM_STAGES, VOXEL_SIZE, SEARCH_RADIUS, limits)
    widths = reference_config()["config"]["model"]["point_backbone"]
    model = KPConvFPN(widths["input_dim"], widths["output_dim"], widths["init_dim"]).eval()
    model.load_state_dict(load_reference_weights("pcd_backbone."), strict=True)
    with torch.no_grad():
        out = model(torch.from_numpy(pair["feats"]), pyramid)
    for level in (0, NUM_STAGES - 1):
        key = f"pcd_backbone.pcd_feats_list.{level}"
        reference_points = torch.from_numpy(pair[f"pyramid.points.{level}"])
        distances, match = torch.cdist(pyramid.points[level].double(), reference_points.double()).min(dim=1)
        assert float(distances.max()) < 1e-5 and len(set(match.tolist())) == len(match)  # a bijection
        golden = outputs[key][match.numpy()]
        abs_error, rel_error = compare(key, out.levels[level], golden)
        print(f"{key} (our pyramid): max abs error {abs_error:.3g}, relative {rel_error:.3g}")
