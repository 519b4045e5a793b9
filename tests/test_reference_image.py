"""The image side against 2D3D-MATR: state-dict layout, and the golden fixture's outputs stage by stage.

The reduced-width reference weights (tests/data/reference_2d3dmatr/weights.pth) load strictly into our
:class:`ImageBackbone` and :class:`ImagePatchPyramid`; fed the fixture's image (and the fixture's transformer
output, for the pyramid) they must reproduce outputs.npz within the fixture's stated tolerances
(tests/support/reference_fixture.py). Each test prints its per-key error for the report.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from b23d.model.image_backbone import ImageBackbone
from b23d.model.image_pyramid import ImagePatchPyramid
from tests.support.reference_fixture import (
    ROOT,
    compare,
    load_outputs,
    load_pair,
    load_reference_weights,
    reference_config,
)

BACKBONE, PYRAMID = "img_backbone.", "img_pyramid."


def _golden_widths() -> tuple[int, int, int]:
    """(image base, fine output, transformer output) widths of the fixture's reduced config."""
    model = reference_config()["config"]["model"]
    ib = model["image_backbone"]
    assert ib["input_dim"] == 1 and ib["dilation"] == 1  # the only values our backbone builds
    return ib["init_dim"], ib["output_dim"], model["transformer"]["output_dim"]


def _reference_shapes(prefix: str) -> dict[str, tuple[int, ...]]:
    """Names (prefix stripped) and shapes of the full-width reference state dict."""
    tensors = json.loads((ROOT / "2d3dmatr-state-dict.json").read_text())["tensors"]
    return {t["name"][len(prefix) :]: tuple(t["shape"]) for t in tensors if t["name"].startswith(prefix)}


def _report(key: str, ours: torch.Tensor, golden: np.ndarray) -> None:
    worst, relative = compare(key, ours, golden)
    line = f"golden {key}: max abs error {worst:.3g}, relative to max|golden| {relative:.3g}"
    if golden.dtype == np.float16:  # stored rounded: also say how far ours is once rounded the same way
        rounded = np.abs(ours.numpy().astype(np.float16).astype(np.float32) - golden.astype(np.float32))
        line += f" (after rounding ours to float16: {rounded.max():.3g})"
    print(line)


@pytest.fixture(scope="module")
def backbone() -> ImageBackbone:
    base, output, _ = _golden_widths()
    model = ImageBackbone(in_channels=1, base_channels=base, output_channels=output).eval()
    model.load_state_dict(load_reference_weights(BACKBONE), strict=True)
    return model


@pytest.fixture(scope="module")
def pyramid() -> ImagePatchPyramid:
    model = ImagePatchPyramid(_golden_widths()[2]).eval()
    model.load_state_dict(load_reference_weights(PYRAMID), strict=True)
    return model


@pytest.fixture(scope="module")
def backbone_run(backbone: ImageBackbone) -> dict[str, torch.Tensor]:
    """Our backbone on the fixture image: the stored intermediate maps, all four outputs, the forward."""
    image = torch.from_numpy(load_pair()["image"])[None]  # (1, 1, 240, 320)
    captured: dict[str, torch.Tensor] = {}
    hooks = [
        getattr(backbone, name).register_forward_hook(lambda m, i, o, name=name: captured.update({name: o}))
        for name in ("encoder1", "encoder4")
    ]
    try:
        with torch.no_grad():
            maps = backbone.feature_maps(image)
            coarse, fine = backbone(image, (24, 32))
    finally:
        for hook in hooks:
            hook.remove()
    captured |= {f"img_feats_list.{i}": m for i, m in enumerate(maps)}
    return captured | {"coarse": coarse, "fine": fine}


# ----------------------------------------------------------------------------- layout (full widths)


@pytest.mark.parametrize(
    ("prefix", "build"),
    [(BACKBONE, lambda: ImageBackbone()), (PYRAMID, lambda: ImagePatchPyramid(256))],
    ids=["img_backbone", "img_pyramid"],
)
def test_state_dict_is_the_reference_one_at_full_width(prefix: str, build) -> None:
    with torch.device("meta"):  # shapes only: no memory, no initialisation
        model = build()
    ours = {name: tuple(t.shape) for name, t in model.state_dict().items()}
    reference = _reference_shapes(prefix)
    assert sorted(set(reference) - set(ours)) == [], "reference tensors without a slot"
    assert sorted(set(ours) - set(reference)) == [], "our tensors without a source"
    assert {k: v for k, v in ours.items() if reference[k] != v} == {}, "shape mismatches"


def test_group_norms_and_sizes_are_the_golden_models(
    backbone: ImageBackbone, pyramid: ImagePatchPyramid
) -> None:
    derived = reference_config()["derived"]["model"]
    golden_norms = {
        name: (layer["num_groups"], layer["num_channels"], layer["eps"])
        for name, layer in derived["groupnorm_layers"].items()
        if name.startswith((BACKBONE, PYRAMID))
    }
    ours = {
        prefix + name: (m.num_groups, m.num_channels, m.eps)
        for prefix, model in ((BACKBONE, backbone), (PYRAMID, pyramid))
        for name, m in model.named_modules()
        if isinstance(m, nn.GroupNorm)
    }
    assert ours == golden_norms
    for prefix, model in ((BACKBONE, backbone), (PYRAMID, pyramid)):
        values = sum(t.numel() for t in model.state_dict().values())
        assert values == derived["num_values_per_top_module"][prefix.rstrip(".")]


# ----------------------------------------------------------------------------- golden numbers


@pytest.mark.parametrize(
    "key",
    ["encoder1", "encoder4", "img_feats_list.0", "img_feats_list.1", "img_feats_list.2", "img_feats_list.3"],
)
def test_backbone_reproduces_the_reference(backbone_run: dict[str, torch.Tensor], key: str) -> None:
    _report(BACKBONE + key, backbone_run[key], load_outputs()[BACKBONE + key])


def test_forward_gives_the_transformer_input_and_the_fine_map(backbone_run: dict[str, torch.Tensor]) -> None:
    # The reference resizes the 1/8 decoder map to the 24x32 grid and reads it as row-major tokens.
    tokens = backbone_run["coarse"][0].flatten(1).T[None]  # (1, 768, C_c)
    _report("transformer.in.img_feats", tokens, load_outputs()["transformer.in.img_feats"])
    assert torch.equal(backbone_run["fine"], backbone_run["img_feats_list.0"])


@pytest.mark.parametrize("scale", [0, 1, 2])
def test_pyramid_reproduces_the_reference(pyramid: ImagePatchPyramid, scale: int) -> None:
    outputs = load_outputs()
    tokens = torch.from_numpy(outputs["transformer.out.img_feats_c"])  # (1, 768, D), row-major on 24x32
    grid = tokens[0].T.reshape(1, -1, 24, 32)  # (1, D, 24, 32)
    with torch.no_grad():
        maps = pyramid(grid)
    key = f"img_pyramid.all_img_feats_c.{scale}"
    _report(key, maps[scale], outputs[key])
