"""Fixtures shared by the viz tests: small checkpoints and one probed trace on the tiny dataset.

Test modules load them with ``pytest_plugins = ["tests.support.viz"]``. They build on
``tiny_prepared`` / ``tiny_model_overrides`` from ``tests/conftest.py``, with widths cut
further so one probed forward pass takes well under a second.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pytest
import torch

SMALL_WIDTHS = {
    "image_backbone__base_channels": 16,  # the narrowest the GroupNorm rule allows
    "image_backbone__output_channels": 8,
    "image_backbone__num_blocks": (1, 1, 1),
    "point_backbone__init_channels": 16,
    "point_backbone__widths": (64, 64, 64, 64),  # the narrowest the GroupNorm rule allows
    "point_backbone__output_channels": 8,
    "transformer__hidden": 16,
    "transformer__heads": 2,
    "uhmm__heads": 2,
    "uhmm__norm_groups": 4,
    "amam__hidden": (16, 8),
    "pose__iterations": 200,
    # Untrained weights: no fine threshold keeps every mutual pair, enough for the viewers' tests (the
    # recording test needs more than 3; at 0.75 the reference architecture's seed-0 draw keeps one).
    "matching__fine_min_similarity": 0.0,
}


@pytest.fixture(scope="session")
def viz_small_widths() -> dict:
    """Config overrides that shrink every width of ``synth-small`` (add to ``tiny_model_overrides``)."""
    return dict(SMALL_WIDTHS)


@pytest.fixture(scope="module")
def single_thread():
    """One intra-op thread: on a shared two-core machine torch's thread pool makes tiny models ~8x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def small_model(overrides: dict, seed: int = 0, extra: dict | None = None):
    """``synth-small`` at SMALL_WIDTHS over ``overrides``; ``extra`` wins over both."""
    from b23d.model.b23dnet import build_model

    torch.manual_seed(seed)
    return build_model("synth-small", **(overrides | SMALL_WIDTHS | (extra or {}))).eval()


@pytest.fixture(scope="module")
def viz_model(tiny_model_overrides):
    """A fresh small model in eval mode (seed 0), one per test module."""
    return small_model(tiny_model_overrides)


def save_small_checkpoint(path: Path, overrides: dict, seed: int, step: int) -> Path:
    from b23d.checkpoint_format import save_checkpoint

    model = small_model(overrides, seed)
    return save_checkpoint(path, config=model.config, model_state=model.state_dict(), step=step)


@pytest.fixture(scope="session")
def viz_checkpoints(tiny_model_overrides, tmp_path_factory) -> list[Path]:
    """Two checkpoints of one small config: ``run/checkpoints/step-0000000.pt`` and ``step-0000100.pt``."""
    folder = tmp_path_factory.mktemp("viz_run") / "run" / "checkpoints"
    return [
        save_small_checkpoint(folder / f"step-{step:07d}.pt", tiny_model_overrides, seed, step)
        for seed, step in ((0, 0), (1, 100))
    ]


@pytest.fixture(scope="session")
def viz_trace(viz_checkpoints, tiny_prepared):
    """The probe's trace of test pair 1 under the first checkpoint."""
    from b23d.checkpoint import model_from_checkpoint
    from b23d.data import PairDataset
    from viz.trace.checkpoints import checkpoint_label
    from viz.trace.probe import Probe

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, checkpoint = model_from_checkpoint(viz_checkpoints[0])
        config = model.config
        dataset = PairDataset(
            tiny_prepared, "test", image_size=config.image_size, max_points=config.point_backbone.max_points
        )
        with Probe(model) as probe:
            probe.run(dataset[1])
            return probe.trace(
                checkpoint=checkpoint_label(checkpoint.path, checkpoint.step), step=checkpoint.step
            )
    finally:
        torch.set_num_threads(before)


@pytest.fixture(scope="session")
def demo_assets(tiny_prepared, tiny_model_overrides, tmp_path_factory) -> Path:
    """:func:`tests.support.app.write_demo_assets` on the tiny dataset, once per session."""
    from tests.support.app import write_demo_assets

    return write_demo_assets(tmp_path_factory.mktemp("app_assets"), tiny_prepared, tiny_model_overrides)


@pytest.fixture(scope="session")
def tiny_run(tiny_prepared, tiny_model_overrides, tmp_path_factory) -> Path:
    """A run folder trained in the tests: 4 steps of the tiny config, a checkpoint every 2."""
    from b23d.train import TrainConfig, run

    out = tmp_path_factory.mktemp("tiny_run") / "run"
    config = TrainConfig(
        preset="synth-small", data=tiny_prepared, out=out, seed=1, progress=False, max_steps=4,
        checkpoint_every=2, model_overrides=dict(tiny_model_overrides),
    )  # fmt: skip
    run(config)
    return out


def live_run(run: Path, folder: Path) -> Path:
    """A copy of ``run`` (:func:`tiny_run`) holding step 2 only, as if its trainer were still going."""
    import shutil

    live = folder / "live"
    shutil.copytree(run, live)
    (live / "checkpoints" / "step-0000004.pt").unlink()
    return live


def read_rows(path: Path) -> dict[str, list[dict]]:
    """Entity path -> every row logged to it as {column: value}, read with ``rerun.chunk.RrdReader``."""
    import rerun.chunk

    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in rerun.chunk.RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = {name: batch.column(name).to_pylist() for name in batch.schema.names if "RowId" not in name}
        for i in range(batch.num_rows):
            rows[chunk.entity_path].append({name: values[i] for name, values in columns.items()})
    return rows


@pytest.fixture(scope="session")
def read_rrd():
    """:func:`read_rows`, as a fixture so that test modules need not import this plugin."""
    return read_rows
