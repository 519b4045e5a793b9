"""The uncertainty claim's measurement: per-match variances and an AUROC that can be checked by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from viz.analysis.uncertainty_auroc import _auroc, match_variances, measure

pytest_plugins = ["tests.support.viz"]


def test_auroc_by_hand():
    assert _auroc(np.array([0.1, 0.2, 0.9, 0.8]), np.array([False, False, True, True])) == 1.0
    assert _auroc(np.array([0.9, 0.8, 0.1, 0.2]), np.array([False, False, True, True])) == 0.0
    assert _auroc(np.array([0.1, 0.2]), np.array([True, True])) is None  # undefined with one class


def test_each_match_takes_the_variance_of_its_own_patch(viz_trace):
    trace = viz_trace
    layout = trace.layout
    variance, scales, wrong = match_variances(trace)
    assert len(variance) == len(trace.output.coarse.image_indices)
    np.testing.assert_array_equal(wrong, ~trace.truth.coarse_correct)
    for k in range(len(variance)):
        s, token = scales[k], trace.output.coarse.image_indices[k]
        rows, cols = layout.grid_shapes[s]
        r, c = divmod(int(token - layout.offsets[s]), cols)
        assert variance[k] == trace.output.uhmm.variance_maps[s][r, c]


def test_a_variance_planted_on_wrong_matches_scores_auroc_one(viz_trace):
    trace = viz_trace
    coarse = trace.output.coarse
    assert len(np.unique(coarse.image_indices)) >= 2
    # Relabel per patch (odd token = wrong) so that a patch is never both right and wrong.
    correct = coarse.image_indices % 2 == 0
    maps = [None if m is None else np.ones_like(m) for m in trace.output.uhmm.variance_maps]
    for token, scale, good in zip(coarse.image_indices, coarse.scales, correct, strict=True):
        if not good:
            maps[scale].ravel()[token - trace.layout.offsets[scale]] = 2.0
    output = dataclasses.replace(
        trace.output, uhmm=dataclasses.replace(trace.output.uhmm, variance_maps=maps)
    )
    planted = dataclasses.replace(
        trace, output=output, truth=dataclasses.replace(trace.truth, coarse_correct=correct)
    )
    variance, _, wrong = match_variances(planted)
    np.testing.assert_array_equal(wrong, ~correct)
    if wrong.all() or not wrong.any():
        pytest.fail("relabelling gave one class only")
    assert _auroc(variance, wrong) == 1.0


def test_measure_refuses_a_model_without_uncertainty(tmp_path, tiny_prepared, tiny_model_overrides):
    from tests.support.viz import save_small_checkpoint

    path = save_small_checkpoint(tmp_path / "bl.pt", {**tiny_model_overrides, "ablation": "BL"}, 0, 0)
    with pytest.raises(ValueError, match="no uncertainty"):
        measure(path, tiny_prepared)
