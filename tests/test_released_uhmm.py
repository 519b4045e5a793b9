"""Variant "released": its config, the map-sized uncertainty layer, the shared interaction module, its UHMM.

The numbers of the released code itself are checked against its golden fixture in
tests/test_reference_b23dnet.py; these tests pin the structure: shapes, call order, what feeds what, when
it draws, and the config that selects it.
"""

from __future__ import annotations

import math

import pytest
import torch

from b23d.config import (
    RELEASED_DEPARTURES,
    get_config,
    parse_overrides,
    released_updates,
    replace_fields,
    to_dict,
)
from b23d.model.b23dnet import B23DNet
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.released_interaction import SharedCrossInteraction
from b23d.model.released_uhmm import ReleasedUHMM
from b23d.model.released_uncertainty import MapUncertainty, ReleasedDraws
from b23d.model.transformer import CrossModalTransformer
from b23d.model.uhmm import UHMM
from b23d.model.uncertainty import per_level_uncertainty_loss

D = 16
LAYOUT = ImagePatchLayout(80, 160, patch_size=20)  # grids 4x8, 2x4, 1x2: 32 + 8 + 2 = 42 tokens
GRID = LAYOUT.grid_shapes[0]
M = 13
INTERACTION = {"image_input_dim": 8, "point_input_dim": 8, "num_heads": 2, "blocks": ("self", "cross") * 3}


