"""Checkpoints: atomic writes, loading that never runs code, clear errors for corrupt or foreign files."""

import os
import pickle

import pytest
import torch

from b23d.checkpoint import (
    CheckpointError,
    check_compatible,
    export_compact,
    load_checkpoint,
    load_model_state,
    save_checkpoint,
)
from b23d.config import get_config


def _tiny_state() -> dict[str, torch.Tensor]:
    return {"layer.weight": torch.randn(4, 3), "layer.bias": torch.zeros(4), "count": torch.tensor(3)}


def test_round_trip_keeps_config_state_and_extra(tmp_path):
    config = get_config("synth-small", "BL")
    state = _tiny_state()
    path = save_checkpoint(tmp_path / "a.pt", config=config, model_state=state, step=7, epoch=1, note="x")
    loaded = load_checkpoint(path)
    assert loaded.config == config
    assert loaded.step == 7 and loaded.extra["epoch"] == 1 and loaded.extra["note"] == "x"
    for name, tensor in state.items():
        assert torch.equal(loaded.model_state[name], tensor)


def test_compact_export_is_half_precision_and_loads_back(tmp_path):
    config = get_config("synth-small")
    model = torch.nn.Linear(3, 4)
    path = export_compact(tmp_path / "m.safetensors", config=config, model_state=model.state_dict(), step=5)
    loaded = load_checkpoint(path)
    assert loaded.config == config and loaded.step == 5
    assert loaded.model_state["weight"].dtype == torch.float16
    fresh = torch.nn.Linear(3, 4)
    load_model_state(fresh, loaded)
    assert fresh.weight.dtype == torch.float32
    torch.testing.assert_close(fresh.weight, model.weight, atol=1e-3, rtol=1e-3)


class _Exploit:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_runs_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    exploit = _Exploit()
    exploit.marker = marker
    path = tmp_path / "evil.pt"
    torch.save({"model": {}, "config": {}, "payload": exploit}, path)
    with pytest.raises(CheckpointError, match="evil.pt"):
        load_checkpoint(path)
    assert not marker.exists()


@pytest.mark.parametrize("content", [b"", b"not a checkpoint at all", pickle.dumps([1, 2, 3])])
def test_corrupt_files_give_one_clear_error(tmp_path, content):
    path = tmp_path / "broken.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match="broken.pt") as error:
        load_checkpoint(path)
    assert "\n" not in str(error.value)


def test_truncated_checkpoint_is_reported(tmp_path):
    path = save_checkpoint(
        tmp_path / "t.pt", config=get_config("synth-small"), model_state=_tiny_state(), step=1
    )
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="t.pt"):
        load_checkpoint(path)


def test_missing_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")


def test_incompatible_config_names_what_differs(tmp_path):
    path = save_checkpoint(
        tmp_path / "bl.pt", config=get_config("synth-small", "BL"), model_state=_tiny_state(), step=1
    )
    with pytest.raises(CheckpointError) as error:
        check_compatible(load_checkpoint(path), get_config("synth-small", "full"))
    message = str(error.value)
    assert "bl.pt" in message and "ablation" in message


def test_weights_that_do_not_fit_are_named(tmp_path):
    path = save_checkpoint(
        tmp_path / "w.pt", config=get_config("synth-small"), model_state=_tiny_state(), step=1
    )
    with pytest.raises(CheckpointError, match="missing|unexpected"):
        load_model_state(torch.nn.Linear(2, 2), load_checkpoint(path))
