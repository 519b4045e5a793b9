"""Training: resume after a kill reproduces the uninterrupted losses, DDP on 2 CPU processes, bad steps."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from b23d import cli
from b23d.checkpoint import CheckpointError, load_checkpoint
from b23d.checkpoint_format import export_compact
from b23d.run_folder import checkpoint_files, latest_checkpoint
from b23d.train import OptimConfig, TrainConfig, Trainer, TrainingError, run
from tests.conftest import TINY_MODEL_OVERRIDES

REPO = Path(__file__).resolve().parents[1]
KILL_AT_STEP = 3


class _KillAfterStep:
    """A training callback that SIGKILLs its own process right after step KILL_AT_STEP: a crash."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir

    def on_step(self, trainer, record, output, sample) -> None:
        if trainer.step == KILL_AT_STEP:
            os.kill(os.getpid(), signal.SIGKILL)


def kill_after_step(run_dir: Path) -> _KillAfterStep:
    return _KillAfterStep(run_dir)


def _cli(data: Path, out: Path, *extra: str) -> list[str]:
    overrides = [f"--override={key}={json.dumps(value)}" for key, value in TINY_MODEL_OVERRIDES.items()]
    return [
        "train", "--preset", "synth-small", "--data", str(data), "--out", str(out),
        "--max-steps", "4", "--checkpoint-every", "2", "--seed", "5", "--no-progress", *overrides, *extra,
    ]  # fmt: skip


def _losses(run_dir: Path) -> dict[int, float]:
    """Loss per step; a step logged twice (done, not checkpointed, redone after resume) keeps the last."""
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in records}


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