def _tokens(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(GRID[0] * GRID[1], D, generator=g), torch.randn(M, D, generator=g)


def _uhmm(**kwargs) -> ReleasedUHMM:
    torch.manual_seed(0)
    return ReleasedUHMM(D, LAYOUT.grid_shapes, INTERACTION, **kwargs)


# ----------------------------------------------------------------------------- config


def test_variant_released_sets_every_departure_field_and_the_paper_default_is_unchanged():
    paper = get_config("paper-rgbdv2")
    assert paper.variant == "paper" and paper.uhmm.mean_mode == "patch" and not paper.uhmm.sample_at_eval
    released = get_config("paper-rgbdv2", variant="released")
    flat = _flat(to_dict(released))
    for field, value in released_updates("paper-rgbdv2").items():
        assert flat[field] == (list(value) if isinstance(value, tuple) else value), field
    assert released.uhmm.variance_activation == "relu" and released.uhmm.level2_interaction
    assert released.matching.coarse_max_distance == 0.8 and not released.uhmm.sample_at_eval
    seven = get_config("paper-7scenes", variant="released")
    assert seven.uhmm.variance_activation == "softplus" and not seven.uhmm.level2_interaction
    # Every field a departure names exists in the config.
    every = set(_flat(to_dict(paper))) | {"variant"}
    assert all(field in every for d in RELEASED_DEPARTURES for field in d.fields)


def _flat(data: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in data.items():
        out |= _flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value}
    return out


def test_the_cli_override_selects_the_variant():
    config = get_config("paper-7scenes", "M2", **parse_overrides(["variant=released"]))
    assert config.variant == "released" and config.ablation == "M2" and config.uhmm.mean_mode == "global"


@pytest.mark.parametrize(
    ("variant", "overrides", "message"),
    [
        ("released", {"uhmm__mean_mode": "patch"}, "implements uhmm.mean_mode='global' only"),
        ("released", {"uhmm__uncertainty_scales": (0, 1, 2)}, "uncertainty_scales"),
        ("paper", {"uhmm__sample_at_eval": True}, "only with variant='released'"),
        ("paper", {"uhmm__variance_activation": "relu"}, "only with variant='released'"),
        ("paper", {"variant": "bogus"}, "unknown variant"),
    ],
)
def test_contradicting_switches_are_refused(variant, overrides, message):
    with pytest.raises(ValueError, match=message):
        get_config("paper-7scenes", **({"variant": variant} | overrides))


# ----------------------------------------------------------------------------- uncertainty layer


def test_map_uncertainty_gives_one_gaussian_per_level_and_its_entropy():
    layer = MapUncertainty(D, GRID).eval()
    assert tuple(layer.variance_conv.weight.shape) == (D, D, *GRID) and not layer.variance_conv.bias.any()
    x = torch.randn(1, D, *GRID)
    out = layer(x)
    assert out.mean.shape == out.variance.shape == (1, D, 1, 1)
    torch.testing.assert_close(out.mean, x.mean(dim=(2, 3), keepdim=True))
    conv = (layer.variance_conv.weight * x).sum(dim=(1, 2, 3))  # the whole map against each filter
    torch.testing.assert_close(out.raw_variance.flatten(), conv, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(
        out.variance.flatten(), torch.nn.functional.softplus(conv) + 1e-6, rtol=1e-5, atol=1e-6
    )
    expected = 0.5 * (D * math.log(2 * math.pi) + out.variance.log().sum())  # no e
    torch.testing.assert_close(out.entropy, expected)
    # Eval without sample_at_eval: every token is the mean, and nothing is drawn.
    state = torch.random.get_rng_state()
    assert torch.equal(out.tokens, out.mean.flatten().expand(GRID[0] * GRID[1], -1))
    layer(x)
    assert torch.equal(torch.random.get_rng_state(), state)


def test_map_uncertainty_relu_floor():
    layer = MapUncertainty(D, GRID, activation="relu").eval()
    with torch.no_grad():
        layer.variance_conv.weight.fill_(-1.0)
    out = layer(torch.ones(1, D, *GRID))
    assert torch.equal(out.variance, torch.full_like(out.variance, 1e-6))


def test_map_uncertainty_draws_in_training_or_with_sample_at_eval():
    x = torch.randn(1, D, *GRID)
    for layer in (MapUncertainty(D, GRID).train(), MapUncertainty(D, GRID, sample_at_eval=True).eval()):
        torch.manual_seed(1)
        first = layer(x).tokens
        torch.manual_seed(1)
        assert torch.equal(first, layer(x).tokens)  # one seed: bitwise the same
        assert not torch.equal(first, layer(x).tokens)  # another draw: different
        assert len(torch.unique(first, dim=0)) == GRID[0] * GRID[1]


def test_injected_draws_are_the_dropout_mask_and_eps():
    layer = MapUncertainty(D, GRID).eval()
    x = torch.randn(1, D, *GRID)
    mask = torch.arange(D) % 3 == 0
    eps = torch.randn(GRID[0] * GRID[1], D)
    layer.inject(ReleasedDraws(mask, eps))
    out = layer(x)
    expected = out.mean.flatten() * mask * 2.0 + eps * out.variance.flatten().sqrt()
    assert torch.equal(out.tokens, expected)
    layer.inject(None)
    assert not layer.draws
    with pytest.raises(ValueError, match="injected eps"):
        layer.inject(ReleasedDraws(mask, eps[:3]))
        layer(x)


def test_map_uncertainty_refuses_another_grid():
    with pytest.raises(ValueError, match="level map"):
        MapUncertainty(D, GRID)(torch.randn(1, D, 2, 4))
    with pytest.raises(ValueError, match="activation"):
        MapUncertainty(D, GRID, activation="tanh")


# ----------------------------------------------------------------------------- interaction


def test_shared_interaction_holds_the_fusion_transformers_tensors_and_runs_cross_blocks_only():
    torch.manual_seed(0)
    shared = SharedCrossInteraction(hidden_dim=D, **INTERACTION)
    fusion = CrossModalTransformer(hidden_dim=D, **INTERACTION)
    assert {k: v.shape for k, v in shared.state_dict().items()} == {
        k: v.shape for k, v in fusion.state_dict().items()
    }
    img, pts = torch.randn(7, D), torch.randn(5, D)
    out_img, out_pts = shared(img, pts)
    for layer in shared.layers:  # every block cross, the points after the updated image
        img = layer(img, pts)
        pts = layer(pts, img)
    torch.testing.assert_close(out_img, shared.out_proj(img))
    torch.testing.assert_close(out_pts, shared.out_proj(pts))


# ----------------------------------------------------------------------------- the released UHMM


def _calls(model: ReleasedUHMM) -> list[tuple[int, int]]:
    calls: list[tuple[int, int]] = []
    model.interaction.register_forward_hook(
        lambda m, args, out: calls.append((args[0].shape[0], args[1].shape[0]))
    )
    return calls


def test_interaction_order_one_module_per_level_and_q4_at_test_only():
    model = _uhmm(level2_interaction=True).eval()
    calls = _calls(model)
    tokens, points = _tokens()
    out = model(tokens, points, GRID)
    assert calls == [(32, M), (8, M), (2, M)]  # sampled level 0, level 1, raw level 2
    assert out.initial_scores.shape == (4, LAYOUT.num_tokens, M)
    assert out.loss_scores is not None
    torch.testing.assert_close(out.loss_scores, out.initial_scores[:3].amin(dim=0))
    torch.testing.assert_close(out.scores, out.initial_scores.amin(dim=0))
    assert torch.equal(out.interaction_tokens[2], out.pyramid[2][0].flatten(1).T)
    calls.clear()
    out = model.train()(tokens, points, GRID)
    assert len(calls) == 2 and out.initial_scores.shape[0] == 3 and out.loss_scores is None


def test_score_map_takes_the_raw_tokens_and_has_a_row_per_token():
    # The paper variant with a global mean had one distinct row per level; the released one scores the
    # raw pyramid tokens (the sampled ones only reach the interaction).
    model = _uhmm().train()
    tokens, points = _tokens()
    out = model(tokens, points, GRID)
    raw = torch.cat([p[0].flatten(1).T for p in out.pyramid])
    torch.testing.assert_close(out.image_tokens, torch.nn.functional.normalize(raw, dim=-1))
    assert (
        len(torch.unique(out.scores[:32], dim=0)) == 32 and len(torch.unique(out.scores[32:40], dim=0)) == 8
    )
    assert out.variance_maps[0].shape == (1, 1) and out.variance_maps[2] is None
    assert out.means[0].shape == (1, D, 1, 1)
    assert out.entropies[2] == 0 and out.entropies[0] != 0


def test_without_uncertainty_the_interaction_attends_to_the_raw_tokens():
    model = _uhmm(use_uncertainty=False).train()
    out = model(*_tokens(), GRID)
    assert len(model.uncertainty) == 0 and out.variances == [None] * 3
    assert torch.equal(out.interaction_tokens[0], out.pyramid[0][0].flatten(1).T)


def test_gradients_reach_the_variance_convolutions_through_the_interaction():
    model = _uhmm().train()
    tokens, points = _tokens()
    out = model(tokens, points, GRID)
    (out.scores.sum() - out.entropies.sum()).backward()
    for layer in model.uncertainty.values():
        assert layer.variance_conv.weight.grad.abs().sum() > 0


def test_per_level_hinge():
    entropies = torch.tensor([3.0, 12.0, 0.0])
    assert per_level_uncertainty_loss(entropies, 10.0, [0, 1]).item() == 7.0  # 7 + 0, not max(0, 10 - 15)
    assert per_level_uncertainty_loss(entropies, 10.0, []).item() == 0.0


def test_the_model_builds_the_released_uhmm_only_when_asked():
    paper = B23DNet(get_config("synth-small"))
    released = B23DNet(get_config("synth-small", variant="released"))
    assert isinstance(paper.uhmm, UHMM) and isinstance(released.uhmm, ReleasedUHMM)
    names = released.state_dict()
    assert tuple(names["uhmm.uncertainty.0.variance_conv.weight"].shape) == (64, 64, 24, 32)
    assert "uhmm.interaction.layers.5.feed_forward.norm.weight" in names
    assert "uhmm.uncertainty.2.variance_conv.weight" not in names


@pytest.mark.parametrize("preset", ["paper-7scenes", "paper-rgbdv2"])
def test_the_released_model_end_to_end(preset):
    from b23d.losses.total import B23DLoss
    from tests.test_model import TINY, plane_pair

    config = get_config(preset, variant="released", **TINY)
    torch.manual_seed(0)
    model = B23DNet(config)
    sample = plane_pair()
    out = model.train()(sample)
    layout = config.layout
    assert out.amam.logits.shape == (layout.num_tokens + len(out.point_patches.node_masks), 2)  # pyramid
    terms = B23DLoss(config)(out, sample)
    levels = [0, 1]
    expected = sum(max(0.0, config.uhmm.gamma - float(out.entropies[s].detach())) for s in levels)
    assert math.isclose(float(terms.sigma), expected, rel_tol=1e-5)
    assert float(terms.domain) > 0 and config.loss.domain_weight == 0.0
    terms.total.backward()
    model.eval()
    with torch.no_grad():
        first, second = model(sample), model(sample)
    assert torch.equal(first.scores, second.scores) and first.amam is None
    assert first.uhmm.initial_scores.shape[0] == (4 if preset == "paper-rgbdv2" else 3)
    noisy = B23DNet(replace_fields(config, {"uhmm.sample_at_eval": True}))
    noisy.load_state_dict(model.state_dict())
    noisy.eval()
    with torch.no_grad():
        assert not torch.equal(noisy(sample).uhmm.point_feats[1], noisy(sample).uhmm.point_feats[1])
