"""Presets, ablations, overrides, JSON round trip and diff of :mod:`b23d.config`."""

from __future__ import annotations

import dataclasses
import json

import pytest

from b23d.config import (
    ABLATIONS,
    PRESETS,
    ModelConfig,
    diff,
    from_dict,
    get_config,
    replace_fields,
    to_dict,
)

# --------------------------------------------------------------------------- presets


def test_paper_presets_carry_the_reference_numbers():
    rgbd, seven = get_config("paper-rgbdv2"), get_config("paper-7scenes")
    for config in (rgbd, seven):
        assert config.image_size == (480, 640)
        assert config.point_backbone.max_points == 30000
        ib = config.image_backbone
        assert (ib.base_channels, ib.coarse_channels, ib.output_channels, ib.num_blocks) == (
            128,
            512,
            128,
            (2, 2, 2),
        )
        assert config.transformer.hidden == 256
        assert config.transformer.blocks == ("self", "cross") * 3
        assert config.layout.grid_shapes == ((24, 32), (12, 16), (6, 8))
        assert config.layout.num_tokens == 1008
        assert config.matching.coarse_min_matches == 96
        assert config.matching.fine_min_similarity == 0.75
        assert config.pose.reprojection_error == 8.0 and config.pose.iterations == 50000
    assert (rgbd.matching.coarse_topk, rgbd.matching.coarse_max_distance, rgbd.matching.fine_topk) == (
        5,
        0.85,
        2,
    )
    assert (seven.matching.coarse_topk, seven.matching.coarse_max_distance, seven.matching.fine_topk) == (
        3,
        0.75,
        1,
    )
    assert (rgbd.uhmm.gamma, rgbd.amam.grl_lambda) == (10.0, 0.003)
    assert (seven.uhmm.gamma, seven.amam.grl_lambda) == (15.0, 0.01)


def test_synth_small_is_smaller():
    small, paper = get_config("synth-small"), get_config("paper-rgbdv2")
    assert small.coarse_shape == (24, 32)  # the reference's fixed coarse grid, 10 px patches
    assert small.point_backbone.max_points <= 8000
    assert small.transformer.hidden < paper.transformer.hidden
    assert small.image_backbone.coarse_channels < paper.image_backbone.coarse_channels


def test_paper_defaults_not_the_released_code():
    config = get_config("paper-rgbdv2")
    assert config.uhmm.score_reduce == "max_similarity"
    assert config.loss.domain_weight > 0


# --------------------------------------------------------------------------- ablations


@pytest.mark.parametrize("ablation", list(ABLATIONS))
def test_ablation_switches(ablation):
    config = get_config("synth-small", ablation)
    assert config.ablation == ablation
    flags = (config.uhmm.use_interaction, config.uhmm.use_uncertainty, config.amam.enabled)
    assert flags == ABLATIONS[ablation]


def test_ablation_table_matches_figure_4a():
    assert ABLATIONS["BL"] == (False, False, False)
    assert ABLATIONS["M1"] == (True, False, False)
    assert ABLATIONS["M2"] == (True, True, False)
    assert ABLATIONS["M3"] == (True, False, True)
    assert ABLATIONS["full"] == (True, True, True)


def test_override_contradicting_the_ablation_needs_custom():
    with pytest.raises(ValueError, match="custom"):
        get_config("synth-small", "full", uhmm__use_uncertainty=False)
    config = get_config("synth-small", "custom", uhmm__use_interaction=False)
    assert config.ablation == "custom" and not config.uhmm.use_interaction


# --------------------------------------------------------------------------- overrides


def test_overrides_nested_and_top_level():
    config = get_config("synth-small", image_size=(160, 240), transformer__hidden=32, matching__fine_topk=1)
    assert config.image_size == (160, 240)
    assert config.transformer.hidden == 32
    assert config.matching.fine_topk == 1
    assert config.layout.grid_shapes == ((16, 24), (8, 12), (4, 6))  # 10 px patches


def test_replace_fields_dotted_and_list_to_tuple():
    config = replace_fields(get_config("synth-small"), {"point_backbone.neighbor_limits": [9, 9, 9, 9]})
    assert config.point_backbone.neighbor_limits == (9, 9, 9, 9)


def test_configs_are_frozen():
    config = get_config("synth-small")
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.name = "x"  # type: ignore[misc]


# --------------------------------------------------------------------------- serialisation, diff


@pytest.mark.parametrize("preset", list(PRESETS))
def test_json_round_trip(preset):
    config = get_config(preset, "M3")
    text = json.dumps(to_dict(config))
    assert from_dict(json.loads(text)) == config


def test_from_dict_fills_missing_fields_with_defaults():
    data = to_dict(get_config("paper-rgbdv2"))
    del data["matching"]["fine_topk"]
    assert from_dict(data).matching.fine_topk == ModelConfig().matching.fine_topk


def test_diff_lists_exactly_the_differing_fields():
    assert diff(get_config("synth-small"), get_config("synth-small")) == []
    lines = diff(get_config("paper-rgbdv2"), get_config("paper-7scenes"))
    fields = {line.split(":")[0] for line in lines}
    assert fields == {
        "name",
        "uhmm.gamma",
        "amam.grl_lambda",
        "matching.coarse_topk",
        "matching.coarse_max_distance",
        "matching.fine_topk",
    }
    assert "matching.coarse_topk: 5 != 3" in lines


# --------------------------------------------------------------------------- exceptions


def test_unknown_preset_lists_valid_names():
    with pytest.raises(ValueError, match="paper-rgbdv2, paper-7scenes, synth-small"):
        get_config("paper-kitti")


def test_unknown_ablation_lists_valid_names():
    with pytest.raises(ValueError, match="BL, M1, M2, M3, full"):
        get_config("synth-small", "M4")


def test_unknown_override_is_named():
    with pytest.raises(ValueError, match="transformer.width"):
        get_config("synth-small", transformer__width=3)
    with pytest.raises(ValueError, match="unknown config field"):
        from_dict({"bogus": 1})


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"image_size": (100, 100)}, "image_size"),
        ({"transformer__heads": 3}, "heads"),
        ({"transformer__blocks": ("self", "mlp")}, "blocks"),
        ({"point_backbone__neighbor_limits": (1, 2)}, "neighbor_limits"),
        ({"uhmm__score_reduce": "mean"}, "score_reduce"),
        ({"uhmm__mean_mode": "global"}, "1 distinct row"),
        ({"pose__confidence": 1.5}, "confidence"),
    ],
)
def test_invalid_values_raise_clear_errors(overrides, message):
    with pytest.raises(ValueError, match=message):
        get_config("synth-small", **overrides)
