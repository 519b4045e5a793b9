"""Checkpoints: atomic writes, loading that never runs code, clear errors for corrupt or foreign files,
and configs checked against their tensors and the limits before anything is built."""

import errno
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from b23d.checkpoint import (
    CheckpointError,
    check_compatible,
    check_weights_fit,
    load_checkpoint,
    load_model_state,
    model_from_checkpoint,
)
from b23d.checkpoint_format import export_compact, save_checkpoint
from b23d.config import get_config, to_dict
from b23d.model.b23dnet import B23DNet
from tests.conftest import TINY_MODEL_OVERRIDES

REPO = Path(__file__).resolve().parents[1]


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
    with pytest.raises(CheckpointError, match="evil.pt") as error:
        load_checkpoint(path)
    assert not marker.exists()
    message = str(error.value)
    assert "holds more than tensors" in message and "system" in message and "\n" not in message
    assert "weights_only" not in message and "False" not in message  # never advise the unsafe load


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


# ---------------------------------------------------------------- foreign and corrupt files


def test_random_bytes_and_a_folder_named_pt_are_called_what_they_are(tmp_path):
    (tmp_path / "noise.pt").write_bytes(os.urandom(300).replace(b"\x80", b"\x00").replace(b"PK", b"pk"))
    with pytest.raises(CheckpointError, match=r"noise\.pt: not a PyTorch checkpoint"):
        load_checkpoint(tmp_path / "noise.pt")
    (tmp_path / "folder.pt").mkdir()
    with pytest.raises(CheckpointError, match=r"folder\.pt: is a folder, not a checkpoint file"):
        load_checkpoint(tmp_path / "folder.pt")


def _tiny_model_export(tmp_path, name="m.safetensors", **meta_changes) -> tuple[Path, dict]:
    config = get_config("synth-small", **TINY_MODEL_OVERRIDES)
    path = export_compact(tmp_path / name, config=config, model_state=B23DNet(config).state_dict(), step=3)
    return path, to_dict(config)


def _rewrite_metadata(path: Path, **changes) -> None:
    """Rewrite a safetensors file's metadata (what a hostile user can do to good weights)."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as handle:
        meta = {**handle.metadata(), **changes}
        tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    save_file(tensors, str(path), metadata=meta)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        (("image_size",), [9600, 12800], r"config field image_size = 9600 is outside \[0, 2048 pixels"),
        (("transformer", "hidden"), 40000, r"config field transformer.hidden = 40000 is outside"),
        (("point_backbone", "max_points"), 10**9, r"config field point_backbone.max_points = 1000000000"),
        (("point_backbone", "widths"), [64] * 100, r"point_backbone.widths has 100 entries"),
        (("loss", "coarse_weight"), float("nan"), r"config field loss.coarse_weight is nan"),
        (("pose", "iterations"), -5, r"config field pose.iterations = -5 is outside"),
    ],
)
def test_a_config_beyond_the_limits_is_refused_in_one_line(tmp_path, field, value, message):
    path, config = _tiny_model_export(tmp_path)
    section = config
    for key in field[:-1]:
        section = section[key]
    section[field[-1]] = value
    _rewrite_metadata(path, config=json.dumps(config))
    with pytest.raises(CheckpointError, match=message) as error:
        model_from_checkpoint(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_weights_of_another_preset_are_named_in_one_line_before_building(tmp_path):
    path, _ = _tiny_model_export(tmp_path)
    _rewrite_metadata(path, config=json.dumps(to_dict(get_config("paper-7scenes"))))
    with pytest.raises(CheckpointError) as error:
        model_from_checkpoint(path)
    message = str(error.value)
    assert "\n" not in message and "weights do not fit its config" in message
    assert "tensors differ in shape (e.g." in message


def test_the_weights_check_needs_no_memory_for_a_huge_config(tmp_path):
    """A config within the limits but far wider than its tensors: the shape check builds the model with
    the meta device, so the process does not grow by the gigabytes a real build would take."""
    path, config = _tiny_model_export(tmp_path)
    config["point_backbone"]["widths"] = [4096] * 4
    config["point_backbone"]["init_channels"] = 4096
    _rewrite_metadata(path, config=json.dumps(config))
    script = f"""