@pytest.mark.slow
def test_resume_after_a_kill_reproduces_the_uninterrupted_run(tiny_prepared, tmp_path):
    reference, crashed = tmp_path / "reference", tmp_path / "crashed"
    command = [sys.executable, "-m", "b23d.cli"]
    done = subprocess.run(
        command + _cli(tiny_prepared, reference), env=_env(), capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]

    killed = subprocess.run(
        command + _cli(tiny_prepared, crashed, "--callback", "tests.test_train:kill_after_step"),
        env=_env(), capture_output=True, text=True,
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL
    assert latest_checkpoint(crashed).name == "step-0000002.pt"  # the kill came after step 3
    assert not list((crashed / "checkpoints").glob("*.tmp"))

    resumed = subprocess.run(
        command + _cli(tiny_prepared, crashed, "--resume"), env=_env(), capture_output=True, text=True
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resumed from" in resumed.stdout

    expected, got = _losses(reference), _losses(crashed)
    assert sorted(got) == [1, 2, 3, 4]
    for step in expected:
        assert got[step] == pytest.approx(expected[step], rel=1e-5, abs=1e-6), step
    final = load_checkpoint(latest_checkpoint(crashed))
    assert final.step == 4
    reference_state = load_checkpoint(latest_checkpoint(reference)).model_state
    for name, tensor in final.model_state.items():
        torch.testing.assert_close(tensor, reference_state[name], rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.slow
def test_torchrun_two_cpu_processes(tiny_prepared, tmp_path):
    out = tmp_path / "ddp"
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    done = subprocess.run(
        torchrun + ["-m", "b23d.cli"] + _cli(tiny_prepared, out), env=_env(), capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4]  # rank 0 alone logs
    assert all(r["world_size"] == 2 for r in records)
    checkpoint = load_checkpoint(latest_checkpoint(out))
    assert checkpoint.step == 4
    assert sorted(checkpoint.extra["rng"]) == ["0", "1"]  # both ranks' RNG streams, for resuming


def _config(data: Path, out: Path, **kwargs) -> TrainConfig:
    return TrainConfig(
        preset="synth-small", data=data, out=out, seed=1, progress=False,
        model_overrides=dict(TINY_MODEL_OVERRIDES), **kwargs,
    )  # fmt: skip


def test_non_finite_losses_are_skipped_and_counted_then_stop_training(tiny_prepared, tmp_path):
    calls = {"n": 0}

    def poison(trainer: Trainer) -> None:
        criterion = trainer.criterion

        def forward(output, sample):
            terms = criterion.forward(output, sample)
            calls["n"] += 1
            if calls["n"] == 2 or calls["n"] >= 4:  # one bad step, then a persistent failure
                terms.total = terms.total * float("nan")
            return terms

        trainer.criterion = forward

    out = tmp_path / "nan"
    with (
        pytest.warns(UserWarning, match="non-finite loss"),
        pytest.raises(TrainingError, match="consecutive"),
    ):
        run(_config(tiny_prepared, out, max_steps=50, checkpoint_every=1, max_bad_steps=3), on_trainer=poison)
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2]
    assert records[-1]["bad_steps"] == 1
    assert load_checkpoint(latest_checkpoint(out)).step == 2  # the last good checkpoint is intact


def test_missing_metadata_is_a_clear_error(tmp_path):
    with pytest.raises((ValueError, FileNotFoundError), match="metadata"):
        Trainer(_config(tmp_path, tmp_path / "run", max_steps=1))


def test_resume_refuses_a_checkpoint_of_another_ablation(tiny_prepared, tmp_path):
    out = tmp_path / "run"
    run(_config(tiny_prepared, out, max_steps=1))
    with pytest.raises(ValueError, match="ablation"):
        Trainer(_config(tiny_prepared, out, max_steps=2, resume=True, ablation="BL"))


def test_init_from_continues_another_runs_checkpoint_under_another_loss(tiny_prepared, tmp_path):
    source = tmp_path / "source"
    start = run(_config(tiny_prepared, source, max_steps=2))
    out = tmp_path / "patch"
    overrides = {**TINY_MODEL_OVERRIDES, "loss__fine_patch_weight": 1.0}
    config = _config(tiny_prepared, out, max_steps=3, init_from=start, resume=True)
    final = run(replace(config, model_overrides=overrides))
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [3]  # the step count goes on from the source's
    assert records[0]["fine_patch"] > 0
    checkpoint = load_checkpoint(final)
    assert checkpoint.step == 3 and checkpoint.config.loss.fine_patch_weight == 1.0
    # Rerunning the same command resumes this run's own checkpoint rather than the source.
    again = Trainer(replace(config, model_overrides=overrides, max_steps=4))
    assert again.step == 3
    other = _config(tiny_prepared, tmp_path / "other", init_from=start)
    with pytest.raises(CheckpointError, match=r"only loss fields.*matching.fine_topk"):
        Trainer(replace(other, model_overrides={**TINY_MODEL_OVERRIDES, "matching__fine_topk": 7}))
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        Trainer(_config(tiny_prepared, tmp_path / "missing", init_from=tmp_path / "nope.pt"))


def test_time_limit_stops_with_a_final_checkpoint(tiny_prepared, tmp_path):
    out = tmp_path / "timed"
    final = run(_config(tiny_prepared, out, max_steps=50, checkpoint_every=100, time_limit_minutes=0.0))
    assert final is not None and load_checkpoint(final).step == 1  # the budget is checked after each step


# ---------------------------------------------------------------- run folders that stay truthful


def _steps(run_dir: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_resume_cuts_metrics_back_to_the_resumed_step(tiny_prepared, tmp_path):
    out = tmp_path / "run"
    run(_config(tiny_prepared, out, max_steps=3, checkpoint_every=2))
    (out / "checkpoints" / "step-0000003.pt").unlink()  # as if killed after step 3, before its checkpoint
    with open(out / "metrics.jsonl", "a") as handle:
        handle.write('{"step": 4, "lo')  # and mid-write
    run(_config(tiny_prepared, out, max_steps=4, checkpoint_every=2, resume=True))
    assert _steps(out) == [1, 2, 3, 4]  # step 3 redone once, not logged twice; the cut line gone


def test_resume_with_other_settings_is_refused_and_config_json_kept(tiny_prepared, tmp_path):
    out = tmp_path / "run"
    run(_config(tiny_prepared, out, max_steps=1))
    before = (out / "config.json").read_text()
    changed = replace(
        _config(tiny_prepared, out, max_steps=2, resume=True),
        seed=7,
        optim=replace(OptimConfig(), lr=0.5),
    )
    with pytest.raises(CheckpointError, match=r"--resume: .*seed 1 -> 7, lr 0\.0001 -> 0\.5") as error:
        Trainer(changed)
    assert "\n" not in str(error.value)
    assert (out / "config.json").read_text() == before
    # Changing what may change (the step budget) resumes.
    assert Trainer(_config(tiny_prepared, out, max_steps=5, resume=True)).step == 1


def test_a_fresh_start_into_a_run_with_checkpoints_is_refused(tiny_prepared, tmp_path):
    out = tmp_path / "run"
    run(_config(tiny_prepared, out, max_steps=1))
    with pytest.raises(CheckpointError, match=r"already holds checkpoints \(newest step-0000001\.pt\)"):
        Trainer(_config(tiny_prepared, out, max_steps=2))


def test_keep_last_prunes_to_the_newest_and_every_kth(tiny_prepared, tmp_path):
    out = tmp_path / "run"
    run(_config(tiny_prepared, out, max_steps=5, checkpoint_every=1, keep_last=2, keep_every=2))
    assert [step for step, _ in checkpoint_files(out)] == [2, 4, 5]
    assert not list((out / "checkpoints").glob("*.tmp"))


def test_keep_every_alone_is_a_clear_error(tmp_path, capsys):
    argv = _cli(tmp_path, tmp_path / "run", "--keep-every", "3")
    assert cli.main(argv) == 1
    assert "--keep-every needs --keep-last" in capsys.readouterr().err


def test_init_from_a_compact_export_takes_weights_and_step_with_a_fresh_optimiser(tiny_prepared, tmp_path):
    source = run(_config(tiny_prepared, tmp_path / "source", max_steps=2))
    checkpoint = load_checkpoint(source)
    compact = export_compact(
        tmp_path / "model.safetensors", config=checkpoint.config, model_state=checkpoint.model_state, step=2
    )
    out = tmp_path / "new"
    trainer = Trainer(_config(tiny_prepared, out, max_steps=3, init_from=compact))
    assert trainer.step == 2 and trainer.start_step == 2  # the curve goes on from the export's step
    assert not trainer.optimizer.state  # fresh Adam moments
    state = trainer.model.state_dict()
    for name, tensor in checkpoint.model_state.items():  # float16 export -> float32 weights, same values
        assert torch.allclose(state[name].float(), tensor.float(), atol=1e-3, rtol=1e-3), name
    final = trainer.fit()
    saved = load_checkpoint(final)
    assert saved.step == 3 and saved.extra["start_step"] == 2
    # A resumed run keeps counting its warm-up from where this run started.
    again = Trainer(_config(tiny_prepared, out, max_steps=4, init_from=compact, resume=True))
    assert (again.step, again.start_step) == (3, 2)


def test_warmup_ramps_the_learning_rate_linearly_then_holds(tiny_prepared, tmp_path):
    optim = OptimConfig(lr=1e-3, lr_decay=1.0, warmup_steps=4)
    trainer = Trainer(_config(tiny_prepared, tmp_path / "warm", max_steps=6, optim=optim))
    rates = []

    class Recorder:
        def on_step(self, trainer, record, output, sample) -> None:
            rates.append(trainer.optimizer.param_groups[0]["lr"])

    trainer.callbacks.append(Recorder())
    trainer.fit()
    assert rates == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3])


def test_fine_lr_scale_trains_the_fine_heads_at_k_times_the_schedule(tiny_prepared, tmp_path):
    optim = OptimConfig(lr=1e-3, lr_decay=1.0, warmup_steps=2, fine_lr_scale=5.0)
    out = tmp_path / "fine-lr"
    trainer = Trainer(_config(tiny_prepared, out, max_steps=3, optim=optim, checkpoint_every=3))
    rest, heads = trainer.optimizer.param_groups
    head_ids = {id(p) for p in trainer.model.fine_head_parameters()}
    assert {id(p) for p in heads["params"]} == head_ids and not head_ids & {id(p) for p in rest["params"]}
    rates = []

    class Recorder:
        def on_step(self, trainer, record, output, sample) -> None:
            rates.append(tuple(group["lr"] for group in trainer.optimizer.param_groups))

    trainer.callbacks.append(Recorder())
    trainer.fit()
    assert rates == [pytest.approx(r) for r in ((5e-4, 2.5e-3), (1e-3, 5e-3), (1e-3, 5e-3))]
    logged = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(r["lr"], r["lr_fine"]) for r in logged] == rates
    # The optimiser's groups are part of a run: resuming with another scale is refused in one line.
    with pytest.raises(CheckpointError, match="fine_lr_scale 5.0 -> 1.0"):
        Trainer(_config(tiny_prepared, out, max_steps=4, resume=True))
    # and a training checkpoint whose groups differ cannot seed this run's optimiser.
    checkpoint = latest_checkpoint(out)
    with pytest.raises(CheckpointError, match="parameter group"):
        Trainer(_config(tiny_prepared, tmp_path / "other", max_steps=4, init_from=checkpoint))


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [("--lr", "0", "--lr must be positive"), ("--warmup", "-1", "--warmup must be non-negative"),
     ("--lr-decay", "-0.5", "--lr-decay must be non-negative"), ("--grad-clip", "-1", "--grad-clip must be"),
     ("--fine-lr-scale", "0", "--fine-lr-scale must be positive")],
)  # fmt: skip
def test_bad_optimiser_flags_are_one_line(tmp_path, capsys, flag, value, message):
    assert cli.main(_cli(tmp_path, tmp_path / "run", flag, value)) != 0
    error = capsys.readouterr().err.strip()
    assert message in error and "\n" not in error


