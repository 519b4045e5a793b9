"""The paper's metrics (b23d.metrics) on hand-computed cases."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from b23d.geometry import apply_transform, backproject, intrinsics_matrix, invert_transform, make_transform
from b23d.losses.targets import PatchTargets
from b23d.metrics import (
    MetricsSummary,
    MetricThresholds,
    PairMetrics,
    aggregate,
    evaluate_pair,
    format_table,
    inlier_ratio,
    patch_inlier_ratio,
    registration_rmse,
)

K = intrinsics_matrix(100.0, 100.0, 40.0, 30.0)
GT = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [0.2, 0.1, 0.5])
DEPTH = np.full((60, 80), 2.0)
DEPTH[0:10, 0:10] = 0.0  # a hole


def cloud_point(u, v, z):
    """The cloud-frame point that the ground truth puts at camera depth z behind pixel (u, v)."""
    return apply_transform(invert_transform(GT), backproject(np.array([[u, v]], float), np.array([z]), K))[0]


# ----------------------------------------------------------------------------- inlier ratio


def test_inlier_ratio_counts_missing_depth_and_outside_as_outliers():
    pixels = np.array([[20, 20], [50, 40], [60, 30], [5, 5], [100, 30]], dtype=float)
    points = np.stack(
        [
            cloud_point(20, 20, 2.0),  # exact
            cloud_point(50, 40, 2.04),  # 4 cm behind the surface: inlier
            cloud_point(60, 30, 2.10),  # 10 cm: outlier
            cloud_point(5, 5, 2.0),  # right point, but the pixel has no depth: outlier
            cloud_point(100, 30, 2.0),  # pixel outside the image: outlier
        ]
    )
    assert inlier_ratio(pixels, points, DEPTH, K, GT) == pytest.approx(2 / 5)
    assert inlier_ratio(pixels, points, DEPTH, K, GT, radius=0.2) == pytest.approx(3 / 5)


def test_inlier_ratio_accepts_torch_and_handles_no_matches():
    pixels = np.array([[20.2, 19.8]])
    points = cloud_point(20, 20, 2.0)[None]
    assert inlier_ratio(torch.tensor(pixels), torch.tensor(points), torch.tensor(DEPTH), K, GT) == 1.0
    assert inlier_ratio(np.zeros((0, 2)), np.zeros((0, 3)), DEPTH, K, GT) == 0.0
    with pytest.raises(ValueError, match="pixels"):
        inlier_ratio(np.zeros((2, 2)), np.zeros((3, 3)), DEPTH, K, GT)


# ----------------------------------------------------------------------------- RMSE, registration


def test_rmse_of_identity_and_offsets():
    points = np.random.default_rng(0).normal(size=(100, 3))
    assert registration_rmse(points, GT, GT) == pytest.approx(0.0, abs=1e-12)
    shifted = GT.copy()
    shifted[:3, 3] += [0.03, 0.04, 0.0]
    assert registration_rmse(points, GT, shifted) == pytest.approx(0.05)
    # A 90-degree turn about z of points on the unit circle in z = 0 moves each by sqrt(2).
    circle = np.stack([np.cos(np.linspace(0, 6, 50)), np.sin(np.linspace(0, 6, 50)), np.zeros(50)], 1)
    turn = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))
    assert registration_rmse(circle, np.eye(4), turn) == pytest.approx(math.sqrt(2.0))
    assert registration_rmse(torch.tensor(points), torch.tensor(GT), torch.tensor(shifted)) == pytest.approx(
        0.05
    )


def pair(estimate, count=10, patch=None, targets=None):
    pixels = np.tile([[20.0, 20.0]], (count, 1))
    points = np.tile(cloud_point(20, 20, 2.0), (count, 1))
    cloud = np.random.default_rng(1).normal(size=(200, 3))
    return evaluate_pair(
        corr_pixels=pixels,
        corr_points=points,
        cloud_points=cloud,
        depth=DEPTH,
        intrinsics=K,
        cloud_to_image=GT,
        estimated_transform=estimate,
        patch_matches=patch,
        patch_targets=targets,
    )


def offset(dx):
    moved = GT.copy()
    moved[0, 3] += dx
    return moved


def test_registration_threshold():
    just_in, just_out = pair(offset(0.099)), pair(offset(0.101))
    assert just_in.registered and just_in.rmse == pytest.approx(0.099)
    assert not just_out.registered and just_out.pose_success
    assert just_in.rte == pytest.approx(0.099) and just_in.rre == pytest.approx(0.0, abs=1e-6)


def test_failed_pose_and_too_few_matches_are_failures():
    failed = pair(None)
    assert not failed.registered and not failed.pose_success
    assert failed.rmse == math.inf and math.isnan(failed.rre) and math.isnan(failed.rte)
    few = pair(GT, count=3)  # a transform, but fewer than 4 matches
    assert not few.registered and not few.pose_success
    assert few.inlier_ratio == 1.0 and few.feature_matched  # matching is still evaluated


def test_patch_inlier_ratio():
    targets = PatchTargets(
        image_indices=torch.tensor([0, 1, 2]),
        node_indices=torch.tensor([0, 1, 1]),
        overlaps=torch.tensor([0.5, 0.05, 0.4]),
        image_ratios=torch.tensor([0.5, 0.05, 0.4]),
        point_ratios=torch.tensor([0.6, 0.3, 0.9]),
        num_tokens=4,
        num_nodes=2,
    )
    matches = (np.array([0, 1, 3]), np.array([0, 1, 0]))
    assert patch_inlier_ratio(*matches, targets) == pytest.approx(2 / 3)
    assert patch_inlier_ratio(*matches, targets, overlap=0.1) == pytest.approx(1 / 3)
    assert patch_inlier_ratio(np.zeros(0), np.zeros(0), targets) == 0.0
    assert pair(GT, patch=matches, targets=targets).patch_inlier_ratio == pytest.approx(2 / 3)
    assert pair(GT).patch_inlier_ratio is None
    with pytest.raises(ValueError, match="patch_targets"):
        pair(GT, patch=matches)


def test_feature_match_threshold():
    # One of ten matches is an inlier (the others are 1 m behind the surface): IR = 0.1, just enough.
    kwargs = dict(
        corr_pixels=np.array([[20.0, 20.0]] * 10),
        corr_points=np.stack([cloud_point(20, 20, 2.0)] + [cloud_point(20, 20, 3.0)] * 9),
        cloud_points=np.zeros((5, 3)),
        depth=DEPTH,
        intrinsics=K,
        cloud_to_image=GT,
        estimated_transform=None,
    )
    tenth = evaluate_pair(**kwargs)
    assert tenth.inlier_ratio == pytest.approx(0.1) and tenth.feature_matched
    assert not evaluate_pair(
        **kwargs, thresholds=MetricThresholds(feature_match_inlier_ratio=0.2)
    ).feature_matched


# ----------------------------------------------------------------------------- aggregation


def metrics(ir=0.5, registered=False, rre=math.nan, rte=math.nan, pir=None):
    return PairMetrics(
        inlier_ratio=ir,
        feature_matched=ir >= 0.1,
        num_correspondences=100,
        pose_success=not math.isnan(rre),
        rmse=0.05 if registered else math.inf,
        registered=registered,
        rre=rre,
        rte=rte,
        patch_inlier_ratio=pir,
    )


def test_macro_average_differs_from_micro():
    per_pair = [("a", metrics(ir=0.8, registered=True, rre=1.0, rte=0.02))] + [
        ("b", metrics(ir=0.05)) for _ in range(3)
    ]
    summary = aggregate(per_pair)
    assert summary.scenes["a"].registration_recall == 1.0 and summary.scenes["b"].registration_recall == 0.0
    assert summary.mean.registration_recall == pytest.approx(0.5)  # micro would be 0.25
    assert summary.mean.inlier_ratio == pytest.approx((0.8 + 0.05) / 2)  # micro: 0.2375
    assert summary.mean.feature_matching_recall == pytest.approx(0.5)
    assert summary.mean.pairs == 4 and summary.scenes["b"].pairs == 3


def test_rre_rte_only_over_registered_pairs():
    per_pair = [
        ("a", metrics(registered=True, rre=2.0, rte=0.04)),
        ("a", metrics(registered=True, rre=4.0, rte=0.02)),
        ("a", metrics(registered=False, rre=30.0, rte=0.9)),  # a pose, but RMSE too large
        ("a", metrics()),  # no pose at all
        ("b", metrics()),  # a scene without any registered pair
    ]
    summary = aggregate(per_pair)
    assert summary.scenes["a"].rre == pytest.approx(3.0) and summary.scenes["a"].rte == pytest.approx(0.03)
    assert summary.scenes["b"].rre is None and summary.scenes["b"].rte is None
    assert summary.mean.rre == pytest.approx(3.0)  # scenes without registrations are left out
    assert summary.scenes["a"].registration_recall == pytest.approx(0.5)


def test_pir_averages_pairs_that_have_it():
    summary = aggregate(
        [("a", metrics(pir=0.2)), ("a", metrics(pir=0.6)), ("a", metrics()), ("b", metrics())]
    )
    assert summary.scenes["a"].patch_inlier_ratio == pytest.approx(0.4)
    assert summary.scenes[
        "b"
    ].patch_inlier_ratio is None and summary.mean.patch_inlier_ratio == pytest.approx(0.4)


def test_to_dict_is_json_with_ratios_in_unit_range():
    summary = aggregate(
        [("s1", metrics(ir=0.7, registered=True, rre=1.5, rte=0.03, pir=0.5)), ("s2", metrics(ir=0.2))]
    )
    data = json.loads(json.dumps(summary.to_dict(), allow_nan=False))
    assert set(data) == {"scenes", "mean"} and set(data["scenes"]) == {"s1", "s2"}
    assert set(data["mean"]) == {"IR", "FMR", "RR", "RRE", "RTE", "PIR", "pairs"}
    for entry in [*data["scenes"].values(), data["mean"]]:
        for key in ("IR", "FMR", "RR", "PIR"):
            assert entry[key] is None or 0.0 <= entry[key] <= 1.0
    assert data["scenes"]["s2"]["RRE"] is None and data["mean"]["RR"] == pytest.approx(0.5)


def test_aggregate_needs_pairs():
    with pytest.raises(ValueError, match="no pairs"):
        aggregate([])


# ----------------------------------------------------------------------------- table


def test_format_table_layout():
    summary = aggregate(
        [
            ("scene_11", metrics(ir=0.364, registered=True, rre=1.25, rte=0.031)),
            ("scene_12", metrics(ir=0.327)),
        ]
    )
    table = format_table(summary)
    lines = table.splitlines()
    assert lines[0].split() == ["scene_11", "scene_12", "Mean"]
    titles = [line for line in lines if line.endswith(("↑", "↓"))]
    assert [t.split(" (")[0] for t in titles] == [
        "Inlier Ratio",
        "Feature Matching Recall",
        "Registration Recall",
        "Relative Rotation Error",
        "Relative Translation Error",
        "Patch Inlier Ratio",
    ]
    ir_row = lines[lines.index(titles[0]) + 1].split()
    assert ir_row == ["B2-3Dnet", "36.4", "32.7", "34.6"]
    rre_row = lines[lines.index(titles[3]) + 1].split()
    assert rre_row == ["B2-3Dnet", "1.25", "-", "1.25"]


def test_format_table_compares_models():
    a = aggregate([("x", metrics(ir=0.5))])
    b = aggregate([("x", metrics(ir=0.25)), ("y", metrics(ir=0.75))])
    table = format_table({"epoch-1": a, "epoch-20": b})
    rows = [line.split() for line in table.splitlines() if line.startswith("epoch")]
    assert ["epoch-1", "50.0", "-", "50.0"] in rows and ["epoch-20", "25.0", "75.0", "50.0"] in rows
    assert isinstance(a, MetricsSummary)
    with pytest.raises(ValueError, match="nothing"):
        format_table({})