import resource, sys
from b23d.checkpoint import CheckpointError, load_checkpoint, check_weights_fit
checkpoint = load_checkpoint({str(path)!r})
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    check_weights_fit(checkpoint)
except CheckpointError as error:
    print(str(error))
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
"""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    message, grown_mb = done.stdout.strip().splitlines()
    assert "differ in shape" in message and "point_backbone" in message
    # A real build would allocate > 10 GB (several 4096 x 4096 x 15 KPConv kernels).
    assert int(grown_mb) < 300, grown_mb


def test_good_weights_pass_the_check_and_load(tmp_path):
    path, _ = _tiny_model_export(tmp_path)
    check_weights_fit(load_checkpoint(path))
    model, checkpoint = model_from_checkpoint(path)
    assert checkpoint.step == 3 and checkpoint.is_compact and not model.training


@pytest.mark.parametrize("step", ["abc", "-3", "1.5"])
def test_a_bad_step_in_the_metadata_is_one_line(tmp_path, step):
    path, _ = _tiny_model_export(tmp_path)
    _rewrite_metadata(path, step=step)
    with pytest.raises(CheckpointError, match=r"m\.safetensors: step '.*' is not"):
        load_checkpoint(path)


# ---------------------------------------------------------------- writing


def test_export_compact_honours_the_umask(tmp_path):
    umask = os.umask(0o022)
    try:
        path = export_compact(
            tmp_path / "c.safetensors", config=get_config("synth-small"), model_state=_tiny_state(), step=1
        )
        checkpoint = save_checkpoint(
            tmp_path / "c.pt", config=get_config("synth-small"), model_state=_tiny_state(), step=1
        )
    finally:
        os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o644
    assert checkpoint.stat().st_mode & 0o777 == 0o644


def _full_disk(tmp_path) -> Path:
    """A 1 MiB tmpfs (root only); skipped elsewhere, where the injected ENOSPC test below still runs."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    return mount


def test_a_full_disk_is_one_line_and_leaves_earlier_checkpoints(tmp_path):
    mount = _full_disk(tmp_path)
    try:
        config = get_config("synth-small")
        first = save_checkpoint(mount / "step-1.pt", config=config, model_state=_tiny_state(), step=1)
        with pytest.raises(OSError, match=r"step-2\.pt: checkpoint not written \(No space left") as error:
            save_checkpoint(mount / "step-2.pt", config=config, model_state={"w": torch.zeros(10**6)}, step=2)
        assert error.value.errno == errno.ENOSPC and "\n" not in str(error.value)
        assert sorted(p.name for p in mount.iterdir()) == ["step-1.pt"]  # no temp file left
        assert load_checkpoint(first).step == 1
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def test_a_write_error_is_one_line_and_removes_the_temp_file(tmp_path, monkeypatch):
    """The same without root: the OS error is injected into the file the checkpoint is written to."""
    import io

    real_write = io.BufferedWriter.write
    written = {"bytes": 0}

    class Failing(io.BufferedWriter):
        def write(self, data):
            written["bytes"] += len(data)
            if written["bytes"] > 4096:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_write(self, data)

    config = get_config("synth-small")
    first = save_checkpoint(tmp_path / "step-1.pt", config=config, model_state=_tiny_state(), step=1)
    real_open = open

    def failing_open(file, mode="r", *args, **kwargs):
        handle = real_open(file, mode, *args, **kwargs)
        if "w" in mode and "b" in mode and str(file).endswith(".tmp"):
            handle.close()
            return Failing(real_open(file, "wb", buffering=0))
        return handle

    monkeypatch.setattr("builtins.open", failing_open)
    with pytest.raises(OSError, match=r"step-2\.pt: checkpoint not written \(No space left"):
        save_checkpoint(tmp_path / "step-2.pt", config=config, model_state={"w": torch.zeros(10**5)}, step=2)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step-1.pt"]
    assert load_checkpoint(first).step == 1


def test_overrides_are_held_to_the_same_limits(tmp_path):
    path, _ = _tiny_model_export(tmp_path)
    model, checkpoint = model_from_checkpoint(path, overrides={"matching__fine_topk": 2})
    assert checkpoint.config.matching.fine_topk == 2
    with pytest.raises(CheckpointError, match=r"--override: config field matching.fine_topk = 5000000"):
        model_from_checkpoint(path, overrides={"matching__fine_topk": 5_000_000})


@pytest.mark.parametrize("preset", ["synth-small", "paper-7scenes"])
def test_the_meta_device_shape_check_matches_a_real_model_without_loading_dynamo(preset: str) -> None:
    """The shape check behind every load builds the model on the meta device; random initialisation there
    is skipped, since torch's meta ``normal_`` imports torch._dynamo (~6 s at each program start)."""
    code = (
        "import sys, json; from b23d.checkpoint import expected_state_shapes;"
        "from b23d.config import get_config;"
        f"shapes = expected_state_shapes(get_config({preset!r}));"
        "print(json.dumps({'dynamo': 'torch._dynamo' in sys.modules, 'shapes': shapes}))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
    )
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["dynamo"] is False
    real = {name: list(t.shape) for name, t in B23DNet(get_config(preset)).state_dict().items()}
    assert result["shapes"] == real
