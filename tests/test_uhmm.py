"""UHMM: patch pyramid, uncertainty estimation, entropy loss, interaction stage, score maps, the module."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.distributions import Independent, Normal

from b23d.model.image_patches import ImagePatchLayout
from b23d.model.image_pyramid import ImagePatchPyramid
from b23d.model.interaction import InteractionStage
from b23d.model.score_maps import ScoreMaps
from b23d.model.uhmm import UHMM, UHMMOutput
from b23d.model.uncertainty import (
    ZERO_ENTROPY_VARIANCE,
    UncertaintyEstimation,
    gaussian_entropy,
    hinge_variance,
    layer_entropy,
    total_entropy,
    uncertainty_loss,
)

D = 32
LAYOUT = ImagePatchLayout(80, 160, patch_size=20)  # grids 4x8, 2x4, 1x2: 42 tokens
GRID = LAYOUT.grid_shapes[0]
M = 13


def _tokens(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(GRID[0] * GRID[1], D, generator=g), torch.randn(M, D, generator=g)


def _uhmm(**kwargs) -> UHMM:
    torch.manual_seed(0)
    return UHMM(D, num_heads=4, norm_groups=8, **kwargs)


# ----------------------------------------------------------------------------- image patch pyramid


def test_pyramid_shapes_follow_the_layout() -> None:
    maps = ImagePatchPyramid(D)(torch.randn(1, D, *GRID))
    assert [tuple(m.shape[-2:]) for m in maps] == list(LAYOUT.grid_shapes)
    assert all(m.shape[:2] == (1, D) for m in maps)


def test_pyramid_rejects_grid_not_divisible_by_four() -> None:
    with pytest.raises(ValueError, match="multiples of 4"):
        ImagePatchPyramid(D)(torch.randn(1, D, 6, 8))


# ----------------------------------------------------------------------------- entropy and L_sig


def test_entropy_equals_torch_distributions() -> None:
    variance = torch.rand(1, D, 3, 5, dtype=torch.float64) * 2 + 0.01
    ours = gaussian_entropy(variance)  # (1, 3, 5)
    scale = variance.sqrt().permute(0, 2, 3, 1)  # (1, 3, 5, D)
    reference = Independent(Normal(torch.zeros_like(scale), scale), 1).entropy()
    assert ours.shape == (1, 3, 5)
    torch.testing.assert_close(ours, reference)
    torch.testing.assert_close(layer_entropy(variance), reference.mean())


def test_entropy_without_e_is_half_a_nat_per_channel_lower() -> None:
    variance = torch.rand(4, D, dtype=torch.float64) + 0.1
    difference = gaussian_entropy(variance, dim=-1) - gaussian_entropy(variance, dim=-1, with_e=False)
    torch.testing.assert_close(difference, torch.full((4,), 0.5 * D, dtype=torch.float64))


def test_zero_entropy_variance() -> None:
    variance = torch.full((1, D, 2, 2), ZERO_ENTROPY_VARIANCE, dtype=torch.float64)
    torch.testing.assert_close(layer_entropy(variance), torch.tensor(0.0, dtype=torch.float64))


def test_layer_entropy_is_a_mean_over_patches() -> None:
    small = torch.full((1, D, 2, 2), 0.5)
    tiled = small.repeat(1, 1, 8, 8)  # same patches, 64x more of them
    torch.testing.assert_close(layer_entropy(small), layer_entropy(tiled))
    torch.testing.assert_close(total_entropy([small, tiled]), 2 * layer_entropy(small))


def test_uncertainty_loss_is_a_hinge_on_the_total() -> None:
    entropies = torch.tensor([1.0, 2.0, -0.5], requires_grad=True)
    loss = uncertainty_loss(entropies, gamma=10.0)
    torch.testing.assert_close(loss, torch.tensor(7.5))
    loss.backward()
    torch.testing.assert_close(entropies.grad, -torch.ones(3))  # raising entropy lowers the loss
    assert uncertainty_loss([torch.tensor(8.0), torch.tensor(4.0)], gamma=10.0).item() == 0.0


# ----------------------------------------------------------------------------- uncertainty estimation


def test_eval_mode_is_deterministic_and_returns_the_mean() -> None:
    layer = UncertaintyEstimation(D).eval()
    x = torch.randn(1, D, 4, 8)
    a, b = layer(x), layer(x)
    assert torch.equal(a.features, b.features)
    assert torch.equal(a.features, a.mean) and torch.equal(a.mean, x)
    assert a.variance.shape == x.shape and (a.variance > 0).all()


def test_training_samples_follow_the_predicted_gaussian() -> None:
    torch.manual_seed(0)
    layer = UncertaintyEstimation(D, init_variance=0.25).train()
    x = torch.randn(1, D, 16, 16)
    out = layer(x)
    z = (out.features - out.mean) / out.variance.sqrt()  # standardised noise, 8192 draws
    assert not torch.equal(out.features, out.mean)
    assert abs(z.mean().item()) < 0.05
    assert abs(z.std().item() - 1.0) < 0.05
    torch.testing.assert_close(out.variance.mean(), torch.tensor(0.25), atol=0.01, rtol=0)


def test_gradients_reach_mean_and_sigma_through_the_sample() -> None:
    layer = UncertaintyEstimation(D).train()
    x = torch.randn(1, D, 4, 8, requires_grad=True)
    layer(x).features.square().sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0  # through mu
    grad = layer.variance_conv.bias.grad  # through sigma
    assert grad is not None and grad.abs().sum() > 0


def test_eval_features_do_not_depend_on_the_variance_branch() -> None:
    layer = UncertaintyEstimation(D).eval()
    x = torch.randn(1, D, 4, 8, requires_grad=True)
    layer(x).features.sum().backward()
    assert layer.variance_conv.bias.grad is None
    assert torch.equal(x.grad, torch.ones_like(x))


def test_global_mean_and_local_mean() -> None:
    x = torch.randn(1, D, 4, 8)
    glob = UncertaintyEstimation(D, mean_mode="global").eval()(x).mean
    torch.testing.assert_close(glob, x.mean(dim=(2, 3), keepdim=True).expand_as(x))
    local = UncertaintyEstimation(D, mean_kernel=3).eval()(x).mean
    torch.testing.assert_close(local, F.avg_pool2d(x, 3, 1, 1, count_include_pad=False))


def test_uncertainty_layer_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="mean_mode"):
        UncertaintyEstimation(D, mean_mode="pixel")
    with pytest.raises(ValueError, match="odd"):
        UncertaintyEstimation(D, kernel_size=2)
    with pytest.raises(ValueError, match="init_variance"):
        UncertaintyEstimation(D, init_variance=0.0)


# ----------------------------------------------------------------------------- interaction stage


def test_interaction_attends_scale_by_scale() -> None:
    torch.manual_seed(0)
    stage = InteractionStage(D, num_heads=4, num_steps=2)
    f_p1 = torch.randn(M, D)
    tokens = [torch.randn(n, D, requires_grad=True) for n in (32, 8, 2)]
    f_p2, f_p3 = stage(f_p1, tokens)
    assert f_p2.shape == f_p3.shape == (M, D)
    f_p2.sum().backward(retain_graph=True)
    assert tokens[0].grad.abs().sum() > 0 and tokens[1].grad is None  # f_p2 sees scale 1 only
    f_p3.sum().backward()
    assert tokens[1].grad.abs().sum() > 0 and tokens[2].grad is None  # scale 3 is not attended


def test_interaction_is_invariant_to_image_token_order() -> None:
    torch.manual_seed(0)
    stage = InteractionStage(D).double()
    f_p1 = torch.randn(M, D, dtype=torch.float64)
    tokens = [torch.randn(n, D, dtype=torch.float64) for n in (32, 8)]
    perm = torch.randperm(32)
    a = stage(f_p1, tokens)
    b = stage(f_p1, [tokens[0][perm], tokens[1]])
    torch.testing.assert_close(a[0], b[0])
    torch.testing.assert_close(a[1], b[1])


def test_interaction_needs_enough_scales() -> None:
    with pytest.raises(ValueError, match="scales"):
        InteractionStage(D, num_steps=2)(torch.randn(M, D), [torch.randn(4, D)])


# ----------------------------------------------------------------------------- score maps


def test_score_maps_are_cosine_similarities_and_final_is_their_max() -> None:
    image = torch.randn(42, D)
    points = [torch.randn(M, D) for _ in range(3)]
    out = ScoreMaps()(image, points)
    assert out.initial.shape == (3, 42, M) and out.final.shape == (42, M)
    for k in range(3):
        cosine = F.cosine_similarity(image[:, None], points[k][None], dim=-1)
        torch.testing.assert_close(out.initial[k], cosine)
    expected = torch.maximum(torch.maximum(out.initial[0], out.initial[1]), out.initial[2])
    assert torch.equal(out.final, expected)
    torch.testing.assert_close(out.image_tokens.norm(dim=-1), torch.ones(42))
    torch.testing.assert_close(out.image_tokens @ out.point_feats[1].T, out.initial[1])


def test_released_reduction_is_the_max_distance() -> None:
    image, points = torch.randn(42, D), [torch.randn(M, D) for _ in range(3)]
    out = ScoreMaps("min_similarity")(image, points)
    distance = torch.sqrt(2 - 2 * out.initial)
    torch.testing.assert_close(torch.sqrt(2 - 2 * out.final), distance.amax(dim=0))
    assert (out.final <= ScoreMaps()(image, points).final).all()


def test_score_maps_reject_bad_arguments() -> None:
    with pytest.raises(ValueError, match="reduce"):
        ScoreMaps("mean")
    with pytest.raises(ValueError, match="point_feats"):
        ScoreMaps()(torch.randn(4, D), [])


# ----------------------------------------------------------------------------- UHMM


def _check_shapes(out: UHMMOutput, k: int) -> None:
    t = LAYOUT.num_tokens
    assert out.image_tokens.shape == (t, D)
    assert out.initial_scores.shape == (k, t, M) and out.scores.shape == (t, M)
    assert len(out.point_feats) == k and all(f.shape == (M, D) for f in out.point_feats)
    assert out.entropies.shape == (3,)
    assert [tuple(p.shape) for p in out.pyramid] == [(1, D, h, w) for h, w in LAYOUT.grid_shapes]


def test_uhmm_shapes_full() -> None:
    tokens, points = _tokens()
    out = _uhmm()(tokens, points, GRID)
    _check_shapes(out, k=3)
    for s, (h, w) in enumerate(LAYOUT.grid_shapes):
        assert out.means[s].shape == out.variances[s].shape == (1, D, h, w)
        assert out.variance_maps[s].shape == (h, w)
        torch.testing.assert_close(out.variance_maps[s], out.variances[s][0].mean(0))
    assert torch.equal(out.scores, out.initial_scores.amax(dim=0))


def test_uhmm_accepts_a_map_or_tokens() -> None:
    model = _uhmm().eval()
    tokens, points = _tokens()
    image_map = tokens.T.reshape(1, D, *GRID)
    torch.testing.assert_close(model(tokens, points, GRID).scores, model(image_map, points).scores)


def test_uhmm_token_order_is_the_layout_order() -> None:
    model = _uhmm(use_uncertainty=False).eval()
    out = model(*_tokens(), GRID)
    for s, (h, w) in enumerate(LAYOUT.grid_shapes):
        r, c = h - 1, w - 1  # last patch of the scale
        expected = F.normalize(out.pyramid[s][0, :, r, c], dim=0)
        torch.testing.assert_close(out.image_tokens[LAYOUT.offsets[s] + r * w + c], expected)


def test_uhmm_without_interaction_has_one_map() -> None:
    out = _uhmm(use_interaction=False)(*_tokens(), GRID)
    _check_shapes(out, k=1)
    assert torch.equal(out.scores, out.initial_scores[0])


def test_uhmm_without_uncertainty_has_no_variance() -> None:
    model = _uhmm(use_uncertainty=False).train()
    tokens, points = _tokens()
    out = model(tokens, points, GRID)
    _check_shapes(out, k=3)
    assert out.variances == [None] * 3 and out.means == [None] * 3
    assert torch.equal(out.entropies, torch.zeros(3))
    torch.testing.assert_close(model(tokens, points, GRID).scores, out.scores)  # nothing is sampled


def test_uhmm_released_uncertainty_scales() -> None:
    out = _uhmm(uncertainty_scales=(0, 1))(*_tokens(), GRID)
    assert out.variances[0] is not None and out.variances[1] is not None and out.variances[2] is None
    assert out.entropies[2].item() == 0.0 and out.entropies[0].item() != 0.0


def test_uhmm_eval_is_deterministic_training_is_not() -> None:
    model = _uhmm()
    tokens, points = _tokens()
    model.eval()
    assert torch.equal(model(tokens, points, GRID).scores, model(tokens, points, GRID).scores)
    model.train()
    assert not torch.equal(model(tokens, points, GRID).scores, model(tokens, points, GRID).scores)


def test_uhmm_gradients_reach_inputs_variance_and_interaction() -> None:
    model = _uhmm().train()
    tokens, points = _tokens()
    tokens.requires_grad_(True)
    points.requires_grad_(True)
    out = model(tokens, points, GRID)
    (out.scores.sum() - out.entropies.sum()).backward()
    assert tokens.grad.abs().sum() > 0 and points.grad.abs().sum() > 0
    for layer in model.uncertainty.values():
        assert layer.variance_conv.weight.grad.abs().sum() > 0
    assert model.interaction.steps[1].attention.attention.q_proj.weight.grad.abs().sum() > 0


def test_uhmm_with_no_nodes() -> None:
    out = _uhmm().eval()(_tokens()[0], torch.zeros(0, D), GRID)
    assert out.scores.shape == (LAYOUT.num_tokens, 0)
    assert out.initial_scores.shape == (3, LAYOUT.num_tokens, 0)


def test_uhmm_rejects_tokens_without_grid() -> None:
    tokens, points = _tokens()
    with pytest.raises(ValueError, match="grid_shape"):
        _uhmm()(tokens, points)
    with pytest.raises(ValueError, match="do not fill"):
        _uhmm()(tokens, points, (4, 4))
    with pytest.raises(ValueError, match="uncertainty_scales"):
        _uhmm(uncertainty_scales=(3,))


def test_default_initial_variance_has_zero_entropy() -> None:
    out = _uhmm().eval()(*_tokens(), GRID)
    torch.testing.assert_close(out.entropies, torch.zeros(3), atol=0.05 * D, rtol=0)
    assert math.isclose(out.variances[0].mean().item(), ZERO_ENTROPY_VARIANCE, rel_tol=0.1)


def test_uhmm_runs_on_the_inputs_device() -> None:
    # The meta device fails on any tensor created on the CPU behind the input's back.
    model = _uhmm(uncertainty_scales=(0, 1)).to("meta").train()
    tokens, points = (x.to("meta") for x in _tokens())
    out = model(tokens, points, GRID)
    assert out.scores.device.type == out.entropies.device.type == "meta"
    out.scores.sum().backward()


@pytest.mark.parametrize(
    ("gamma", "layers", "with_e"), [(15.0, 3, True), (-170.0, 3, True), (10.0, 2, False)]
)
def test_hinge_variance_is_where_l_sig_starts_to_bite(gamma: float, layers: int, with_e: bool) -> None:
    variance = hinge_variance(gamma, D, layers, with_e)
    maps = [torch.full((1, D, 2, 3), variance, dtype=torch.float64)] * layers
    entropies = torch.stack([layer_entropy(v, with_e) for v in maps])
    torch.testing.assert_close(entropies.sum(), torch.tensor(gamma, dtype=torch.float64))
    below = [0.9 * v for v in maps]
    assert uncertainty_loss(torch.stack([layer_entropy(v, with_e) for v in below]), gamma) > 0


def test_hinge_variance_rejects_empty_layers() -> None:
    with pytest.raises(ValueError, match="num_layers"):
        hinge_variance(15.0, D, 0)


def test_global_mean_is_refused_where_it_feeds_the_score_map() -> None:
    # It was accepted, and every level-0 / level-1 row of the score map was the same: 1 distinct row.
    with pytest.raises(ValueError, match="1 distinct row"):
        _uhmm(mean_mode="global")
    _uhmm(mean_mode="global", use_uncertainty=False)  # nothing is averaged: allowed
