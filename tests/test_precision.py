"""Precision: resolving --precision per device, bf16 autocast against fp32 on a tiny model, short training."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F

from b23d import precision as precision_module
from b23d.losses.total import B23DLoss
from b23d.model.b23dnet import build_model
from b23d.precision import Precision, bf16_support, resolve_precision
from tests.conftest import TINY_MODEL_OVERRIDES
from tests.test_model import plane_pair

BF16_CPU = Precision("bf16", "cpu", "bf16", "test")  # autocast works on any CPU, natively or not


# ----------------------------------------------------------------------------- resolving


def test_fp32_is_always_fp32():
    chosen = resolve_precision("fp32", "cpu")
    assert chosen.name == "fp32" and chosen.dtype == torch.float32 and not chosen.enabled


def test_auto_follows_the_hardware():
    native, fast, found = bf16_support("cpu")
    chosen = resolve_precision("auto", "cpu")
    assert chosen.name == ("bf16" if fast else "fp32") and found in chosen.reason
    assert not fast or native  # AMX implies native bf16


def test_bf16_without_hardware_support_is_one_line_and_fp32(monkeypatch):
    monkeypatch.setattr(precision_module, "_cpu_flags", lambda: frozenset({"avx2", "fma"}))
    lines: list[str] = []
    chosen = resolve_precision("bf16", "cpu", report=lines.append)
    assert chosen.name == "fp32" and chosen.requested == "bf16"
    assert len(lines) == 1 and "--precision bf16" in lines[0] and "fp32" in lines[0]
    assert resolve_precision("auto", "cpu", report=lines.append).name == "fp32" and len(lines) == 1


def test_bf16_with_amx_flags_is_bf16(monkeypatch):
    monkeypatch.setattr(precision_module, "_cpu_flags", lambda: frozenset({"amx_bf16", "avx512_bf16"}))
    assert resolve_precision("bf16", "cpu").name == "bf16"
    assert resolve_precision("auto", "cpu").name == "bf16"


def test_unknown_precision_raises():
    with pytest.raises(ValueError, match="--precision 'fp16'"):
        resolve_precision("fp16", "cpu")


def test_autocast_context_runs_matmuls_in_bf16_only_when_enabled():
    x = torch.randn(4, 8)
    with BF16_CPU.autocast():
        assert (x @ x.T).dtype == torch.bfloat16
    with resolve_precision("fp32", "cpu").autocast():
        assert (x @ x.T).dtype == torch.float32


# ----------------------------------------------------------------------------- bf16 against fp32


@pytest.fixture(scope="module")
def tiny_pair():
    torch.manual_seed(0)
    model = build_model("synth-small", **TINY_MODEL_OVERRIDES)
    height, width = model.config.image_size
    return model, plane_pair(height, width, num_points=1500)


def test_bf16_forward_agrees_with_fp32(tiny_pair):
    model, sample = tiny_pair
    reference = model.predict(sample)
    with BF16_CPU.autocast():
        reduced = model.predict(sample)
    # The score maps are computed in fp32 (an island under autocast); their inputs went through bf16
    # layers (8 significant bits), so ~1e-2 apart.
    assert reduced.scores.dtype == torch.float32
    assert reduced.backbone.image_coarse.dtype == torch.bfloat16  # the network itself did run in bf16
    assert (reduced.scores - reference.scores).abs().max() < 0.05
    # Features agree in direction (what matching uses).
    for name in ("image_fine", "point_fine"):
        a, b = getattr(reference.backbone, name), getattr(reduced.backbone, name).float()
        dim = 1 if name == "image_fine" else -1
        assert F.cosine_similarity(a, b, dim=dim).mean() > 0.995, name
    # The point pyramid and the node partition (distances, kept fp32) are identical.
    assert reduced.point_pyramid.lengths == reference.point_pyramid.lengths
    assert torch.equal(reduced.point_patches.knn_indices, reference.point_patches.knn_indices)


def test_losses_are_computed_in_fp32_under_autocast(tiny_pair):
    model, sample = tiny_pair
    criterion = B23DLoss(model.config)
    model.train()
    torch.manual_seed(1)
    reference = criterion(model(sample), sample, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(1)
    with BF16_CPU.autocast():
        output = model(sample)
        reduced = criterion(output, sample, generator=torch.Generator().manual_seed(0))
    model.eval()
    assert reduced.total.dtype == torch.float32
    for name in ("coarse", "fine"):
        a, b = float(getattr(reference, name).detach()), float(getattr(reduced, name).detach())
        assert abs(a - b) <= 0.03 * abs(a) + 1e-3, (name, a, b)
    reduced.total.backward()  # gradients flow back through the fp32 casts into the bf16 graph
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


def test_channels_last_only_for_bf16():
    model = build_model("synth-small", **TINY_MODEL_OVERRIDES)
    conv = next(m for m in model.image_backbone.modules() if isinstance(m, torch.nn.Conv2d))
    resolve_precision("fp32", "cpu").prepare(model)
    assert conv.weight.is_contiguous()
    BF16_CPU.prepare(model)
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)


# ----------------------------------------------------------------------------- training


def _train_losses(data, out, precision: str) -> list[float]:
    from b23d.train import TrainConfig, run

    run(
        TrainConfig(
            preset="synth-small",
            data=data,
            out=out,
            max_steps=STEPS,
            checkpoint_every=STEPS,
            seed=3,
            progress=False,
            model_overrides=dict(TINY_MODEL_OVERRIDES),
            precision=precision,
            workers=0,
        )
    )
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


STEPS = 30


def test_bf16_training_follows_the_fp32_loss_curve(tiny_prepared, tmp_path):
    """30 steps of a tiny model: bf16 stays on fp32's curve (the 500-step comparison is
    benchmarks/bench_precision.py)."""
    fp32 = _train_losses(tiny_prepared, tmp_path / "fp32", "fp32")
    bf16 = _train_losses(tiny_prepared, tmp_path / "bf16", "bf16")
    assert len(fp32) == len(bf16) == STEPS
    # The same pairs in the same order: the first step differs by rounding only (measured 1.6 %) ...
    assert abs(fp32[0] - bf16[0]) < 0.03 * fp32[0]
    # ... and later steps stay on the same curve: step by step within 15 % (the largest single-step gap
    # measured was 8 %, one noisy step), the whole curve's mean within 3 % (measured 1 %).
    relative = [abs(a - b) / a for a, b in zip(fp32, bf16, strict=True)]
    assert max(relative) < 0.15, relative
    assert abs(sum(fp32) - sum(bf16)) < 0.03 * sum(fp32)
