"""ResNet-FPN image backbone: shapes, the coarse and fine maps' definitions, gradients, bad input.

Its agreement with 2D3D-MATR, tensor for tensor, is tested in test_reference_image.py.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from b23d.config import ImageBackboneConfig, get_config
from b23d.model.image_backbone import BasicBlock, ImageBackbone


@pytest.fixture(scope="module")
def backbone() -> ImageBackbone:
    torch.manual_seed(0)
    return ImageBackbone(base_channels=16, output_channels=24, num_blocks=(1, 1, 1))


# ----------------------------------------------------------------------------- shapes


def test_shapes_tiny_image(backbone: ImageBackbone) -> None:
    coarse, fine = backbone(torch.randn(1, 1, 80, 160), (4, 8))
    assert coarse.shape == (1, 64, 4, 8)
    assert fine.shape == (1, 24, 80, 160)
    assert backbone.coarse_channels == 64 and backbone.output_channels == 24


def test_feature_maps_finest_first(backbone: ImageBackbone) -> None:
    maps = backbone.feature_maps(torch.randn(1, 1, 80, 160))
    assert [tuple(m.shape) for m in maps] == [
        (1, 24, 80, 160),
        (1, 16, 40, 80),
        (1, 32, 20, 40),
        (1, 64, 10, 20),
    ]


def test_odd_image_size_keeps_full_resolution(backbone: ImageBackbone) -> None:
    maps = backbone.feature_maps(torch.randn(1, 1, 75, 101))
    assert [tuple(m.shape[-2:]) for m in maps] == [(75, 101), (38, 51), (19, 26), (10, 13)]
    coarse, fine = backbone(torch.randn(1, 1, 75, 101), (3, 5))
    assert coarse.shape == (1, 64, 3, 5) and fine.shape == (1, 24, 75, 101)


def test_reference_blocks_by_default() -> None:
    with torch.device("meta"):
        model = ImageBackbone()
    assert model.encoder1.conv.kernel_size == (7, 7) and model.encoder1.conv.stride == (2, 2)
    assert [len(model.encoder2), len(model.encoder3), len(model.encoder4)] == [2, 2, 2]
    widths = [stage[0].conv1.conv.out_channels for stage in (model.encoder2, model.encoder3, model.encoder4)]
    assert widths == [128, 256, 512]
    assert model.coarse_channels == 512 and model.output_channels == 128


def test_preset_widths_build() -> None:
    for preset in ("paper-rgbdv2", "synth-small"):
        ib = get_config(preset).image_backbone
        with torch.device("meta"):
            model = ImageBackbone(ib.in_channels, ib.base_channels, ib.output_channels, ib.num_blocks)
        assert model.coarse_channels == ib.coarse_channels == 4 * ib.base_channels


def test_stride_two_identity_is_a_strided_3x3_conv_with_group_norm() -> None:
    block = BasicBlock(16, 32, stride=2)
    assert block.identity.conv.kernel_size == (3, 3) and block.identity.conv.stride == (2, 2)
    assert isinstance(block.identity.norm, torch.nn.GroupNorm) and block.identity.act is None
    assert block(torch.randn(1, 16, 7, 9)).shape == (1, 32, 4, 5)
    assert isinstance(BasicBlock(16, 16).identity, torch.nn.Identity)


# ----------------------------------------------------------------------------- numbers


def test_coarse_is_the_eighth_decoder_map_resized_with_aligned_corners(backbone: ImageBackbone) -> None:
    image = torch.randn(1, 1, 80, 160)
    with torch.no_grad():
        fine_map, *_, eighth = backbone.feature_maps(image)
        coarse, fine = backbone(image, (4, 8))
    torch.testing.assert_close(
        coarse, F.interpolate(eighth, size=(4, 8), mode="bilinear", align_corners=True)
    )
    assert not torch.allclose(coarse, F.interpolate(eighth, size=(4, 8), mode="bilinear"))
    assert torch.equal(fine, fine_map)


def test_fine_features_are_not_normalised(backbone: ImageBackbone) -> None:
    with torch.no_grad():
        _, fine = backbone(torch.randn(1, 1, 80, 160), (4, 8))
    norms = fine.norm(dim=1)
    assert not torch.allclose(norms, torch.ones_like(norms))


def test_last_decoder_block_and_projection_run_at_full_resolution(backbone: ImageBackbone) -> None:
    sizes = {}
    hooks = [
        getattr(backbone, name).register_forward_pre_hook(
            lambda m, i, name=name: sizes.update({name: i[0].shape})
        )
        for name in ("decoder1_2", "out_proj")
    ]
    try:
        with torch.no_grad():
            backbone(torch.randn(1, 1, 80, 160), (4, 8))
    finally:
        for hook in hooks:
            hook.remove()
    assert {name: tuple(shape[-2:]) for name, shape in sizes.items()} == {
        "decoder1_2": (80, 160),
        "out_proj": (80, 160),
    }


# ----------------------------------------------------------------------------- gradients


def test_gradients_reach_the_stem_from_both_outputs(backbone: ImageBackbone) -> None:
    for pick in (0, 1):
        backbone.zero_grad()
        outputs = backbone(torch.randn(1, 1, 80, 160), (4, 8))
        outputs[pick].square().mean().backward()
        grad = backbone.encoder1.conv.weight.grad
        assert grad is not None and grad.abs().sum() > 0


def test_every_parameter_gets_a_gradient(backbone: ImageBackbone) -> None:
    backbone.zero_grad()
    coarse, fine = backbone(torch.randn(1, 1, 80, 160), (4, 8))
    (coarse.square().mean() + fine.square().mean()).backward()
    missing = [n for n, p in backbone.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


# ----------------------------------------------------------------------------- exceptions


def test_rejects_unbatched_image(backbone: ImageBackbone) -> None:
    with pytest.raises(ValueError, match="image"):
        backbone(torch.randn(1, 80, 160), (4, 8))


def test_rejects_a_base_width_the_group_norm_rule_cannot_split() -> None:
    with pytest.raises(ValueError, match="GroupNorm"):
        ImageBackbone(base_channels=8)


def test_rejects_bad_block_counts() -> None:
    with pytest.raises(ValueError, match="num_blocks"):
        ImageBackbone(base_channels=16, num_blocks=(1, 1))


def test_config_names_the_bad_field() -> None:
    with pytest.raises(ValueError, match=r"image_backbone\.base_channels 12: GroupNorm"):
        ImageBackboneConfig(base_channels=12)
    with pytest.raises(ValueError, match=r"image_backbone\.base_channels"):
        get_config("synth-small", image_backbone__base_channels=8)
    with pytest.raises(ValueError, match=r"image_backbone\.num_blocks"):
        ImageBackboneConfig(num_blocks=(2, 0, 2))


# ----------------------------------------------------------------------------- devices


def test_runs_on_the_inputs_device() -> None:
    # The meta device fails on any tensor created on the CPU behind the input's back.
    model = ImageBackbone(base_channels=16, output_channels=8, num_blocks=(1, 1, 1)).to("meta")
    coarse, fine = model(torch.randn(1, 1, 80, 160, device="meta"), (4, 8))
    assert coarse.device.type == fine.device.type == "meta"
