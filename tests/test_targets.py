"""Ground-truth patch pairs and fine correspondences (b23d.losses.targets)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from b23d.data.sample import PairSample
from b23d.geometry import (
    apply_transform,
    backproject,
    intrinsics_matrix,
    invert_transform,
    make_transform,
    pixel_grid,
    project,
)
from b23d.losses.targets import (
    FineTargets,
    PatchTargets,
    build_fine_targets,
    build_patch_candidates,
    build_patch_targets,
)
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.point_patches import PointPatches, point_to_node_partition

HEIGHT, WIDTH = 80, 160  # patch grids 4x8, 2x4, 1x2: 42 tokens
LAYOUT = ImagePatchLayout(HEIGHT, WIDTH)
# At 2 m with f = 100 one pixel is 2 cm, so the 3.75 cm radius reaches 1 px (and diagonals), not 2 px.
K = intrinsics_matrix(100.0, 100.0, 80.0, 40.0)
CLOUD_TO_IMAGE = make_transform(
    np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.3, -0.2, 0.5])
)


def make_sample(depth: np.ndarray, camera_points: np.ndarray) -> PairSample:
    """A pair whose cloud is ``camera_points`` moved to a cloud frame (ground truth CLOUD_TO_IMAGE)."""
    cloud = apply_transform(invert_transform(CLOUD_TO_IMAGE), camera_points)
    return PairSample(
        image=torch.zeros(depth.shape),
        depth=torch.as_tensor(depth, dtype=torch.float32),
        points=torch.as_tensor(cloud, dtype=torch.float32),
        intrinsics=torch.as_tensor(K, dtype=torch.float32),
        cloud_to_image=torch.as_tensor(CLOUD_TO_IMAGE, dtype=torch.float32),
        scene_name="test",
        image_file="test.png",
    )


def single_patch(num_points: int) -> PointPatches:
    """One node holding all points."""
    indices = torch.arange(num_points).unsqueeze(0)
    return PointPatches(
        point_to_node=torch.zeros(num_points, dtype=torch.long),
        node_sizes=torch.tensor([num_points]),
        node_masks=torch.tensor([True]),
        knn_indices=indices,
        knn_masks=torch.ones_like(indices, dtype=torch.bool),
    )


@pytest.fixture(scope="module")
def plane_block() -> tuple[PairSample, PatchTargets]:
    """A plane at 2 m filling the image; the cloud is one point per pixel of the block u 40..59, v 20..39
    (exactly scale-0 token (1, 2)), all in one node."""
    depth = np.full((HEIGHT, WIDTH), 2.0)
    v, u = np.mgrid[20:40, 40:60]
    uv = np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.float64)
    sample = make_sample(depth, backproject(uv, np.full(len(uv), 2.0), K))
    return sample, build_patch_targets(sample, sample.points, single_patch(len(uv)), LAYOUT)


def token(scale: int, row: int, col: int) -> int:
    return LAYOUT.offsets[scale] + row * LAYOUT.grid_shapes[scale][1] + col


# ----------------------------------------------------------------------------- numbers


def test_plane_block_overlaps_where_expected(plane_block):
    _, targets = plane_block
    dense = targets.dense()
    ratios = {
        int(t): (float(i), float(p))
        for t, i, p in zip(targets.image_indices, targets.image_ratios, targets.point_ratios, strict=True)
    }
    # The token the block fills: every grid pixel and every point corresponds.
    assert ratios[token(0, 1, 2)] == pytest.approx((1.0, 1.0))
    # Right neighbour: its grid column u = 60 (10 of 100 grid pixels) is 1 px from the points at u = 59
    # (20 of 400 points); u = 58 -> 60 is 2 px = 4 cm, too far.
    assert ratios[token(0, 1, 3)] == pytest.approx((0.1, 0.05))
    assert ratios[token(0, 2, 2)] == pytest.approx((0.1, 0.05))  # below: grid row v = 40
    assert ratios[token(0, 2, 3)] == pytest.approx((0.01, 0.0025))  # (60, 40) <-> (59, 39): sqrt(2) px
    # Above and left the nearest grid pixels (v = 18, u = 38) are 2 px away: no overlap.
    assert dense[token(0, 0, 2), 0] == 0 and dense[token(0, 1, 1), 0] == 0
    # Scale 1 token (0, 1) covers u 40..79, v 0..39: grid columns 40..60 (11) x rows 20..38 (10) of 400.
    assert ratios[token(1, 0, 1)] == pytest.approx((110 / 400, 1.0))
    assert dense[token(1, 0, 1), 0] == pytest.approx(110 / 400)
    # Scale 2 token (0, 0) covers u 0..79: grid pixels u 40..60, v 20..40 (11 x 11) of 1600.
    assert ratios[token(2, 0, 0)] == pytest.approx((121 / 1600, 1.0))
    # Nothing else overlaps.
    expected = {
        token(0, 1, 2),
        token(0, 1, 3),
        token(0, 2, 2),
        token(0, 2, 3),
        token(1, 0, 1),
        token(1, 1, 1),
    }
    expected |= {token(2, 0, 0)}
    assert set(ratios) == expected
    assert torch.equal(targets.overlaps, torch.minimum(targets.image_ratios, targets.point_ratios))


def brute_force(sample, points, patches, layout, stride=2, r3=0.0375, r2=8.0):
    """Direct (T, M) image / point hit counts from the full pixel-point correspondence matrix."""
    depth = sample.depth.double().numpy()
    grid_uv = pixel_grid(layout.height, layout.width)
    on_grid = (grid_uv[:, 0] % stride == 0) & (grid_uv[:, 1] % stride == 0)
    grid_uv = grid_uv[on_grid]
    d = depth[grid_uv[:, 1].astype(int), grid_uv[:, 0].astype(int)]
    lifted = backproject(grid_uv, d, K)
    camera = apply_transform(CLOUD_TO_IMAGE, points.double().numpy())
    uv, z = project(camera, K)
    dist3 = sum((lifted[:, None, c] - camera[None, :, c]) ** 2 for c in range(3))  # (G, N)
    dist2 = sum((grid_uv[:, None, c] - uv[None, :, c]) ** 2 for c in range(2))
    corr = (d[:, None] > 0) & (z[None, :] > 0) & (dist3 < r3**2) & (dist2 < r2**2)  # (G, N)
    num_points = len(points)
    member = np.zeros((num_points, len(patches.node_masks)), dtype=bool)  # (N, M)
    for node, (idx, mask) in enumerate(
        zip(patches.knn_indices.numpy(), patches.knn_masks.numpy(), strict=True)
    ):
        if patches.node_masks[node]:
            member[idx[mask], node] = True
    in_token = np.zeros((layout.num_tokens, len(grid_uv)), dtype=bool)  # (T, G)
    for scale in range(layout.num_scales):
        in_token[layout.pixel_to_token(grid_uv, scale), np.arange(len(grid_uv))] = True
    f32 = np.float32  # boolean products as float matmuls (exact for these counts)
    pixel_hits = in_token.astype(f32) @ ((corr.astype(f32) @ member.astype(f32)) > 0)  # (T, M)
    point_hits = ((in_token.astype(f32) @ corr.astype(f32)) > 0).astype(f32) @ member.astype(f32)
    valid = in_token.astype(f32) @ (d > 0).astype(f32)
    return pixel_hits / np.maximum(valid, 1)[:, None], point_hits / np.maximum(member.sum(0), 1)[None, :]


@pytest.mark.parametrize("stride", [1, 2])
def test_matches_brute_force_on_a_cluttered_scene(stride):
    rng = np.random.default_rng(3)
    uv = pixel_grid(HEIGHT, WIDTH)
    depth = (1.5 + 0.4 * uv[:, 0] / WIDTH + 0.05 * np.sin(uv[:, 1] / 7)).reshape(HEIGHT, WIDTH)
    depth[30:45, 100:130] = 0.0  # a depth hole
    depth[5:20, 10:30] = 0.9  # a nearer box: points behind it are occluded
    # Points on the surface, off pixel centres and noisy, plus some outside the view and behind the camera.
    pick = rng.choice(len(uv), 900, replace=False)
    jitter = uv[pick] + rng.uniform(-0.5, 0.5, (900, 2))
    z = depth.ravel()[pick] + rng.normal(0, 0.01, 900)
    z[depth.ravel()[pick] == 0] = 1.7
    camera = backproject(jitter, z, K)
    camera = np.concatenate(
        [camera, backproject(rng.uniform(-40, 200, (100, 2)), rng.uniform(-1, 3, 100), K)]
    )
    sample = make_sample(depth, camera)
    nodes = sample.points[rng.choice(len(camera), 25, replace=False)]
    patches = point_to_node_partition(sample.points, nodes, max_points=48, min_points=5)
    assert (~patches.node_masks).any() or (patches.node_sizes > 48).any()  # truncation / invalid nodes happen

    targets = build_patch_targets(sample, sample.points, patches, LAYOUT, pixel_stride=stride)
    image_ratio, point_ratio = brute_force(sample, sample.points, patches, LAYOUT, stride=stride)
    expected = (image_ratio > 0) & (point_ratio > 0)
    got = np.zeros_like(expected)
    got[targets.image_indices.numpy(), targets.node_indices.numpy()] = True
    assert expected.sum() > 50
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_allclose(targets.dense(targets.image_ratios).numpy(), image_ratio * expected, atol=1e-6)
    np.testing.assert_allclose(targets.dense(targets.point_ratios).numpy(), point_ratio * expected, atol=1e-6)


def test_patch_candidates_are_the_members_of_each_points_patch():
    rng = np.random.default_rng(5)
    uv = pixel_grid(HEIGHT, WIDTH)
    depth = (1.5 + 0.4 * uv[:, 0] / WIDTH).reshape(HEIGHT, WIDTH)
    depth[5:20, 10:30] = 0.9
    pick = rng.choice(len(uv), 700, replace=False)
    camera = backproject(uv[pick] + rng.uniform(-0.5, 0.5, (700, 2)), depth.ravel()[pick], K)
    sample = make_sample(depth, camera)
    nodes = sample.points[rng.choice(len(camera), 20, replace=False)]
    patches = point_to_node_partition(sample.points, nodes, max_points=32, min_points=5)
    fine = build_fine_targets(sample, sample.points)
    candidates = build_patch_candidates(sample, sample.points, patches, fine)
    assert len(candidates) == len(fine) > 300

    camera_f = apply_transform(CLOUD_TO_IMAGE, sample.points.double().numpy())
    projected, _ = project(camera_f, K)
    node_of = patches.point_to_node.numpy()
    members = {
        m: set(patches.knn_indices[m][patches.knn_masks[m]].tolist())
        for m in range(len(nodes))
        if patches.node_masks[m]
    }
    checked = 0
    for c in range(len(fine)):
        point = int(fine.point_indices[c])
        got = set(candidates.point_indices[c][candidates.masks[c]].tolist())
        expected = members.get(int(node_of[point]), set())
        expected = expected if point in expected else set()  # a point cut from its patch has none
        assert got == expected
        if not got:
            continue
        checked += 1
        index = candidates.point_indices[c][candidates.masks[c]].numpy()
        d3 = np.linalg.norm(camera_f[index] - fine.pixel_points[c].double().numpy(), axis=1)
        d2 = np.linalg.norm(projected[index] - fine.pixels[c].double().numpy(), axis=1)
        np.testing.assert_allclose(candidates.dist_3d[c][candidates.masks[c]].numpy(), d3, atol=1e-5)
        np.testing.assert_allclose(candidates.dist_2d[c][candidates.masks[c]].numpy(), d2, atol=1e-3)
    assert checked > 200  # most correspondences have a patch, their own point among the candidates


def test_fine_targets_on_plane(plane_block):
    sample, _ = plane_block
    fine = build_fine_targets(sample, sample.points)
    assert isinstance(fine, FineTargets)
    assert len(fine) == 400  # every point sits on its own pixel centre
    v, u = np.mgrid[20:40, 40:60]
    np.testing.assert_array_equal(fine.pixels.numpy(), np.stack([u.ravel(), v.ravel()], -1))
    np.testing.assert_array_equal(fine.flat_pixels.numpy(), v.ravel() * WIDTH + u.ravel())
    torch.testing.assert_close(fine.pixel_points, fine.point_points, atol=1e-5, rtol=0)
    torch.testing.assert_close(fine.point_pixels, fine.pixels.float(), atol=1e-3, rtol=0)


def test_fine_targets_skip_occluded_missing_depth_and_outside():
    depth = np.full((HEIGHT, WIDTH), 2.0)
    depth[0:10, 0:10] = 0.0
    uv = np.array([[5.0, 5.0], [50.0, 30.0], [70.2, 30.4], [-3.0, 20.0], [100.0, 60.0]])
    z = np.array([2.0, 2.0, 2.01, 2.0, 3.0])  # no depth / ok / ok (0.4 px off) / outside / behind the wall
    sample = make_sample(depth, backproject(uv, z, K))
    fine = build_fine_targets(sample, sample.points)
    assert fine.point_indices.tolist() == [1, 2]
    assert fine.pixels.tolist() == [[50, 30], [70, 30]]


# ----------------------------------------------------------------------------- shapes, devices, edge cases


def test_dense_and_max_overlaps_shapes(plane_block):
    _, targets = plane_block
    assert targets.dense().shape == (LAYOUT.num_tokens, 1)
    assert targets.image_indices.dtype == torch.long and targets.overlaps.dtype == torch.float32
    assert torch.all(targets.max_overlaps >= targets.overlaps)
    moved = targets.to("cpu")
    assert isinstance(moved, PatchTargets) and moved.num_tokens == LAYOUT.num_tokens


def test_no_visible_points_gives_empty_targets():
    depth = np.full((HEIGHT, WIDTH), 2.0)
    camera = backproject(np.array([[10.0, 10.0], [20.0, 20.0]]), np.array([-1.0, -2.0]), K)  # behind
    sample = make_sample(depth, camera)
    targets = build_patch_targets(sample, sample.points, single_patch(2), LAYOUT)
    assert len(targets) == 0 and targets.dense().abs().sum() == 0
    assert len(build_fine_targets(sample, sample.points)) == 0


def test_no_depth_gives_empty_targets(plane_block):
    sample, _ = plane_block
    blind = PairSample(**{**sample.__dict__, "depth": torch.zeros(HEIGHT, WIDTH)})
    assert len(build_patch_targets(blind, blind.points, single_patch(400), LAYOUT)) == 0
    assert len(build_fine_targets(blind, blind.points)) == 0


def test_masked_node_has_no_pairs(plane_block):
    sample, _ = plane_block
    patches = single_patch(400)
    patches.node_masks = torch.tensor([False])
    assert len(build_patch_targets(sample, sample.points, patches, LAYOUT)) == 0


# ----------------------------------------------------------------------------- exceptions


def test_layout_size_mismatch_raises(plane_block):
    sample, _ = plane_block
    with pytest.raises(ValueError, match="layout"):
        build_patch_targets(sample, sample.points, single_patch(400), ImagePatchLayout(160, 160))


def test_bad_stride_and_radius_raise(plane_block):
    sample, _ = plane_block
    with pytest.raises(ValueError, match="pixel_stride"):
        build_patch_targets(sample, sample.points, single_patch(400), LAYOUT, pixel_stride=3)
    with pytest.raises(ValueError, match="radius_2d"):
        build_patch_targets(sample, sample.points, single_patch(400), LAYOUT, radius_2d=12.0)


def test_point_in_two_patches_raises(plane_block):
    sample, _ = plane_block
    indices = torch.tensor([[0, 1], [1, 2]])
    patches = PointPatches(
        point_to_node=torch.zeros(400, dtype=torch.long),
        node_sizes=torch.tensor([2, 2]),
        node_masks=torch.tensor([True, True]),
        knn_indices=indices,
        knn_masks=torch.ones_like(indices, dtype=torch.bool),
    )
    with pytest.raises(ValueError, match="several patches"):
        build_patch_targets(sample, sample.points, patches, LAYOUT)


def test_empty_cloud_and_no_nodes():
    sample = make_sample(np.full((HEIGHT, WIDTH), 2.0), np.zeros((0, 3)))
    none = torch.zeros(0, dtype=torch.long)
    patches = PointPatches(
        none, none, none.bool(), torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 4).bool()
    )
    targets = build_patch_targets(sample, sample.points, patches, LAYOUT)
    assert len(targets) == 0 and targets.dense().shape == (LAYOUT.num_tokens, 0)
    assert len(build_fine_targets(sample, sample.points)) == 0
