"""b23d import --from 2d3dmatr: strict mapping at the reference widths, the CLI, every bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from b23d.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint
from b23d.checkpoint_format import export_compact
from b23d.cli import main as cli
from b23d.config import get_config
from b23d.model.b23dnet import B23DNet
from b23d.reference_import import ReferenceImportError, convert_state, dataset_of, import_reference, our_name
from tests.support.bad_checkpoints import (
    GOLDEN_OVERRIDES,
    code_running_pickle,
    one_error_line,
    run_import,
    save_state,
    truncated_copy,
)
from tests.support.reference_fixture import ROOT, golden_config, load_reference_weights


def fabricated_reference_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """A full-width 2D3D-MATR state dict with random values, from the shape list of the public model."""
    shapes = json.loads((ROOT / "2d3dmatr-state-dict.json").read_text())["tensors"]
    generator = torch.Generator().manual_seed(seed)
    return {t["name"]: torch.randn(t["shape"], generator=generator) for t in shapes}


@pytest.mark.parametrize("preset", ["paper-7scenes", "paper-rgbdv2"])
def test_full_width_reference_state_dict_maps_strictly(preset):
    reference = fabricated_reference_state()
    config = get_config(preset, "BL")
    state = convert_state(reference, config, "fabricated.pth")
    model = B23DNet(config)
    model.load_state_dict(state, strict=True)
    own = model.state_dict()
    assert len(reference) == 389 and len(own) == 389  # matched 389, extra 0, missing 0
    for name, tensor in reference.items():
        assert torch.equal(own[our_name(name)], tensor), name
        assert own[our_name(name)].dtype == torch.float32


def test_other_ablations_take_the_bl_weights_and_keep_their_own_modules_initialised():
    reference = load_reference_weights()
    full = golden_config(ablation="full")
    state = convert_state(reference, full, "weights.pth", seed=3)
    for name, tensor in reference.items():
        assert torch.equal(state[our_name(name)], tensor)
    torch.manual_seed(3)
    fresh = B23DNet(full).state_dict()
    added = [name for name in state if name not in {our_name(n) for n in reference}]
    assert added and any(name.startswith("uhmm.interaction") for name in added)
    assert any(name.startswith("amam") for name in added)
    for name in added:
        assert torch.equal(state[name], fresh[name]), name


def test_cli_import_then_every_loader_runs_the_imported_bl(tmp_path, capsys):
    out = tmp_path / "golden.safetensors"
    args = ["import", "--from", "2d3dmatr", str(ROOT / "weights.pth"), "--preset", "paper-rgbdv2"]
    args += ["--out", str(out)] + [f"--override={o}" for o in GOLDEN_OVERRIDES]
    assert cli(args) == 0
    assert "389 tensors" in capsys.readouterr().out
    checkpoint = load_checkpoint(out)
    assert checkpoint.config.ablation == "BL" and checkpoint.config.image_backbone.base_channels == 16
    assert all(t.dtype == torch.float32 for t in checkpoint.model_state.values())
    model, _ = model_from_checkpoint(out)
    reference = load_reference_weights()
    own = model.state_dict()
    assert all(torch.equal(own[our_name(name)], tensor) for name, tensor in reference.items())


def test_dataset_of_reads_the_authors_file_names():
    assert dataset_of("2d3dmatr-7scenes.pth") == "7scenes"
    assert dataset_of("/x/2d3dmatr-rgbdv2.pth") == "rgbdv2"
    assert dataset_of("weights.pth") is None


# ----------------------------------------------------------------------------- bad input


def _run(tmp_path: Path, source: Path, *extra: str, preset: str = "paper-rgbdv2") -> tuple[int, Path]:
    return run_import(tmp_path, "2d3dmatr", source, *extra, preset=preset)


def test_a_pth_of_another_model_is_refused(tmp_path, capsys):
    source = save_state(tmp_path / "resnet.pth", {"fc.weight": torch.zeros(2, 2)})
    assert _run(tmp_path, source)[0] == 1
    line = one_error_line(capsys)
    assert "not a 2D3D-MATR checkpoint" in line and "resnet.pth" in line


def test_a_truncated_file_is_refused(tmp_path, capsys):
    assert _run(tmp_path, truncated_copy((ROOT / "weights.pth").read_bytes(), tmp_path))[0] == 1
    line = one_error_line(capsys)
    assert "truncated.pth" in line and "not a readable PyTorch checkpoint" in line


def test_a_pickle_that_runs_code_is_refused_without_running_it(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _run(tmp_path, code_running_pickle(tmp_path))[0] == 1
    assert "refused" in (line := one_error_line(capsys)) and "weights_only=False" not in line
    assert not (tmp_path / "ran-code").exists()


def test_a_missing_tensor_is_named(tmp_path, capsys):
    state = load_reference_weights()
    del state["transformer.out_proj.weight"]
    assert _run(tmp_path, save_state(tmp_path / "missing.pth", state))[0] == 1
    assert "transformer.out_proj.weight" in one_error_line(capsys)


def test_an_extra_tensor_is_named(tmp_path, capsys):
    state = load_reference_weights() | {"img_backbone.extra.weight": torch.zeros(3)}
    assert _run(tmp_path, save_state(tmp_path / "extra.pth", state))[0] == 1
    assert "'img_backbone.extra.weight' has no place" in one_error_line(capsys)


def test_a_shape_that_does_not_fit_the_preset_is_named(tmp_path, capsys):
    source = ROOT / "weights.pth"
    out = tmp_path / "out.safetensors"
    # The golden widths without the overrides: the first misfit is the image stem.
    assert (
        cli(["import", "--from", "2d3dmatr", str(source), "--preset", "paper-rgbdv2", "--out", str(out)]) == 1
    )
    line = one_error_line(capsys)
    assert "img_backbone.encoder1.conv.weight" in line and "(16, 1, 7, 7)" in line and not out.exists()


def test_a_preset_contradicting_the_file_name_is_said(tmp_path, capsys):
    source = tmp_path / "2d3dmatr-7scenes.pth"
    source.write_bytes((ROOT / "weights.pth").read_bytes())
    assert _run(tmp_path, source, preset="paper-rgbdv2")[0] == 1
    assert "trained on 7scenes" in one_error_line(capsys)


def test_every_checkpoint_loader_converts_a_named_reference_file_in_memory(tmp_path, capsys):
    source = save_state(tmp_path / "2d3dmatr-7scenes.pth", fabricated_reference_state())
    model, checkpoint = model_from_checkpoint(source)
    assert checkpoint.config.name == "paper-7scenes" and checkpoint.config.ablation == "BL"
    assert "2D3D-MATR checkpoint, converted in memory to paper-7scenes BL" in capsys.readouterr().err
    weight = model.state_dict()["transformer.out_proj.weight"]
    assert torch.equal(weight, fabricated_reference_state()["transformer.out_proj.weight"])


def test_load_checkpoint_refuses_a_reference_file_without_a_data_set_in_its_name(tmp_path):
    with pytest.raises(ReferenceImportError, match="does not say its data set"):
        load_checkpoint(ROOT / "weights.pth")


def test_import_reference_refuses_a_directory(tmp_path):
    with pytest.raises(CheckpointError, match="is a directory"):
        import_reference(tmp_path, "paper-rgbdv2")


def test_a_file_lacking_one_signature_tensor_names_that_tensor(tmp_path, capsys):
    # Its first tensor is the first signature tensor; the message must name the one that is missing.
    state = load_reference_weights()
    del state["pcd_backbone.encoder1_1.conv.kernel_points"]
    state = {"img_backbone.encoder1.conv.weight": state.pop("img_backbone.encoder1.conv.weight"), **state}
    assert _run(tmp_path, save_state(tmp_path / "bomb-7scenes.pth", state), preset="paper-7scenes")[0] == 1
    line = one_error_line(capsys)
    assert "lacks 'pcd_backbone.encoder1_1.conv.kernel_points'" in line and "first tensor" not in line


def test_non_finite_weights_are_refused_on_import_and_on_load(tmp_path, capsys):
    state = load_reference_weights()
    state["transformer.out_proj.weight"][0, 0] = float("nan")
    code, out = _run(tmp_path, save_state(tmp_path / "nan-rgbdv2.pth", state))
    assert code == 1 and not out.exists()
    assert "tensor 'transformer.out_proj.weight' holds 1 NaN or infinite values" in one_error_line(capsys)
    code, good = _run(tmp_path, ROOT / "weights.pth")
    assert code == 0
    imported = load_checkpoint(good)
    state = dict(imported.model_state)
    name = next(n for n, t in state.items() if t.is_floating_point())
    state[name] = state[name].clone().fill_(float("inf"))
    compact = export_compact(tmp_path / "inf.safetensors", config=imported.config, model_state=state, step=0)
    with pytest.raises(CheckpointError, match=rf"inf\.safetensors: tensor '{re.escape(name)}' holds"):
        load_checkpoint(compact)  # every loader (eval, the viewers) refuses it too
