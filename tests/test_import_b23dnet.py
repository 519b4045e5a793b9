"""b23d import --from b23dnet: the authors' released B2-3Dnet files, strictly; detection; every bad input.

The reduced-width file is the golden fixture's ``weights.pth`` (rebuilt byte for byte,
tests/support/reference_b23dnet.py); full-width checks use the released state-dict list (names and
shapes, tests/data/reference_b23dnet/b23dnet-state-dict.json) on the meta device, or zeros.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from b23d.checkpoint import check_weights_fit, load_checkpoint, model_from_checkpoint
from b23d.cli import main as cli
from b23d.reference_import import ReferenceImportError, is_b23dnet_payload, is_reference_payload
from b23d.released_import import convert_released_state, released_config, released_to_ours
from b23d.state_shapes import expected_state_shapes
from tests.support.bad_checkpoints import (
    GOLDEN_OVERRIDES,
    code_running_pickle,
    one_error_line,
    run_import,
    save_state,
    truncated_copy,
)
from tests.support.reference_b23dnet import ROOT, released_state, write_released_weights
from tests.support.reference_fixture import ROOT as MATR_ROOT

FOLDERS = {"paper-7scenes": "B23D.7scenes", "paper-rgbdv2": "B23D.rgbdv2"}


def released_shapes(preset: str) -> dict[str, list[int]]:
    folder = json.loads((ROOT / "b23dnet-state-dict.json").read_text())["folders"][FOLDERS[preset]]
    return {t["name"]: t["shape"] for t in folder["tensors"]}


@pytest.mark.parametrize(("preset", "count"), [("paper-7scenes", 505), ("paper-rgbdv2", 507)])
def test_full_width_released_state_dict_maps_strictly(preset, count):
    shapes = released_shapes(preset)
    assert len(shapes) == count
    state = {name: torch.empty(shape, device="meta") for name, shape in shapes.items()}
    config = released_config(preset)
    mapped, dropped = convert_released_state(state, config, "fabricated.pth")
    ours = expected_state_shapes(config)
    assert list(mapped) == list(ours) and len(mapped) == 505  # matched 505, extra 0, missing 0
    assert dropped == (["p_layer.weight", "p_layer.bias"] if preset == "paper-rgbdv2" else [])
    for name, shape in shapes.items():
        if name not in dropped:
            assert tuple(mapped[released_to_ours(name)].shape) == tuple(shape), name
    assert tuple(ours["uhmm.uncertainty.0.variance_conv.weight"]) == (256, 256, 24, 32)


def test_a_b23dnet_file_is_told_apart_from_a_2d3dmatr_one():
    b23dnet = {"model": released_state()}
    matr = torch.load(MATR_ROOT / "weights.pth", weights_only=True)
    # Both hold every 2D3D-MATR tensor; before, the B2-3Dnet file was taken for 2D3D-MATR and failed.
    assert is_b23dnet_payload(b23dnet) and not is_reference_payload(b23dnet)
    assert is_reference_payload(matr) and not is_b23dnet_payload(matr)


def test_cli_import_then_every_loader_runs_the_released_model(tmp_path, capsys):
    source, out = write_released_weights(tmp_path), tmp_path / "released.safetensors"
    args = ["import", "--from", "b23dnet", str(source), "--preset", "paper-7scenes", "--out", str(out)]
    assert cli(args + [f"--override={o}" for o in GOLDEN_OVERRIDES]) == 0
    printed = capsys.readouterr()
    assert "505 tensors" in printed.out and "variant released" in printed.out and "p_layer" not in printed.err
    checkpoint = load_checkpoint(out)
    config = checkpoint.config
    assert (config.variant, config.ablation, config.name) == ("released", "full", "paper-7scenes")
    assert config.uhmm.mean_mode == "global" and config.transformer.hidden == 64
    assert all(t.dtype == torch.float32 for t in checkpoint.model_state.values())
    model, _ = model_from_checkpoint(out)
    own = model.state_dict()
    assert all(torch.equal(own[released_to_ours(name)], tensor) for name, tensor in released_state().items())


def test_p_layer_is_accepted_and_dropped_with_one_line(tmp_path, capsys):
    state = released_state()
    state["p_layer.weight"], state["p_layer.bias"] = torch.zeros(64, 64, 1), torch.zeros(64)
    source = save_state(tmp_path / "rgbd.pth", state)
    code, out = _run(tmp_path, source, preset="paper-rgbdv2", keep=True)
    assert code == 0
    lines = capsys.readouterr().err.strip().splitlines()
    dropped = [line for line in lines if "p_layer" in line]
    assert len(dropped) == 1 and "p_layer.weight, p_layer.bias dropped" in dropped[0]
    config = load_checkpoint(out).config
    assert config.uhmm.variance_activation == "relu" and config.uhmm.level2_interaction


# ----------------------------------------------------------------------------- bad input


def _run(tmp_path: Path, source: Path, *extra: str, preset: str = "paper-7scenes", keep: bool = False):
    return run_import(tmp_path, "b23dnet", source, *extra, preset=preset, keep=keep)


def test_a_pth_of_another_model_is_refused(tmp_path, capsys):
    source = save_state(tmp_path / "resnet.pth", {"fc.weight": torch.zeros(2, 2)})
    assert _run(tmp_path, source)[0] == 1
    line = one_error_line(capsys)
    assert "not a B2-3Dnet checkpoint" in line and "resnet.pth" in line and "'fc.weight'" in line


def test_a_2d3dmatr_file_is_sent_to_its_importer_and_back(tmp_path, capsys):
    assert _run(tmp_path, MATR_ROOT / "weights.pth")[0] == 1
    line = one_error_line(capsys)
    assert "a 2D3D-MATR checkpoint" in line and "--from 2d3dmatr" in line
    source = write_released_weights(tmp_path)
    out = tmp_path / "out.safetensors"
    args = ["import", "--from", "2d3dmatr", str(source), "--preset", "paper-7scenes", "--out", str(out)]
    assert cli(args) == 1 and not out.exists()
    assert "a B2-3Dnet checkpoint (it holds i0_conv.weight)" in one_error_line(capsys)


@pytest.mark.parametrize(
    ("make", "said"),
    [
        (lambda where: truncated_copy(write_released_weights(where).read_bytes(), where), "not a readable"),
        (code_running_pickle, "refused: the file holds more than tensors"),
    ],
    ids=["truncated", "code-running pickle"],
)
def test_unreadable_files_are_refused_without_running_anything(tmp_path, capsys, monkeypatch, make, said):
    monkeypatch.chdir(tmp_path)
    source = make(tmp_path)
    assert _run(tmp_path, source)[0] == 1
    line = one_error_line(capsys)
    assert source.name in line and said in line and "weights_only=False" not in line
    assert not (tmp_path / "ran-code").exists()


def test_a_missing_tensor_is_named(tmp_path, capsys):
    state = released_state()
    del state["i1_conv.bias"]
    assert _run(tmp_path, save_state(tmp_path / "missing.pth", state))[0] == 1
    line = one_error_line(capsys)
    assert "uhmm.uncertainty.1.variance_conv.bias" in line and "i1_conv" in line


def test_an_extra_tensor_is_named(tmp_path, capsys):
    state = released_state() | {"crosstransformer.extra.weight": torch.zeros(3)}
    assert _run(tmp_path, save_state(tmp_path / "extra.pth", state))[0] == 1
    assert "'crosstransformer.extra.weight' has no place in the released B2-3Dnet" in one_error_line(capsys)


def test_a_shape_that_does_not_fit_the_preset_is_named(tmp_path, capsys):
    source, out = write_released_weights(tmp_path), tmp_path / "out.safetensors"
    # The fixture's widths without the overrides: the first misfit is the image stem.
    assert (
        cli(["import", "--from", "b23dnet", str(source), "--preset", "paper-7scenes", "--out", str(out)]) == 1
    )
    line = one_error_line(capsys)
    assert "img_backbone.encoder1.conv.weight" in line and "(16, 1, 7, 7)" in line and not out.exists()


def test_the_wrong_preset_is_said(tmp_path, capsys):
    # The 7-Scenes folder builds no p_layer; the RGB-D V2 folder always does.
    assert _run(tmp_path, write_released_weights(tmp_path), preset="paper-rgbdv2")[0] == 1
    assert "lacks p_layer" in (line := one_error_line(capsys)) and "use --preset paper-7scenes" in line
    state = released_state() | {"p_layer.weight": torch.zeros(64, 64, 1), "p_layer.bias": torch.zeros(64)}
    assert _run(tmp_path, save_state(tmp_path / "released.pth", state))[0] == 1
    assert "holds p_layer" in (line := one_error_line(capsys)) and "use --preset paper-rgbdv2" in line
    named = write_released_weights(tmp_path, "b23d-7scenes.pth")
    assert _run(tmp_path, named, preset="paper-rgbdv2")[0] == 1
    assert "trained on 7scenes" in one_error_line(capsys)


def test_another_ablation_is_refused(tmp_path, capsys):
    assert _run(tmp_path, write_released_weights(tmp_path), "--ablation", "M1")[0] == 1
    assert "full only" in one_error_line(capsys)


# ----------------------------------------------------------------------------- load_checkpoint on the .pth


def test_load_checkpoint_takes_a_full_width_released_file_directly(tmp_path, capsys):
    shapes = released_shapes("paper-7scenes")
    generator = torch.Generator().manual_seed(0)
    state = {name: torch.zeros(shape) for name, shape in shapes.items()}
    state["crosstransformer.out_proj.weight"] = torch.randn(
        shapes["crosstransformer.out_proj.weight"], generator=generator
    )
    source = save_state(tmp_path / "b23d-7scenes.pth", state)
    del state
    checkpoint = load_checkpoint(source)
    assert (checkpoint.config.name, checkpoint.config.variant) == ("paper-7scenes", "released")
    assert (
        "B2-3Dnet checkpoint, converted in memory to paper-7scenes full, variant released"
        in capsys.readouterr().err
    )
    check_weights_fit(checkpoint)
    weight = checkpoint.model_state["uhmm.interaction.out_proj.weight"]
    assert torch.equal(weight, torch.randn(weight.shape, generator=torch.Generator().manual_seed(0)))


def test_load_checkpoint_recognises_the_fixture_file_and_names_its_misfit(tmp_path):
    with pytest.raises(
        ReferenceImportError, match=r"img_backbone.encoder1.conv.weight' has shape \(16, 1, 7, 7\)"
    ):
        load_checkpoint(write_released_weights(tmp_path, "b23d-7scenes.pth"))
    with pytest.raises(ReferenceImportError, match="its tensors say 7scenes"):
        load_checkpoint(write_released_weights(tmp_path, "b23d-rgbdv2.pth"))
