"""The probe: hooks capture every stage, leave results bit-identical and leave the model untouched;
ground-truth correctness of the matches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from b23d.data import PairDataset
from b23d.losses.targets import build_fine_targets, build_patch_targets
from b23d.model.outputs import map_tensors
from viz.correctness import evaluate_matches, fine_correctness
from viz.probe import STAGES, Probe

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
    assert set(captured) == {"sample", "output", *STAGES} - {"amam"}  # AMAM runs in training only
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
    tokens = len(trace.features.image) + len(trace.features.points)
    assert trace.features.domain_logits.shape == (tokens, 2)
    assert trace.pose.transform is None and not trace.pose.success  # no PnP in training


def test_stop_after_ends_the_forward_pass(model, sample):
    with Probe(model, stop_after="transformer") as probe:
        assert probe.run(sample) is None
        assert "transformer" in probe.captured and "uhmm" not in probe.captured
        with pytest.raises(ValueError, match="did not reach"):
            probe.trace()


# ------------------------------------------------------------------------------------------ shapes


def test_trace_shapes(probed, model):
    _, output, _, trace = probed
    layout = model.config.layout
    height, width = model.config.image_size
    num_points, num_nodes = len(output.points), len(output.point_pyramid.points[-1])
    assert trace.inputs.image.shape == trace.inputs.depth.shape == (height, width)
    assert trace.inputs.rgb.shape == (height, width, 3) and trace.inputs.rgb.dtype == np.uint8
    assert trace.inputs.points.shape == (num_points, 3)
    assert trace.backbone.image_colors.shape == (height, width, 3)
    assert trace.backbone.point_colors.shape == (num_points, 3)
    assert trace.patches.nodes.shape == (num_nodes, 3)
    assert trace.patches.point_to_node.shape == (num_points,)
    assert trace.patches.point_to_node.max() < num_nodes
    dim = model.config.transformer.hidden
    for s, (rows, cols) in enumerate(layout.grid_shapes):
        assert trace.uhmm.variance_maps[s].shape == (rows, cols)
        assert trace.uhmm.variances[s].shape == trace.uhmm.means[s].shape == (dim, rows, cols)
    assert trace.uhmm.initial_scores.shape == (3, layout.num_tokens, num_nodes)
    assert trace.uhmm.scores.shape == (layout.num_tokens, num_nodes)
    assert trace.features.image.shape == (layout.offsets[1], dim)
    assert trace.features.points.shape == (num_nodes, dim)
    k, f = len(output.coarse), len(output.fine)
    assert all(len(getattr(trace.coarse, x.name)) == k for x in dataclasses.fields(trace.coarse))
    assert all(len(getattr(trace.fine, x.name)) == f for x in dataclasses.fields(trace.fine))
    assert trace.pose.inliers.shape == (f,)
    assert trace.info.checkpoint == "test" and trace.info.step == 7
    assert trace.info.name.startswith("pair 000 (synth-")


def test_trace_values_equal_the_stage_outputs(probed):
    _, output, _, trace = probed
    np.testing.assert_array_equal(trace.uhmm.scores, output.scores.numpy())
    np.testing.assert_array_equal(trace.uhmm.variance_maps[1], output.variance_maps[1].numpy())
    np.testing.assert_array_equal(trace.coarse.node_indices, output.coarse.node_indices.numpy())
    np.testing.assert_array_equal(trace.fine.pixels, output.fine.pixels.numpy())
    np.testing.assert_array_equal(trace.pose.inliers, output.pose_estimate.inliers.numpy())
    assert trace.metrics["num_correspondences"] == len(output.fine)


# ------------------------------------------------------------------------------------------ correctness


def test_correctness_agrees_with_the_metrics(probed):
    """Per-match correctness and the evaluation's IR / PIR come from separate code paths."""
    _, _, _, trace = probed
    assert len(trace.coarse.correct) > 0
    assert trace.coarse.correct.mean() == pytest.approx(trace.metrics["patch_inlier_ratio"])
    fine_share = trace.fine.correct.mean() if len(trace.fine.correct) else 0.0  # IR of no matches is 0
    assert fine_share == pytest.approx(trace.metrics["inlier_ratio"])
    np.testing.assert_array_equal(trace.coarse.correct, trace.coarse.overlaps > 0)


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
