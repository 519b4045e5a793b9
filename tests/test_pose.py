"""PnP + RANSAC pose estimation (b23d.model.pose)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from b23d.geometry import (
    apply_transform,
    check_rigid,
    invert_transform,
    make_transform,
    project,
    rotation_error_deg,
)
from b23d.model.pose import SOLVERS, PnPRansac, PoseEstimate

K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
TRUTH = make_transform(Rotation.from_rotvec([0.2, -0.3, 0.1]).as_matrix(), [0.1, -0.2, 1.0])


def correspondences(count=400, outlier_share=0.5, noise_px=1.0, seed=0):
    """(pixels, cloud points, outlier mask) of a cloud seen under TRUTH with noisy and random pixels."""
    rng = np.random.default_rng(seed)
    camera = np.stack([rng.uniform(-1, 1, count), rng.uniform(-0.8, 0.8, count), rng.uniform(1, 3, count)], 1)
    points = apply_transform(invert_transform(TRUTH), camera)
    uv, _ = project(camera, K)
    uv = uv + rng.normal(0, noise_px, uv.shape)
    outliers = rng.permutation(count) < int(outlier_share * count)
    uv[outliers] = rng.uniform([0, 0], [640, 480], (int(outliers.sum()), 2))
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return as_tensor(uv), as_tensor(points), outliers


def estimate(pixels, points, **kwargs) -> PoseEstimate:
    return PnPRansac(**kwargs)(pixels, points, torch.as_tensor(K, dtype=torch.float32))


@pytest.fixture(params=SOLVERS)
def solver(request) -> str:
    return request.param


# ----------------------------------------------------------------------------- numbers


def test_recovers_pose_with_half_outliers(solver):
    pixels, points, outliers = correspondences()
    pose = estimate(pixels, points, solver=solver)
    assert pose.success and pose.transform is not None
    transform = pose.transform.double().numpy()
    check_rigid(transform)
    assert rotation_error_deg(transform[:3, :3], TRUTH[:3, :3]) < 1.0
    assert np.linalg.norm(transform[:3, 3] - TRUTH[:3, 3]) < 0.02
    inliers = pose.inliers.numpy()
    assert pose.num_inliers == int(inliers.sum())
    assert inliers[~outliers].mean() > 0.98  # the true matches are kept ...
    assert inliers[outliers].mean() < 0.05  # ... and (nearly) all random ones rejected


def test_refinement_does_not_hurt(solver):
    pixels, points, _ = correspondences(noise_px=2.0, seed=1)
    errors = {}
    for refine in (False, True):
        transform = estimate(pixels, points, refine=refine, solver=solver).transform.double().numpy()
        errors[refine] = np.linalg.norm(transform[:3, 3] - TRUTH[:3, 3])
    assert errors[True] <= errors[False] + 1e-3


def test_seed_makes_it_deterministic(solver):
    pixels, points, _ = correspondences(outlier_share=0.7, seed=2)
    first, second = (
        estimate(pixels, points, seed=5, solver=solver),
        estimate(pixels, points, seed=5, solver=solver),
    )
    assert torch.equal(first.transform, second.transform) and torch.equal(first.inliers, second.inliers)


# ----------------------------------------------------------------------------- shapes, edge cases


def test_output_types_and_device(solver):
    pixels, points, _ = correspondences(count=50, outlier_share=0.0)
    pose = estimate(pixels.double(), points.double(), solver=solver)
    assert pose.transform.dtype == torch.float64 and pose.transform.shape == (4, 4)
    assert pose.inliers.dtype == torch.bool and pose.inliers.shape == (50,)
    assert pose.transform.device == points.device


@pytest.mark.parametrize("count", [0, 1, 3])
def test_too_few_correspondences_fail_quietly(count, solver):
    pixels, points, _ = correspondences(count=10, outlier_share=0.0)
    pose = estimate(pixels[:count], points[:count], solver=solver)
    assert not pose.success and pose.transform is None and pose.num_inliers == 0
    assert pose.inliers.shape == (count,) and not pose.inliers.any()


def test_min_correspondences_is_respected(solver):
    pixels, points, _ = correspondences(count=10, outlier_share=0.0)
    assert estimate(pixels, points, solver=solver).success
    assert not estimate(pixels, points, min_correspondences=20, solver=solver).success


def test_degenerate_inputs_fail_quietly(solver):
    pixels, points, _ = correspondences(count=20, outlier_share=0.0)
    quick = {"iterations": 500, "solver": solver}  # no consensus exists: RANSAC would run to its cap
    assert not estimate(pixels[:1].repeat(20, 1), points[:1].repeat(20, 1), **quick).success  # one point
    nan = points.clone()
    nan[:18] = float("nan")  # only two finite matches remain
    assert not estimate(pixels, nan, **quick).success
    # Collinear points leave the rotation about their line free: any answer is allowed, an exception is not.
    line = torch.linspace(0, 1, 20)[:, None] * torch.tensor([[1.0, 1.0, 1.0]])
    pose = estimate(pixels, line, **quick)
    assert isinstance(pose, PoseEstimate) and pose.inliers.shape == (20,)
    assert pose.success == (pose.transform is not None)


def test_non_finite_rows_are_ignored_not_fatal(solver):
    pixels, points, _ = correspondences(count=60, outlier_share=0.0)
    points[:5] = float("inf")
    pose = estimate(pixels, points, solver=solver)
    assert pose.success and not pose.inliers[:5].any() and pose.inliers[5:].all()


# ----------------------------------------------------------------------------- exceptions


def test_bad_shapes_raise():
    pixels, points, _ = correspondences(count=10)
    with pytest.raises(ValueError, match="pixels must be"):
        estimate(pixels, points[:5])
    with pytest.raises(ValueError, match="intrinsics"):
        PnPRansac()(pixels, points, torch.eye(4))
    with pytest.raises(ValueError, match="confidence"):
        PnPRansac(confidence=1.5)


def test_is_a_hookable_module():
    captured = []
    module = PnPRansac()
    module.register_forward_hook(lambda _m, _args, out: captured.append(out))
    pixels, points, _ = correspondences(count=30, outlier_share=0.0)
    module(pixels, points, torch.as_tensor(K, dtype=torch.float32))
    assert len(captured) == 1 and isinstance(captured[0], PoseEstimate) and captured[0].success


# ----------------------------------------------------------------------------- solvers


def test_solvers_agree_on_the_same_matches():
    pixels, points, _ = correspondences(outlier_share=0.6, noise_px=1.0, seed=3)
    reference, lo_ransac = estimate(pixels, points), estimate(pixels, points, solver="poselib")
    assert reference.success and lo_ransac.success
    a, b = reference.transform.double().numpy(), lo_ransac.transform.double().numpy()
    assert rotation_error_deg(a[:3, :3], b[:3, :3]) < 0.5 and np.linalg.norm(a[:3, 3] - b[:3, 3]) < 0.01
    shared = (reference.inliers & lo_ransac.inliers).sum() / max(int(reference.inliers.sum()), 1)
    assert shared > 0.95


def test_failures_say_why(solver):
    pixels, points, _ = correspondences(count=20, outlier_share=0.0)
    few = estimate(pixels[:3], points[:3], solver=solver)
    assert not few.success and "3 finite correspondences, need 4" in few.failure
    one_point = estimate(pixels[:1].repeat(20, 1), points[:1].repeat(20, 1), iterations=500, solver=solver)
    assert not one_point.success and one_point.failure.startswith(solver)
    bad_k = PnPRansac(solver=solver)(pixels, points, torch.full((3, 3), float("nan")))
    assert not bad_k.success and bad_k.failure == "non-finite intrinsics"
    assert estimate(pixels, points, solver=solver).failure == ""


def test_missing_poselib_fails_the_pair_with_its_reason(monkeypatch):
    monkeypatch.setitem(sys.modules, "poselib", None)  # how Python marks a module as not importable
    pixels, points, _ = correspondences(count=50, outlier_share=0.0)
    pose = estimate(pixels, points, solver="poselib")
    assert not pose.success and pose.transform is None and "not installed" in pose.failure


def test_the_config_picks_the_solver():
    from b23d.config import get_config
    from b23d.model.b23dnet import B23DNet

    assert get_config("paper-7scenes").pose.solver == "opencv-p3p"  # the reference stays reference-exact
    for solver in SOLVERS:
        model = B23DNet(get_config("synth-small", pose__solver=solver))
        assert model.pose_estimator.solver == solver
    with pytest.raises(ValueError, match="pose.solver"):
        get_config("synth-small", pose__solver="epnp")
    with pytest.raises(ValueError, match="unknown solver"):
        PnPRansac(solver="epnp")
