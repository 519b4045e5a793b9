"""b23d.learning_curve: one checkpoint's collapse meter, in-patch recall and registration figures."""

from __future__ import annotations

import math

import pytest
import torch

from b23d.learning_curve import measure_checkpoint, patch_recall
from b23d.losses.targets import FineTargets, PatchCandidates

pytest_plugins = ["tests.support.viz"]


def test_a_checkpoint_measures_in_range_and_repeatably(viz_checkpoints, tiny_prepared):
    first = measure_checkpoint(viz_checkpoints[1], tiny_prepared, "test", pair_every=2)
    assert first.step == 100 and first.pairs >= 1 and first.collapse.pairs == first.pairs
    for value in (first.ir, first.rr, first.patch_chance):
        assert 0.0 <= value <= 1.0
    assert math.isnan(first.patch_recall) or 0.0 <= first.patch_recall <= 1.0
    assert -1.0 <= first.collapse.pixel_point <= 1.0
    again = measure_checkpoint(viz_checkpoints[1], tiny_prepared, "test", pair_every=2)
    assert again.to_dict() == pytest.approx(first.to_dict(), nan_ok=True)
    with pytest.raises(ValueError, match="pair_every must be >= 1"):
        measure_checkpoint(viz_checkpoints[1], tiny_prepared, "test", pair_every=0)


def test_patch_recall_counts_the_most_similar_candidate():
    # Two correspondences, three candidates each; features make candidate 0 the most similar for both.
    pixel_features = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # pixels 0, 1
    point_features = torch.tensor([[1.0, 0.1], [0.0, 1.0], [-1.0, 0.0]])
    fine = FineTargets(
        pixels=torch.tensor([[0, 0], [1, 0]]), point_indices=torch.tensor([0, 1]),
        pixel_points=torch.zeros(2, 3), point_points=torch.zeros(2, 3), point_pixels=torch.zeros(2, 2),
        image_width=2,
    )  # fmt: skip
    candidates = PatchCandidates(
        point_indices=torch.tensor([[0, 1, 2], [0, 1, 2]]),
        masks=torch.ones(2, 3, dtype=torch.bool),
        dist_3d=torch.tensor([[0.0, 1.0, 1.0], [1.0, 0.0, 1.0]]),  # positives: 0 for row 0, 1 for row 1
        dist_2d=torch.zeros(2, 3),
    )

    class Radii:
        fine_positive_radius_3d, fine_positive_radius_2d = 0.0375, 4.0

    recall, chance = patch_recall(pixel_features, point_features, fine, candidates, Radii)
    assert recall == pytest.approx(0.5) and chance == pytest.approx(1 / 3)
    candidates.dist_3d.fill_(1.0)  # no positive anywhere: undefined
    assert patch_recall(pixel_features, point_features, fine, candidates, Radii) is None
