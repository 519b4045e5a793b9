"""Rigid KPConv, its blocks and the KPConv-FPN backbone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn
from torch.func import functional_call

from b23d.model.kpconv import (
    KERNEL_RATIO,
    ConvBlock,
    KPConv,
    PointGroupNorm,
    ResidualBlock,
    kernel_points,
    maxpool,
    nearest_upsample,
)
from b23d.model.point_backbone import KPConvFPN, PointFeatures
from b23d.model.point_pyramid import build_point_pyramid, radius_neighbors


def _cloud(n: int, seed: int = 0, extent: float = 0.3, dtype=torch.float32) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(0.0, extent, (n, 3))).to(dtype)


def _plane(n: int, seed: int = 0, size: float = 1.0) -> torch.Tensor:
    """Points on a gently curved 1 x 1 m surface, like a depth fragment."""
    xy = np.random.default_rng(seed).uniform(0.0, size, (n, 2))
    z = 0.1 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1])
    return torch.from_numpy(np.c_[xy, z]).float()


def _reference_kpconv(conv: KPConv, feats, q_points, s_points, neighbors) -> torch.Tensor:
    """KPConv written out point by point, for comparison."""
    kernel = conv.kernel_points.double()
    weights = conv.weights.detach().double()
    out = torch.zeros(len(q_points), conv.out_channels, dtype=torch.float64)
    for m, row in enumerate(neighbors.tolist()):
        valid = [j for j in row if j < len(s_points)]
        for j in valid:
            offset = s_points[j].double() - q_points[m].double()
            for k in range(conv.kernel_size):
                influence = max(0.0, 1.0 - float(torch.linalg.norm(offset - kernel[k])) / conv.sigma)
                out[m] += influence * feats[j].double() @ weights[k]
        out[m] /= max(len(valid), 1)
    return out


# --- kernel points ----------------------------------------------------------------------------------------


def test_kernel_points_are_deterministic_centred_and_well_spread():
    radius = 0.0625
    points = kernel_points(radius)
    assert points.shape == (15, 3) and points.dtype == torch.float32
    torch.testing.assert_close(points, kernel_points(radius))
    assert float(points[0].abs().max()) == 0.0  # fixed centre point
    norms = points[1:].norm(dim=1)
    assert float(norms.mean()) == pytest.approx(KERNEL_RATIO * radius, rel=1e-5)
    assert float(norms.min()) > 0.9 * KERNEL_RATIO * radius  # one shell, nothing collapsed to the centre
    distances = torch.cdist(points, points) + torch.eye(15)
    assert float(distances.min()) > 0.5 * radius  # well spread: nearest pair about one shell radius apart
    assert float(points[1:].mean(dim=0).norm()) < 0.1 * radius  # balanced around the centre
    torch.testing.assert_close(kernel_points(2.0) / 2.0, points / radius)


def test_kernel_points_reject_a_single_point():
    with pytest.raises(ValueError, match="kernel_size"):
        kernel_points(1.0, 1)


# --- KPConv -----------------------------------------------------------------------------------------------


def _tiny_problem(seed: int = 0, dtype=torch.float64, num_support: int = 60, num_queries: int = 25):
    support = _cloud(num_support, seed=seed, dtype=dtype)
    queries = _cloud(num_queries, seed=seed + 1, dtype=dtype)
    neighbors = radius_neighbors(queries, support, 0.1, 12)
    feats = torch.randn(num_support, 4, generator=torch.Generator().manual_seed(seed), dtype=dtype)
    return feats, queries, support, neighbors


def test_kpconv_matches_a_loop_reference():
    torch.manual_seed(0)
    conv = KPConv(4, 6, kernel_size=15, radius=0.1, sigma=0.08).double()
    feats, queries, support, neighbors = _tiny_problem()
    assert (neighbors == len(support)).any() and (neighbors < len(support)).sum(1).min() > 0
    out = conv(feats, queries, support, neighbors)
    assert out.shape == (25, 6)
    torch.testing.assert_close(out, _reference_kpconv(conv, feats, queries, support, neighbors))


def test_kernel_weights_float32_match_the_direct_formula():
    conv = KPConv(1, 1, kernel_size=15, radius=0.0625, sigma=0.05)
    support = _cloud(400, extent=0.4) + torch.tensor([3.0, -2.0, 5.0])  # far from the origin
    neighbors = radius_neighbors(support, support, 0.0625, 40)
    weights = conv.kernel_weights(support, support, neighbors)  # (M, K, H)
    padded = torch.cat([support, torch.full((1, 3), 1e6)]).double()
    offsets = padded[neighbors] - support.double().unsqueeze(1)  # (M, H, 3)
    distances = (offsets.unsqueeze(2) - conv.kernel_points.double()).norm(dim=-1)  # (M, H, K)
    expected = torch.clamp(1.0 - distances / 0.05, min=0.0).transpose(1, 2)
    assert weights.shape == expected.shape and float(expected.max()) > 0.9
    torch.testing.assert_close(weights.double(), expected, atol=1e-5, rtol=0)
    assert bool((weights[neighbors.unsqueeze(1).expand_as(weights) == len(support)] == 0).all())


def test_kpconv_bias_and_empty_neighbourhood():
    torch.manual_seed(0)
    conv = KPConv(3, 5, kernel_size=15, radius=0.1, sigma=0.08, bias=True)
    nn.init.normal_(conv.bias)
    support = _cloud(10)
    neighbors = torch.full((2, 4), 10)  # no neighbours at all: only the bias is left
    neighbors[1, 0] = 1  # itself: the centre kernel point has influence 1
    out = conv(torch.randn(10, 3), support[:2], support, neighbors)
    torch.testing.assert_close(out[0], conv.bias.detach())
    assert not torch.allclose(out[1], conv.bias.detach())


def test_kpconv_is_translation_invariant():
    torch.manual_seed(0)
    conv = KPConv(4, 6, kernel_size=15, radius=0.1, sigma=0.08)
    feats, queries, support, neighbors = _tiny_problem(dtype=torch.float32)
    shift = torch.tensor([3.0, -2.0, 1.5])
    out = conv(feats, queries, support, neighbors)
    moved = conv(feats, queries + shift, support + shift, neighbors)
    torch.testing.assert_close(moved, out, atol=1e-4, rtol=1e-4)


def test_kpconv_is_equivariant_to_reordering_the_support():
    torch.manual_seed(0)
    conv = KPConv(4, 6, kernel_size=15, radius=0.1, sigma=0.08).double()
    feats, queries, support, neighbors = _tiny_problem()
    perm = torch.randperm(len(support))
    inverse = torch.argsort(perm)
    shadow = neighbors == len(support)
    renamed = torch.where(shadow, neighbors, inverse[neighbors.clamp(max=len(support) - 1)])
    out = conv(feats[perm], queries, support[perm], renamed)
    torch.testing.assert_close(out, conv(feats, queries, support, neighbors))


def test_kpconv_gradients_match_finite_differences():
    torch.manual_seed(0)
    conv = KPConv(2, 2, kernel_size=15, radius=0.1, sigma=0.08).double()
    feats, queries, support, neighbors = _tiny_problem(num_support=20, num_queries=6)
    feats = feats[:, :2].clone().requires_grad_(True)

    def fn(f, w):
        return functional_call(conv, {"weights": w}, (f, queries, support, neighbors))

    weights = conv.weights.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (feats, weights))
    out = conv(feats, queries, support, neighbors)
    out.sum().backward()
    assert conv.weights.grad is not None and conv.weights.grad.abs().sum() > 0


# --- blocks -----------------------------------------------------------------------------------------------


def test_point_group_norm_matches_torch_group_norm():
    x = torch.randn(50, 16)
    norm = PointGroupNorm(32, 16)
    assert norm.num_groups == 16  # gcd(32, 16)
    nn.init.normal_(norm.weight)
    nn.init.normal_(norm.bias)
    reference = nn.GroupNorm(16, 16)
    reference.load_state_dict(norm.state_dict())
    torch.testing.assert_close(norm(x), reference(x.t().unsqueeze(0)).squeeze(0).t())


def test_maxpool_and_nearest_upsample_use_zero_shadow_rows():
    feats = torch.tensor([[1.0, -2.0], [-3.0, 4.0]])
    pooled = maxpool(feats, torch.tensor([[0, 1], [0, 2], [2, 2]]))
    torch.testing.assert_close(pooled, torch.tensor([[1.0, 4.0], [1.0, 0.0], [0.0, 0.0]]))
    up = nearest_upsample(feats, torch.tensor([[1], [0], [2]]))
    torch.testing.assert_close(up, torch.tensor([[-3.0, 4.0], [1.0, -2.0], [0.0, 0.0]]))


def test_maxpool_gradient_matches_autograd_of_max():
    feats = torch.randn(30, 5, dtype=torch.float64, requires_grad=True)
    indices = torch.randint(0, 31, (12, 4))
    indices[:, 0] = torch.arange(12)  # no all-shadow row
    grad = torch.randn(12, 5, dtype=torch.float64)
    maxpool(feats, indices).backward(grad)
    ours = feats.grad.clone()
    feats.grad = None
    padded = torch.cat([feats, feats.new_zeros(1, 5)])
    padded[indices].max(dim=1).values.backward(grad)
    torch.testing.assert_close(ours, feats.grad)


def test_blocks_shapes():
    pyramid = build_point_pyramid(_plane(400), 2, 0.05, 0.0625, [30, 30])
    p0, p1 = pyramid.points
    feats = torch.randn(len(p0), 8)
    conv = ConvBlock(8, 16, 15, 0.0625, 0.05, group_norm=32)
    assert conv(feats, p0, p0, pyramid.neighbors[0]).shape == (len(p0), 16)
    residual = ResidualBlock(8, 32, 15, 0.0625, 0.05, group_norm=32)
    assert residual(feats, p0, p0, pyramid.neighbors[0]).shape == (len(p0), 32)
    strided = ResidualBlock(8, 8, 15, 0.0625, 0.05, group_norm=32, strided=True)
    assert strided(feats, p1, p0, pyramid.subsampling[0]).shape == (len(p1), 8)
    with pytest.raises(ValueError, match="out_channels"):
        ResidualBlock(8, 2, 15, 0.0625, 0.05, group_norm=32)


# --- KPConv-FPN -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_pyramid():
    return build_point_pyramid(_plane(600), 4, 0.05, 0.0625, [24, 24, 24, 24])


def test_kpconv_fpn_shapes(tiny_pyramid):
    torch.manual_seed(0)
    model = KPConvFPN(input_dim=1, output_dim=24, init_dim=8, group_norm=8)
    assert model.stage_dims == (16, 32, 64, 128) and model.coarse_dim == 128
    n0, n3 = tiny_pyramid.lengths[0], tiny_pyramid.lengths[3]
    out = model(torch.ones(n0, 1), tiny_pyramid)
    assert isinstance(out, PointFeatures)
    coarse, fine = out
    assert coarse.shape == (n3, 128) and fine.shape == (n0, 24)
    assert torch.isfinite(coarse).all() and torch.isfinite(fine).all()
    assert fine.std(dim=0).mean() > 0  # geometry alone makes the points differ


def test_kpconv_fpn_default_widths_and_custom_stages(tiny_pyramid):
    assert KPConvFPN().stage_dims == (128, 256, 512, 1024)
    model = KPConvFPN(output_dim=16, init_dim=8, num_stages=3, stage_dims=(16, 24, 40), group_norm=8)
    pyramid = build_point_pyramid(tiny_pyramid.points[0], 3, 0.05, 0.0625, [24, 24, 24])
    coarse, fine = model(torch.ones(pyramid.lengths[0], 1), pyramid)
    assert coarse.shape == (pyramid.lengths[2], 40) and fine.shape == (pyramid.lengths[0], 16)


def test_kpconv_fpn_gradients_reach_the_first_layer(tiny_pyramid):
    torch.manual_seed(0)
    model = KPConvFPN(output_dim=16, init_dim=8, group_norm=8)
    features = torch.ones(tiny_pyramid.lengths[0], 1, requires_grad=True)
    coarse, fine = model(features, tiny_pyramid)
    (coarse.square().mean() + fine.square().mean()).backward()
    assert model.stem.kpconv.weights.grad.abs().sum() > 0
    assert features.grad is not None and features.grad.abs().sum() > 0
    assert all(p.grad is not None for p in model.parameters())


def test_kpconv_fpn_is_translation_invariant(tiny_pyramid):
    torch.manual_seed(0)
    model = KPConvFPN(output_dim=16, init_dim=8, group_norm=8)
    shift = torch.tensor([2.0, -1.0, 0.5])
    moved = replace(tiny_pyramid, points=[p + shift for p in tiny_pyramid.points])
    features = torch.ones(tiny_pyramid.lengths[0], 1)
    for a, b in zip(model(features, moved), model(features, tiny_pyramid), strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_kpconv_fpn_rejects_mismatched_inputs(tiny_pyramid):
    model = KPConvFPN(output_dim=16, init_dim=8, group_norm=8)
    with pytest.raises(ValueError, match="features"):
        model(torch.ones(tiny_pyramid.lengths[0] + 1, 1), tiny_pyramid)
    three_levels = build_point_pyramid(tiny_pyramid.points[0], 3, 0.05, 0.0625, [24, 24, 24])
    with pytest.raises(ValueError, match="4-level"):
        model(torch.ones(three_levels.lengths[0], 1), three_levels)
    other_radius = build_point_pyramid(tiny_pyramid.points[0], 4, 0.05, 0.1, [24, 24, 24, 24])
    with pytest.raises(ValueError, match="search_radius"):
        model(torch.ones(other_radius.lengths[0], 1), other_radius)
    with pytest.raises(ValueError, match="num_stages"):
        KPConvFPN(num_stages=1)
    with pytest.raises(ValueError, match="stage_dims"):
        KPConvFPN(num_stages=4, stage_dims=(8, 16))
