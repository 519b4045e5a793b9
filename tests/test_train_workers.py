"""Training's DataLoader workers: the targets they build ahead and the losses equal the in-process ones."""

from __future__ import annotations

import json

import torch

from b23d.config import get_config
from b23d.data import PairDataset
from b23d.losses.total import B23DLoss
from b23d.model.b23dnet import B23DNet
from b23d.train import TrainConfig, run
from b23d.train_data import prepare_targets
from tests.conftest import TINY_MODEL_OVERRIDES


def test_prepared_targets_equal_those_built_after_the_forward_pass(tiny_prepared):
    config = get_config("synth-small", **TINY_MODEL_OVERRIDES)
    dataset = PairDataset(
        tiny_prepared, "train", image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    sample = dataset[0]
    torch.manual_seed(0)
    output = B23DNet(config).train()(sample)
    expected = B23DLoss(config).targets(output, sample)
    prepared = prepare_targets(config, sample)
    assert prepared is not None
    pyramid, targets = prepared
    assert pyramid.lengths == output.point_pyramid.lengths
    assert all(
        torch.equal(a, b) for a, b in zip(pyramid.neighbors, output.point_pyramid.neighbors, strict=True)
    )
    for built, ahead in zip(expected, targets, strict=True):
        assert len(built) > 0 and len(built) == len(ahead)
        for name, value in vars(built).items():
            other = getattr(ahead, name)
            assert torch.equal(value, other) if isinstance(value, torch.Tensor) else value == other, name


def test_prepare_targets_leaves_oversized_clouds_to_the_network(tiny_prepared):
    config = get_config("synth-small", **(TINY_MODEL_OVERRIDES | {"point_backbone__max_points": 100}))
    sample = PairDataset(tiny_prepared, "train", image_size=config.image_size)[0]
    assert len(sample.points) > 100 and prepare_targets(config, sample) is None


def _losses(data, out, workers: int) -> list[float]:
    run(
        TrainConfig(
            preset="synth-small", data=data, out=out, max_steps=4, checkpoint_every=4, seed=2,
            progress=False, model_overrides=dict(TINY_MODEL_OVERRIDES), workers=workers,
        )
    )  # fmt: skip
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_a_worker_trains_exactly_like_the_training_process(tiny_prepared, tmp_path):
    in_process = _losses(tiny_prepared, tmp_path / "in_process", workers=0)
    with_worker = _losses(tiny_prepared, tmp_path / "worker", workers=1)
    assert len(in_process) == 4 and in_process == with_worker
