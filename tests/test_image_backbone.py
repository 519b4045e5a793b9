"""ResNet-FPN image backbone: shapes, the coarse map's definition, gradients, bad input."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from b23d.model.image_backbone import BasicBlock, ImageBackbone, group_norm


@pytest.fixture(scope="module")
def backbone() -> ImageBackbone:
    torch.manual_seed(0)
    return ImageBackbone(channels=(16, 32, 64), output_channels=24, norm_groups=8, num_blocks=(1, 1, 1))


# ----------------------------------------------------------------------------- shapes


def test_shapes_tiny_image(backbone: ImageBackbone) -> None:
    coarse, fine = backbone(torch.randn(1, 1, 80, 160), (4, 8))
    assert coarse.shape == (1, 64, 4, 8)
    assert fine.shape == (1, 24, 80, 160)
    assert backbone.coarse_channels == 64 and backbone.output_channels == 24


def test_odd_image_size_keeps_full_resolution(backbone: ImageBackbone) -> None:
    coarse, fine = backbone(torch.randn(1, 1, 75, 101), (3, 5))
    assert coarse.shape == (1, 64, 3, 5)
    assert fine.shape == (1, 24, 75, 101)


def test_paper_widths_by_default() -> None:
    model = ImageBackbone()
    assert model.stem[0].kernel_size == (7, 7) and model.stem[0].stride == (2, 2)
    assert [model.stage1[0].conv1[0].out_channels, model.stage2[0].conv1[0].out_channels] == [128, 256]
    assert model.coarse_channels == 512 and model.output_channels == 128
    assert isinstance(model.stage1[0].norm2, torch.nn.GroupNorm)


# ----------------------------------------------------------------------------- numbers


def test_coarse_is_the_eighth_resolution_map_resized_bilinearly(backbone: ImageBackbone) -> None:
    captured = {}
    handle = backbone.stage3.register_forward_hook(lambda m, i, o: captured.setdefault("c3", o))
    try:
        coarse, _ = backbone(torch.randn(1, 1, 80, 160), (4, 8))
    finally:
        handle.remove()
    assert captured["c3"].shape[-2:] == (10, 20)  # 1/8 of 80x160
    expected = F.interpolate(captured["c3"], size=(4, 8), mode="bilinear", align_corners=False)
    torch.testing.assert_close(coarse, expected)


def test_group_norm_divides_channels() -> None:
    assert group_norm(48, 32).num_groups == 16
    assert group_norm(512, 32).num_groups == 32
    assert group_norm(24, 8).num_groups == 8


def test_eval_is_deterministic(backbone: ImageBackbone) -> None:
    backbone.eval()
    image = torch.randn(1, 1, 80, 160)
    a, b = backbone(image, (4, 8)), backbone(image, (4, 8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_basic_block_strides() -> None:
    block = BasicBlock(8, 16, stride=2, norm_groups=4)
    assert block(torch.randn(1, 8, 7, 9)).shape == (1, 16, 4, 5)


# ----------------------------------------------------------------------------- gradients


def test_gradients_reach_the_stem_from_both_outputs(backbone: ImageBackbone) -> None:
    for pick in (0, 1):
        backbone.zero_grad()
        outputs = backbone(torch.randn(1, 1, 80, 160), (4, 8))
        outputs[pick].square().mean().backward()
        grad = backbone.stem[0].weight.grad
        assert grad is not None and grad.abs().sum() > 0


# ----------------------------------------------------------------------------- exceptions


def test_rejects_unbatched_image(backbone: ImageBackbone) -> None:
    with pytest.raises(ValueError, match="image"):
        backbone(torch.randn(1, 80, 160), (4, 8))


def test_rejects_bad_widths() -> None:
    with pytest.raises(ValueError, match="channels"):
        ImageBackbone(channels=(16, 32))


# ----------------------------------------------------------------------------- devices


def test_runs_on_the_inputs_device() -> None:
    # The meta device fails on any tensor created on the CPU behind the input's back.
    model = ImageBackbone(channels=(16, 32, 64), output_channels=8, norm_groups=8).to("meta")
    coarse, fine = model(torch.randn(1, 1, 80, 160, device="meta"), (4, 8))
    assert coarse.device.type == fine.device.type == "meta"
