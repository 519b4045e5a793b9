"""Positional encoding and the cross-modal transformer: shapes, equivariance, numbers, edge cases."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from b23d.model.positional_encoding import FourierEmbedding, PositionalEncoding, grid_coordinates
from b23d.model.transformer import CrossModalTransformer, MultiHeadAttention

D = 32


@pytest.fixture(scope="module")
def transformer() -> CrossModalTransformer:
    torch.manual_seed(0)
    return CrossModalTransformer(image_input_dim=48, point_input_dim=40, hidden_dim=D, num_heads=4).eval()


def _inputs(ni: int = 32, np_: int = 20, seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(ni, 48, generator=g),
        torch.rand(ni, 2, generator=g) * 2 - 1,
        torch.randn(np_, 40, generator=g),
        torch.randn(np_, 3, generator=g),
    )


# ----------------------------------------------------------------------------- positional encoding


def test_grid_coordinates_are_a_row_major_unit_meshgrid() -> None:
    out = grid_coordinates(3, 5)
    assert out.shape == (15, 2)
    torch.testing.assert_close(out[0], torch.tensor([0.0, 0.0]))  # (row, col), both ends included
    torch.testing.assert_close(out[4], torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(out[5], torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(out[-1], torch.tensor([1.0, 1.0]))


def test_fourier_embedding_values() -> None:
    embed = FourierEmbedding(num_frequencies=3)
    x = torch.tensor([[0.25, -0.5]])
    out = embed(x)
    assert out.shape == (1, 2 * 7) and embed.output_dim(2) == 14
    # The reference's order: the input, then per frequency 2^l (no pi) the sin, then the cos, of all
    # coordinates.
    expected = [0.25, -0.5]
    for f in (1.0, 2.0, 4.0):
        expected += [math.sin(f * 0.25), math.sin(f * -0.5), math.cos(f * 0.25), math.cos(f * -0.5)]
    torch.testing.assert_close(out[0], torch.tensor(expected))


def test_centred_point_encoding_is_translation_invariant() -> None:
    torch.manual_seed(0)
    pe = PositionalEncoding(3, D, num_frequencies=10, center=True)
    points = torch.randn(50, 3, dtype=torch.float64)
    pe = pe.double()
    torch.testing.assert_close(pe(points), pe(points + torch.tensor([3.0, -2.0, 7.0], dtype=torch.float64)))


# ----------------------------------------------------------------------------- attention numbers


def test_multi_head_attention_matches_explicit_softmax() -> None:
    torch.manual_seed(0)
    mha = MultiHeadAttention(D, num_heads=4)
    query, source = torch.randn(7, D), torch.randn(11, D)
    q = mha.q_proj(query).view(7, 4, 8).transpose(0, 1)
    k = mha.k_proj(source).view(11, 4, 8).transpose(0, 1)
    v = mha.v_proj(source).view(11, 4, 8).transpose(0, 1)
    attn = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(8), dim=-1)  # (H, 7, 11)
    expected = mha.out_proj((attn @ v).transpose(0, 1).reshape(7, D))
    torch.testing.assert_close(mha(query, source), expected, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- shapes


def test_shapes(transformer: CrossModalTransformer) -> None:
    img, pts = transformer(*_inputs())
    assert img.shape == (32, D) and pts.shape == (20, D)
    assert len(transformer.layers) == 6
    assert transformer.blocks == ("self", "cross") * 3


def test_default_block_widths() -> None:
    model = CrossModalTransformer(512, 1024)
    assert model.hidden_dim == 256
    assert model.layers[0].attention.attention.num_heads == 4
    assert model.layers[0].feed_forward.mlp[0].out_features == 512  # FFN 2x


# ----------------------------------------------------------------------------- equivariance
# In float64: float32 sums taken in another order differ by ~1e-7, which the 2^9 pi frequency amplifies.


@pytest.fixture(scope="module")
def transformer64(transformer: CrossModalTransformer) -> CrossModalTransformer:
    return copy.deepcopy(transformer).double()


def _inputs64() -> tuple[torch.Tensor, ...]:
    return tuple(x.double() for x in _inputs())


def test_permuting_points_permutes_outputs(transformer64: CrossModalTransformer) -> None:
    img_feats, img_coords, pts_feats, pts_coords = _inputs64()
    perm = torch.randperm(pts_feats.shape[0], generator=torch.Generator().manual_seed(3))
    img_a, pts_a = transformer64(img_feats, img_coords, pts_feats, pts_coords)
    img_b, pts_b = transformer64(img_feats, img_coords, pts_feats[perm], pts_coords[perm])
    torch.testing.assert_close(pts_b, pts_a[perm], atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(img_b, img_a, atol=1e-10, rtol=1e-10)


def test_permuting_image_tokens_permutes_outputs(transformer64: CrossModalTransformer) -> None:
    img_feats, img_coords, pts_feats, pts_coords = _inputs64()
    perm = torch.randperm(img_feats.shape[0], generator=torch.Generator().manual_seed(4))
    img_a, pts_a = transformer64(img_feats, img_coords, pts_feats, pts_coords)
    img_b, pts_b = transformer64(img_feats[perm], img_coords[perm], pts_feats, pts_coords)
    torch.testing.assert_close(img_b, img_a[perm], atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(pts_b, pts_a, atol=1e-10, rtol=1e-10)


def test_cross_block_points_attend_to_the_updated_image_tokens() -> None:
    # One cross block: the point update must see the image tokens this block already updated.
    torch.manual_seed(0)
    model = CrossModalTransformer(48, 40, hidden_dim=D, num_heads=4, blocks=("cross",)).eval()
    img_feats, img_coords, pts_feats, pts_coords = _inputs()
    img, pts = model(img_feats, img_coords, pts_feats, pts_coords)
    img0 = model.image_proj(img_feats) + model.image_pos(img_coords)
    pts0 = model.point_proj(pts_feats) + model.point_pos(pts_coords)
    layer = model.layers[0]
    img1 = layer(img0, pts0)
    torch.testing.assert_close(img, model.out_proj(img1))
    torch.testing.assert_close(pts, model.out_proj(layer(pts0, img1)))
    assert (pts - model.out_proj(layer(pts0, img0))).abs().max() > 1e-4


def test_cross_blocks_mix_the_modalities(transformer: CrossModalTransformer) -> None:
    img_feats, img_coords, pts_feats, pts_coords = _inputs()
    img_a, _ = transformer(img_feats, img_coords, pts_feats, pts_coords)
    img_b, _ = transformer(img_feats, img_coords, pts_feats + 1.0, pts_coords)
    assert (img_a - img_b).abs().max() > 1e-3


def test_point_translation_does_not_change_outputs(transformer64: CrossModalTransformer) -> None:
    img_feats, img_coords, pts_feats, pts_coords = _inputs64()
    a = transformer64(img_feats, img_coords, pts_feats, pts_coords)
    b = transformer64(img_feats, img_coords, pts_feats, pts_coords + 5.0)
    torch.testing.assert_close(a[0], b[0], atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(a[1], b[1], atol=1e-9, rtol=1e-9)


# ----------------------------------------------------------------------------- gradients


def test_gradients_reach_inputs_of_both_modalities(transformer: CrossModalTransformer) -> None:
    img_feats, img_coords, pts_feats, pts_coords = _inputs()
    img_feats.requires_grad_(True)
    pts_feats.requires_grad_(True)
    _, pts = transformer(img_feats, img_coords, pts_feats, pts_coords)
    pts.sum().backward()  # the point output depends on the image through the cross blocks
    assert img_feats.grad is not None and img_feats.grad.abs().sum() > 0
    assert pts_feats.grad is not None and pts_feats.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- edge cases, exceptions


def test_no_points_gives_finite_image_tokens(transformer: CrossModalTransformer) -> None:
    img_feats, img_coords, _, _ = _inputs()
    img, pts = transformer(img_feats, img_coords, torch.zeros(0, 40), torch.zeros(0, 3))
    assert pts.shape == (0, D)
    assert torch.isfinite(img).all()


def test_rejects_unknown_block_kind() -> None:
    with pytest.raises(ValueError, match="blocks"):
        CrossModalTransformer(8, 8, hidden_dim=16, blocks=("self", "swap"))


def test_rejects_heads_not_dividing_width() -> None:
    with pytest.raises(ValueError, match="num_heads"):
        CrossModalTransformer(8, 8, hidden_dim=30, num_heads=4)


def test_runs_on_the_inputs_device(transformer: CrossModalTransformer) -> None:
    # The meta device fails on any tensor created on the CPU behind the input's back.
    model = copy.deepcopy(transformer).to("meta")
    img, pts = model(*(x.to("meta") for x in _inputs()))
    assert img.device.type == pts.device.type == "meta"