def test_a_checkpoint_write_cut_off_by_a_kill_is_removed_at_the_next_start(tiny_prepared, tmp_path, capsys):
    out = tmp_path / "run"
    run(_config(tiny_prepared, out, max_steps=1))
    leftover = out / "checkpoints" / ".step-0000002.pt.k3j9x1.tmp"  # atomic_write's name, killed mid-save
    leftover.write_bytes(b"half a checkpoint")
    unrelated = out / "checkpoints" / ".notes.tmp"
    unrelated.write_text("not ours")
    run(_config(tiny_prepared, out, max_steps=2, resume=True))
    assert not leftover.exists() and unrelated.exists()
    assert f"removed {leftover}: a checkpoint write that was cut off" in capsys.readouterr().out


def test_stray_files_in_checkpoints_are_ignored_by_name(tiny_prepared, tmp_path, capsys):
    out = tmp_path / "run"
    run(_config(tiny_prepared, out, max_steps=1))
    (out / "checkpoints" / "step-abc.pt").write_bytes(b"not mine")
    (out / "checkpoints" / "step-0000009.pt.bak").write_bytes(b"a backup")
    (out / "checkpoints" / "step-0000099.pt").mkdir()  # a folder is not a checkpoint either
    assert latest_checkpoint(out).name == "step-0000001.pt"
    run(_config(tiny_prepared, out, max_steps=2, resume=True))
    printed = capsys.readouterr().out
    assert "resumed from" in printed and "ignored" in printed and "step-abc.pt" in printed
    assert latest_checkpoint(out).name == "step-0000002.pt"


def test_a_full_disk_during_training_is_one_line(tiny_prepared, tmp_path, capsys):
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)]).returncode != 0:
        pytest.skip("mounting a tmpfs needs root (test_checkpoint injects ENOSPC without it)")
    try:
        assert cli.main(_cli(tiny_prepared, mount / "run")) == 1
        error = capsys.readouterr().err.strip()
        assert "\n" not in error and "No space left on device" in error
        assert not list((mount / "run").rglob("*.tmp"))
    finally:
        subprocess.run(["umount", str(mount)], check=True)
