"""The probe: hooks capture every stage, leave results bit-identical and leave the model untouched; the
trace is the model's own output as NumPy; ground-truth correctness of the matches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from b23d.data import PairDataset
from b23d.losses.targets import build_fine_targets, build_patch_targets
from b23d.model.container import map_tensors
from viz.trace.correctness import evaluate_matches, fine_correctness
from viz.trace.probe import Probe
from viz.trace.stages import MODEL_STAGES

pytestmark = pytest.mark.usefixtures("single_thread")

pytest_plugins = ["tests.support.viz"]


@pytest.fixture(scope="module")
def model(viz_model):
    return viz_model


@pytest.fixture(scope="module")
def sample(model, tiny_prepared):
    config = model.config
    dataset = PairDataset(
        tiny_prepared, "test", image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    return dataset[0]


@pytest.fixture(scope="module")
def probed(model, sample):
    """(plain output, probed output, the probe's captures, its trace)."""
    plain = model.predict(sample)
    with Probe(model) as probe:
        output = probe.run(sample)
        trace = probe.trace(checkpoint="test", step=7)
        captured = dict(probe.captured)
    return plain, output, captured, trace


def _tensors(obj) -> list[torch.Tensor]:
    found: list[torch.Tensor] = []

    def keep(tensor: torch.Tensor) -> torch.Tensor:
        found.append(tensor)
        return tensor

    map_tensors(obj, keep)
    return found


def _hook_counts(model) -> list[tuple[str, int, int]]:
    return [(name, len(m._forward_hooks), len(m._forward_pre_hooks)) for name, m in model.named_modules()]


# ------------------------------------------------------------------------------------------ smoke


def test_probe_captures_every_stage_that_ran(probed):
    _, output, captured, _ = probed
    assert set(captured) == {"sample", "output", *MODEL_STAGES} - {"amam"}  # AMAM runs in training only
    # Each hook saw the very object the model put into its output.
    assert captured["uhmm"] is output.uhmm
    assert captured["coarse_matching"] is output.coarse
    assert captured["fine_matching"] is output.fine
    assert captured["pose_estimator"] is output.pose_estimate
    assert captured["output"] is output


# ------------------------------------------------------------------------------------------ numbers


def test_probe_leaves_outputs_bit_identical(probed):
    plain, output, _, _ = probed
    a, b = _tensors(plain), _tensors(output)
    assert len(a) == len(b) > 20
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert torch.equal(x, y)


def test_detached_probe_leaves_no_hook(model, sample):
    before = _hook_counts(model)
    probe = Probe(model)
    with probe:
        assert probe.attached
        assert _hook_counts(model) != before
    assert not probe.attached
    assert _hook_counts(model) == before
    with pytest.raises(ZeroDivisionError), Probe(model):
        1 / 0  # noqa: B018 - an error inside the block must still remove the hooks
    assert _hook_counts(model) == before


def test_probe_in_training_mode_captures_amam(model, sample):
    model.train()
    try:
        with Probe(model) as probe:
            output = model(sample)  # the trainer's call, not probe.run
            trace = probe.trace()
        assert probe.captured["amam"] is output.amam
    finally:
        model.eval()
    assert trace.info.training
    tokens = len(trace.output.transformer.image) + len(trace.output.transformer.points)
    assert trace.output.amam.logits.shape == (tokens, 2)
    assert trace.output.pose is None and trace.output.pose_estimate is None  # no PnP in training
    assert not trace.ransac_inliers.any()


def test_stop_after_ends_the_forward_pass(model, sample):
    with Probe(model, stop_after="transformer") as probe:
        assert probe.run(sample) is None
        assert "transformer" in probe.captured and "uhmm" not in probe.captured
        with pytest.raises(ValueError, match="did not finish"):
            probe.trace()


# ------------------------------------------------------------------------------------------ shapes


def _walk(a, b, where: str, seen: list[str]) -> None:
    """``b`` mirrors ``a`` with every tensor as an equal NumPy array (same classes, same fields)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, np.ndarray), where
        expected = a.detach().cpu()
        expected = expected.float() if expected.dtype in (torch.float16, torch.bfloat16) else expected
        assert b.dtype == expected.numpy().dtype and b.shape == tuple(a.shape), where
        np.testing.assert_array_equal(b, expected.numpy(), err_msg=where)
        seen.append(where)
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            _walk(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}", seen)
    elif isinstance(a, list | tuple):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _walk(x, y, f"{where}.{i}", seen)
    else:
        assert a == b or (a != a and b != b), where  # NaN-aware


def test_the_trace_is_the_models_own_output_as_numpy(probed, sample):
    """Every field of every output dataclass, at its own path: no mirror class, no field left out."""
    _, output, _, trace = probed
    seen: list[str] = []
    _walk(output, trace.output, "output", seen)
    _walk(sample, trace.sample, "sample", seen)
    assert len(seen) > 30
    assert {"output.uhmm.scores", "output.coarse.node_indices", "output.fine.pixels"} <= set(seen)
    assert "output.pose_estimate.inliers" in seen and "output.backbone.image_fine" in seen
    assert trace.metrics["num_correspondences"] == len(output.fine)


def test_what_the_viewers_add(probed, model):
    _, output, _, trace = probed
    height, width = model.config.image_size
    num_points, num_nodes = len(output.points), len(output.point_pyramid.points[-1])
    assert trace.colors.image.shape == (height, width, 3) and trace.colors.image.dtype == np.uint8
    assert trace.colors.points.shape == (num_points, 3)
    assert trace.truth.coarse_correct.shape == trace.truth.coarse_overlaps.shape == (len(output.coarse),)
    assert trace.truth.fine_correct.shape == (len(output.fine),)
    # Derived shortcuts: each point's patch node (-1 beyond a patch's cap), the RANSAC inliers.
    assert trace.point_to_node.shape == (num_points,) and trace.point_to_node.max() < num_nodes
    patches = output.point_patches
    node, slot = 3, 0
    assert trace.point_to_node[patches.knn_indices[node, slot]] == node
    np.testing.assert_array_equal(trace.ransac_inliers, output.pose_estimate.inliers.numpy())
    assert trace.picture.shape == (height, width, 3)
    assert trace.info.checkpoint == "test" and trace.info.step == 7
    assert trace.info.name.startswith("pair 000 (synth-")


# ------------------------------------------------------------------------------------------ correctness


def test_correctness_agrees_with_the_metrics(probed):
    """Per-match correctness and the evaluation's IR / PIR come from separate code paths."""
    _, _, _, trace = probed
    truth = trace.truth
    assert len(truth.coarse_correct) > 0
    assert truth.coarse_correct.mean() == pytest.approx(trace.metrics["patch_inlier_ratio"])
    fine_share = truth.fine_correct.mean() if len(truth.fine_correct) else 0.0  # IR of no matches is 0
    assert fine_share == pytest.approx(trace.metrics["inlier_ratio"])
    np.testing.assert_array_equal(truth.coarse_correct, truth.coarse_overlaps > 0)


def test_coarse_correctness_follows_the_ground_truth_pairs(probed, model, sample):
    _, output, _, _ = probed
    config = model.config
    targets = build_patch_targets(
        sample,
        output.points,
        output.point_patches,
        output.layout,
        radius_3d=config.loss.overlap_radius_3d,
        radius_2d=config.loss.overlap_radius_2d,
    )
    assert len(targets) > 10
    # Ground-truth pairs as "matches" are all correct; the same tokens with the node shifted by one
    # are correct exactly when that shifted pair is a ground-truth pair too.
    truth = set(zip(targets.image_indices.tolist(), targets.node_indices.tolist(), strict=True))
    shifted = (targets.node_indices + 1) % targets.num_nodes
    cases = (
        (targets.image_indices, targets.node_indices, np.ones(len(targets), dtype=bool)),
        (
            targets.image_indices,
            shifted,
            np.array(
                [
                    (i, j) in truth
                    for i, j in zip(targets.image_indices.tolist(), shifted.tolist(), strict=True)
                ]
            ),
        ),
    )
    for image_indices, node_indices, expected in cases:
        fake = dataclasses.replace(
            output,
            coarse=dataclasses.replace(
                output.coarse,
                image_indices=image_indices,
                node_indices=node_indices,
                scores=torch.zeros(len(image_indices)),
                scales=output.layout.token_scales[image_indices.numpy()],
            ),
        )
        truth_of = evaluate_matches(sample, fake, config)
        np.testing.assert_array_equal(truth_of.coarse_correct, expected)
    assert not expected.all()  # the shifted set holds wrong matches


def test_fine_correctness_on_ground_truth_correspondences(probed, sample):
    _, output, _, _ = probed
    gt = build_fine_targets(sample, output.points)
    assert len(gt) > 50
    pixels, points = gt.pixels.float(), output.points[gt.point_indices]
    assert fine_correctness(sample, pixels, points).all()
    # 10 cm behind the surface along the viewing ray: same pixel, wrong depth -> outliers.
    rotation, translation = sample.cloud_to_image[:3, :3], sample.cloud_to_image[:3, 3]
    camera = points @ rotation.T + translation
    pushed = (camera * (1 + 0.1 / camera[:, 2:3]) - translation) @ rotation
    assert not fine_correctness(sample, pixels, pushed).any()
    # Pixels outside the image have no depth: outliers.
    assert not fine_correctness(sample, pixels - 1000.0, points).any()


# ------------------------------------------------------------------------------------------ exceptions


def test_probe_misuse_raises(model, sample):
    with pytest.raises(ValueError, match="unknown stage"):
        Probe(model, stop_after="decoder")
    with pytest.raises(RuntimeError, match="context manager"):
        Probe(model).run(sample)
    with Probe(model) as probe:
        with pytest.raises(RuntimeError, match="already attached"):
            probe.__enter__()
    with pytest.raises(ValueError, match="no run yet"):
        Probe(model).trace()
