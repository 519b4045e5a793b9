"""The ``b23d train --callback viz.rerun.train_log:RerunTrainLogger`` recording, from a real (tiny) training
run; the old spec ``viz.train_log:RerunTrainLogger`` still names the same class."""

from __future__ import annotations

import json
import math

import pytest

from b23d.checkpoint import model_from_checkpoint
from b23d.data import PairDataset
from b23d.train import TrainConfig, Trainer
from viz.analysis.gap import pair_indices
from viz.rerun.train_log import RerunTrainLogger, probe_statistics

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")

CALLBACK = "viz.rerun.train_log:RerunTrainLogger"


def _train(data, out, overrides, callbacks=()) -> Trainer:
    config = TrainConfig(
        preset="synth-small",
        data=data,
        out=out,
        max_steps=3,
        checkpoint_every=2,
        device="cpu",
        callbacks=tuple(callbacks),
        progress=False,
        model_overrides=overrides,
    )
    trainer = Trainer(config)
    trainer.fit()
    return trainer


def _records(run_dir) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def overrides(tiny_model_overrides, viz_small_widths):
    return tiny_model_overrides | viz_small_widths


@pytest.fixture(scope="module")
def run(tiny_prepared, overrides, tmp_path_factory):
    out = tmp_path_factory.mktemp("train_log") / "run"
    return _train(tiny_prepared, out, overrides, [CALLBACK])


@pytest.fixture(scope="module")
def rows(run, read_rrd):
    return read_rrd(run.run_dir / "train.rrd")


def _series(rows, entity: str) -> dict[int, float]:
    return {row["step"]: row["Scalars:scalars"][0] for row in rows[entity] if "Scalars:scalars" in row}


def test_recording_is_published_atomically(run):
    names = sorted(p.name for p in run.run_dir.iterdir())
    assert "train.rrd" in names
    assert not [n for n in names if n.endswith(".tmp")]


def test_every_metrics_scalar_is_logged_per_step(run, rows):
    records = _records(run.run_dir)
    assert [r["step"] for r in records] == [1, 2, 3]
    for name in records[0]:
        if name == "step" or isinstance(records[0][name], bool):
            continue
        logged = _series(rows, f"/train/{name}")
        assert logged == pytest.approx({r["step"]: float(r[name]) for r in records}), name


def test_probe_batch_statistics(run, rows, tiny_prepared):
    mmd = _series(rows, "/probe/mmd")
    assert sorted(mmd) == [0, 2, 3]  # start, the checkpoint at step 2, the end
    assert all(math.isfinite(v) and v >= 0 for v in mmd.values())
    for s in range(3):
        assert sorted(_series(rows, f"/probe/variance/s{s}")) == [0, 2, 3]
        assert sorted(_series(rows, f"/probe/entropy/s{s}")) == [0, 2, 3]
    # Recompute the step-3 statistics from the saved final checkpoint on the same probe batch.
    model, _ = model_from_checkpoint(run.run_dir / "checkpoints" / "step-0000003.pt")
    config = model.config
    dataset = PairDataset(
        tiny_prepared, "train", image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    samples = [dataset[i] for i in pair_indices(len(dataset), 2)]
    stats = probe_statistics(model, samples)
    assert mmd[3] == pytest.approx(stats["mmd"], rel=1e-5)
    assert _series(rows, "/probe/variance/s1")[3] == pytest.approx(stats["variance"][1], rel=1e-5)
    assert _series(rows, "/probe/entropy/s0")[3] == pytest.approx(stats["entropy"][0], rel=1e-5, abs=1e-6)
    # The collapse meter of the fine features, at the same steps and equal to the recomputed one.
    for name in ("pixel_pixel", "point_point", "pixel_point", "pixel_point_gt", "gap"):
        logged = _series(rows, f"/probe/collapse/{name}")
        assert sorted(logged) == [0, 2, 3], name
        assert all(-1.0 <= v <= 1.0 for v in logged.values()) or name == "gap"
        assert logged[3] == pytest.approx(stats["collapse"][name], rel=1e-4, abs=1e-5), name


def test_callback_does_not_change_training(run, tiny_prepared, overrides, tmp_path):
    plain = _train(tiny_prepared, tmp_path / "plain", overrides)
    with_callback, without = _records(run.run_dir), _records(plain.run_dir)
    for a, b in zip(with_callback, without, strict=True):
        assert {k: v for k, v in a.items() if k != "step_time"} == {
            k: v for k, v in b.items() if k != "step_time"
        }
    for (name, p), (_, q) in zip(
        run.model.state_dict().items(), plain.model.state_dict().items(), strict=True
    ):
        assert p.equal(q), name


def test_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="every and probe_pairs"):
        RerunTrainLogger(tmp_path, every=0)
