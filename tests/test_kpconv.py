"""KPConv, its blocks and the KPConv-FPN backbone, with the reference's semantics (b23d.model.kpconv)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn
from torch.func import functional_call

from b23d.model.kpconv import (
    KERNEL_RATIO,
    KPConv,
    KPConvBlock,
    KPResidualBlock,
    PointGroupNorm,
    UnaryBlock,
    kernel_points,
    knn_interpolate,
    maxpool,
)
from b23d.model.point_backbone import KPConvFPN, PointFeatures
from b23d.model.point_pyramid import build_point_pyramid, radius_neighbors
from tests.support.reference_fixture import ROOT


def _cloud(n: int, seed: int = 0, extent: float = 0.3, dtype=torch.float32) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(0.0, extent, (n, 3))).to(dtype)


def _plane(n: int, seed: int = 0, size: float = 1.0) -> torch.Tensor:
    """Points on a gently curved 1 x 1 m surface, like a depth fragment."""
    xy = np.random.default_rng(seed).uniform(0.0, size, (n, 2))
    z = 0.1 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1])
    return torch.from_numpy(np.c_[xy, z]).float()


def _loop_kpconv(conv: KPConv, feats, q_points, s_points, neighbors) -> torch.Tensor:
    """KPConv written out point by point: the reference's normalisation counts the neighbours whose
    feature row sums to more than zero, and the bias comes after it."""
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
        active = sum(1 for j in valid if float(feats[j].sum()) > 0)
        out[m] = out[m] / max(active, 1) + conv.bias.detach().double()
    return out


# --- kernel points ----------------------------------------------------------------------------------------


def test_kernel_points_follow_torch_seed_not_numpy():
    radius = 0.0625
    numpy_state = np.random.get_state()[1].copy()  # noqa: NPY002 - checking the legacy global RNG
    torch.manual_seed(3)
    first = kernel_points(radius)
    torch.manual_seed(3)
    torch.testing.assert_close(kernel_points(radius), first)  # reproducible under torch's seed
    assert not torch.equal(kernel_points(radius), first)  # every call (every layer) draws its own
    assert np.array_equal(np.random.get_state()[1], numpy_state)  # noqa: NPY002 - global RNG untouched
    assert first.shape == (15, 3) and first.dtype == torch.float32


def test_kernel_points_are_a_jittered_rotation_of_one_disposition():
    radius = 2.0
    torch.manual_seed(0)
    points = kernel_points(radius)
    assert float(points[0].norm()) < 5 * 0.01 * radius  # the centre, up to the 0.01 r jitter
    norms = points[1:].norm(dim=1)
    assert float(norms.mean()) == pytest.approx(KERNEL_RATIO * radius, rel=0.05)
    assert float(norms.min()) > 0.8 * KERNEL_RATIO * radius  # one shell, nothing collapsed to the centre
    distances = torch.cdist(points, points) + torch.eye(15)
    assert float(distances.min()) > 0.4 * radius  # well spread
    # Rotations about z keep every point's z and its distance from the z axis (up to the jitter).
    torch.manual_seed(1)
    other = kernel_points(radius)
    torch.testing.assert_close(other[:, 2], points[:, 2], atol=0.1 * radius, rtol=0)
    torch.testing.assert_close(other[:, :2].norm(dim=1), points[:, :2].norm(dim=1), atol=0.1 * radius, rtol=0)
    assert float((other[:, :2] - points[:, :2]).abs().max()) > 0.1 * radius  # but the angle differs


def test_kernel_points_reject_a_single_point():
    with pytest.raises(ValueError, match="kernel_size"):
        kernel_points(1.0, 1)


def test_model_kernel_points_are_state_and_load_back():
    torch.manual_seed(0)
    model = KPConvFPN(output_dim=16, init_dim=32)
    state = model.state_dict()
    kernels = [k for k in state if k.endswith("kernel_points")]
    assert len(kernels) == 11  # one per KPConv layer
    assert not torch.equal(state[kernels[0]] / 0.0625, state[kernels[1]] / 0.0625)  # own rotation each
    torch.manual_seed(1)
    other = KPConvFPN(output_dim=16, init_dim=32)
    other.load_state_dict(state)
    for name in kernels:
        torch.testing.assert_close(other.state_dict()[name], state[name], rtol=0, atol=0)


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
    nn.init.normal_(conv.bias)
    feats, queries, support, neighbors = _tiny_problem()
    assert (neighbors == len(support)).any() and (neighbors < len(support)).sum(1).min() > 0
    assert (feats.sum(1) <= 0).any() and (feats.sum(1) > 0).any()  # both kinds of rows: the count matters
    out = conv(feats, queries, support, neighbors)
    assert out.shape == (25, 6)
    torch.testing.assert_close(out, _loop_kpconv(conv, feats, queries, support, neighbors))


def test_kpconv_normalises_by_neighbours_with_positive_feature_sums():
    torch.manual_seed(0)
    conv = KPConv(2, 3, kernel_size=15, radius=0.1, sigma=0.08).double()
    support = torch.zeros(3, 3, dtype=torch.float64)  # all at the query: every neighbour weighs the same

    def unnormalised(feats: torch.Tensor) -> torch.Tensor:
        """The same conv on one neighbour carrying the summed features (a count of max(., 1) = 1)."""
        one = feats.sum(0, keepdim=True).abs()  # positive row: counted, so divided by 1
        return (conv(one, support[:1], support[:1], torch.tensor([[0]])) - conv.bias) * torch.sign(
            feats.sum(0)[0]
        )

    positive = torch.tensor([[1.0, 1.0], [2.0, 1.0], [1.0, 3.0]], dtype=torch.float64)
    mixed = torch.tensor([[3.0, 1.0], [1.0, -1.0], [-2.0, 1.5]], dtype=torch.float64)  # sums 4, 0, -0.5
    neighbors = torch.tensor([[0, 1, 2]])
    out_positive = conv(positive, support[:1], support, neighbors) - conv.bias
    out_mixed = conv(mixed, support[:1], support, neighbors) - conv.bias
    torch.testing.assert_close(out_positive, unnormalised(positive) / 3)  # three rows count
    torch.testing.assert_close(out_mixed, unnormalised(mixed) / 1)  # only row 0 sums to > 0


def test_kernel_weights_match_the_direct_formula():
    torch.manual_seed(0)
    conv = KPConv(1, 1, kernel_size=15, radius=0.0625, sigma=0.05)
    support = _cloud(400, extent=0.4) + torch.tensor([3.0, -2.0, 5.0])  # far from the origin
    neighbors = radius_neighbors(support, support, 0.0625, 40)
    weights = conv.kernel_weights(support, support, neighbors)  # (M, K, H)
    padded = torch.cat([support, torch.full((1, 3), 1e6)]).double()
    offsets = padded[neighbors] - support.double().unsqueeze(1)  # (M, H, 3)
    distances = (offsets.unsqueeze(2) - conv.kernel_points.double()).norm(dim=-1)  # (M, H, K)
    expected = torch.clamp(1.0 - distances / 0.05, min=0.0).transpose(1, 2)
    assert weights.shape == expected.shape and float(expected.max()) > 0.9
    torch.testing.assert_close(weights.double(), expected, atol=2e-6, rtol=0)
    assert bool((weights[neighbors.unsqueeze(1).expand_as(weights) == len(support)] == 0).all())


def test_kpconv_empty_neighbourhood_gives_the_bias():
    torch.manual_seed(0)
    conv = KPConv(3, 5, kernel_size=15, radius=0.1, sigma=0.08)
    nn.init.normal_(conv.bias)
    support = _cloud(10)
    neighbors = torch.full((2, 4), 10)  # no neighbours at all: only the bias is left
    neighbors[1, 0] = 1  # itself: the centre kernel point has influence ~1
    out = conv(torch.rand(10, 3), support[:2], support, neighbors)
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
    padding = neighbors == len(support)
    renamed = torch.where(padding, neighbors, inverse[neighbors.clamp(max=len(support) - 1)])
    out = conv(feats[perm], queries, support[perm], renamed)
    torch.testing.assert_close(out, conv(feats, queries, support, neighbors))


def test_kpconv_gradients_match_finite_differences():
    torch.manual_seed(0)
    conv = KPConv(2, 2, kernel_size=15, radius=0.1, sigma=0.08).double()
    feats, queries, support, neighbors = _tiny_problem(num_support=20, num_queries=6)
    feats = feats[:, :2].clone().requires_grad_(True)

    def fn(f, w, b):
        return functional_call(conv, {"weights": w, "bias": b}, (f, queries, support, neighbors))

    weights = conv.weights.detach().clone().requires_grad_(True)
    bias = conv.bias.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (feats, weights, bias))


# --- blocks -----------------------------------------------------------------------------------------------


def test_point_group_norm_uses_the_reference_groups_over_the_whole_cloud():
    x = torch.randn(50, 64) * torch.linspace(0.5, 3.0, 64) + torch.linspace(-2.0, 2.0, 64)
    norm = PointGroupNorm(64)
    assert norm.norm.num_groups == 8  # min(32, 64 // 8)
    nn.init.normal_(norm.norm.weight)
    nn.init.normal_(norm.norm.bias)
    groups = x.view(50, 8, 8)  # (N, G, C / G): statistics over all points and the group's channels
    mean = groups.mean(dim=(0, 2), keepdim=True)
    var = groups.var(dim=(0, 2), unbiased=False, keepdim=True)
    expected = ((groups - mean) / torch.sqrt(var + 1e-5)).view(50, 64) * norm.norm.weight + norm.norm.bias
    torch.testing.assert_close(norm(x), expected, atol=1e-5, rtol=1e-5)
    assert set(norm.state_dict()) == {"norm.weight", "norm.bias"}


def test_maxpool_counts_padding_as_zero_rows():
    feats = torch.tensor([[1.0, -2.0], [-3.0, 4.0]])
    pooled = maxpool(feats, torch.tensor([[0, 1], [0, 2], [2, 2]]))
    torch.testing.assert_close(pooled, torch.tensor([[1.0, 4.0], [1.0, 0.0], [0.0, 0.0]]))


def test_maxpool_gradient_matches_autograd_of_max():
    feats = torch.randn(30, 5, dtype=torch.float64, requires_grad=True)
    indices = torch.randint(0, 31, (12, 4))
    indices[:, 0] = torch.arange(12)  # no all-padding row
    grad = torch.randn(12, 5, dtype=torch.float64)
    maxpool(feats, indices).backward(grad)
    ours = feats.grad.clone()
    feats.grad = None
    padded = torch.cat([feats, feats.new_zeros(1, 5)])
    padded[indices].max(dim=1).values.backward(grad)
    torch.testing.assert_close(ours, feats.grad)


def test_knn_interpolate_weights_inverse_squared_distances():
    s_points = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    s_feats = torch.tensor([[1.0, 0.0], [0.0, 1.0], [5.0, 5.0]], dtype=torch.float64, requires_grad=True)
    q_points = torch.tensor([[0.25, 0.0, 0.0], [0.0, 0.0, 0.0], [9.0, 9.0, 9.0]], dtype=torch.float64)
    neighbors = torch.tensor([[0, 1, 3], [0, 3, 3], [3, 3, 3]])  # 3 = padding
    out = knn_interpolate(q_points, s_points, s_feats, neighbors)
    w0, w1 = 1 / (0.0625 + 1e-8), 1 / (0.5625 + 1e-8)
    total = w0 + w1 + 1e-8
    expected = torch.tensor(
        [[w0 / total, w1 / total], [1e8 / (1e8 + 1e-8), 0.0], [0.0, 0.0]], dtype=torch.float64
    )
    torch.testing.assert_close(out, expected)
    # The sparse backward equals autograd through the dense gather.
    grad = torch.randn(3, 2, dtype=torch.float64)
    out.backward(grad)
    ours = s_feats.grad.clone()
    s_feats.grad = None
    padded = torch.cat([s_feats, s_feats.new_zeros(1, 2)])
    weights = expected[:, :1].new_tensor(
        [[w0 / total, w1 / total, 0.0], [1e8 / (1e8 + 1e-8), 0.0, 0.0], [0.0, 0.0, 0.0]]
    )
    (weights.unsqueeze(1) @ padded[neighbors]).squeeze(1).backward(grad)
    torch.testing.assert_close(ours, s_feats.grad)


def test_blocks_shapes_and_reference_names():
    pyramid = build_point_pyramid(_plane(400), 2, 0.05, 0.0625, [30, 30])
    p0, p1 = pyramid.points
    feats = torch.randn(len(p0), 32)
    conv = KPConvBlock(32, 16, 15, 0.0625, 0.05)
    assert conv(feats, p0, p0, pyramid.neighbors[0]).shape == (len(p0), 16)
    assert set(conv.state_dict()) == {
        "conv.weights",
        "conv.bias",
        "conv.kernel_points",
        "norm.norm.weight",
        "norm.norm.bias",
    }
    residual = KPResidualBlock(32, 64, 15, 0.0625, 0.05)
    assert residual(feats, p0, p0, pyramid.neighbors[0]).shape == (len(p0), 64)
    assert {k.split(".")[0] for k in residual.state_dict()} == {"unary1", "conv", "unary2", "unary_shortcut"}
    strided = KPResidualBlock(64, 64, 15, 0.0625, 0.05, strided=True)
    assert strided(torch.randn(len(p0), 64), p1, p0, pyramid.subsampling[0]).shape == (len(p1), 64)
    assert isinstance(strided.unary_shortcut, nn.Identity)
    assert UnaryBlock(16, 32)(torch.randn(7, 16)).shape == (7, 32)
    with pytest.raises(ValueError, match="out_channels"):
        KPResidualBlock(8, 2, 15, 0.0625, 0.05)
    with pytest.raises(ValueError, match="GroupNorm"):
        KPResidualBlock(32, 32, 15, 0.0625, 0.05)  # middle width 8: no valid group count


# --- KPConv-FPN -------------------------------------------------------------------------------------------


def test_kpconv_fpn_state_dict_is_the_references_at_full_width():
    entries = json.loads((ROOT / "2d3dmatr-state-dict.json").read_text())["tensors"]
    prefix = "pcd_backbone."
    reference = [
        (e["name"][len(prefix) :], tuple(e["shape"])) for e in entries if e["name"].startswith(prefix)
    ]
    with torch.device("meta"):
        model = KPConvFPN(input_dim=1, output_dim=128, init_dim=64)
    ours = [(name, tuple(t.shape)) for name, t in model.state_dict().items()]
    assert ours == reference  # names, order and shapes


@pytest.fixture(scope="module")
def tiny_pyramid():
    return build_point_pyramid(_plane(600), 4, 0.05, 0.0625, [24, 24, 24, 24])


def _tiny_model(**kwargs) -> KPConvFPN:
    return KPConvFPN(**{"output_dim": 16, "init_dim": 16, "stage_dims": (64, 64, 64, 64), **kwargs})


def test_kpconv_fpn_shapes_and_levels(tiny_pyramid):
    torch.manual_seed(0)
    model = KPConvFPN(input_dim=1, output_dim=24, init_dim=32)
    assert model.stage_dims == (64, 128, 256, 512) and model.coarse_dim == 512
    lengths = tiny_pyramid.lengths
    out = model(torch.ones(lengths[0], 1), tiny_pyramid)
    assert isinstance(out, PointFeatures)
    assert out.coarse.shape == (lengths[3], 512) and out.fine.shape == (lengths[0], 24)
    assert [tuple(t.shape) for t in out.levels] == [
        (lengths[0], 24),
        (lengths[1], 128),
        (lengths[2], 256),
        (lengths[3], 512),
    ]
    assert out.levels[0] is out.fine and out.levels[-1] is out.coarse
    assert torch.isfinite(out.coarse).all() and torch.isfinite(out.fine).all()
    assert out.fine.std(dim=0).mean() > 0  # geometry alone makes the points differ


def test_kpconv_fpn_default_widths_and_custom_stages(tiny_pyramid):
    with torch.device("meta"):
        assert KPConvFPN().stage_dims == (128, 256, 512, 1024)
    model = _tiny_model(num_stages=3, stage_dims=(64, 96, 128))
    pyramid = build_point_pyramid(tiny_pyramid.points[0], 3, 0.05, 0.0625, [24, 24, 24])
    out = model(torch.ones(pyramid.lengths[0], 1), pyramid)
    assert out.coarse.shape == (pyramid.lengths[2], 128) and out.fine.shape == (pyramid.lengths[0], 16)
    assert hasattr(model, "decoder2") and not hasattr(model, "decoder3")


def test_kpconv_fpn_gradients_reach_every_parameter(tiny_pyramid):
    torch.manual_seed(0)
    model = _tiny_model()
    out = model(torch.ones(tiny_pyramid.lengths[0], 1), tiny_pyramid)
    (out.coarse.square().mean() + out.fine.square().mean()).backward()
    assert model.encoder1_1.conv.weights.grad.abs().sum() > 0
    assert all(p.grad is not None for p in model.parameters())
    assert all(b.grad is None and not b.requires_grad for b in model.buffers())  # kernel points stay fixed


def test_kpconv_fpn_is_translation_invariant(tiny_pyramid):
    torch.manual_seed(0)
    model = _tiny_model()
    shift = torch.tensor([2.0, -1.0, 0.5])
    moved = replace(tiny_pyramid, points=[p + shift for p in tiny_pyramid.points])
    features = torch.ones(tiny_pyramid.lengths[0], 1)
    for a, b in zip(model(features, moved).levels, model(features, tiny_pyramid).levels, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_kpconv_fpn_rejects_mismatched_inputs(tiny_pyramid):
    model = _tiny_model()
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
        KPConvFPN(num_stages=4, stage_dims=(64, 128))
