"""Geometry core: round trips as properties, and the pixel-centre convention pinned by hand examples."""

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from b23d import geometry as g

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
angles = st.floats(-np.pi, np.pi, allow_nan=False)


@st.composite
def rigid_transforms(draw):
    axis = draw(arrays(np.float64, 3, elements=st.floats(-1, 1)))
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    rotation, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * draw(angles))
    return g.make_transform(rotation, draw(arrays(np.float64, 3, elements=finite)))


@st.composite
def intrinsics(draw):
    f = draw(st.floats(50, 1000))
    return g.intrinsics_matrix(
        f, f * draw(st.floats(0.9, 1.1)), draw(st.floats(0, 640)), draw(st.floats(0, 480))
    )


@settings(max_examples=60, deadline=None)
@given(rigid_transforms(), arrays(np.float64, (7, 3), elements=finite))
def test_transform_inverse_round_trip(transform, points):
    back = g.apply_transform(g.invert_transform(transform), g.apply_transform(transform, points))
    np.testing.assert_allclose(back, points, atol=1e-9)
    np.testing.assert_allclose(transform @ g.invert_transform(transform), np.eye(4), atol=1e-12)
    g.check_rigid(transform)


@settings(max_examples=60, deadline=None)
@given(intrinsics(), arrays(np.float64, (9, 2), elements=st.floats(-50, 700)), st.floats(0.1, 20))
def test_backproject_then_project_returns_the_pixel(k, uv, depth):
    points = g.backproject(uv, np.full(len(uv), depth), k)
    uv_back, z = g.project(points, k)
    np.testing.assert_allclose(uv_back, uv, atol=1e-8)
    np.testing.assert_allclose(z, depth)


@settings(max_examples=40, deadline=None)
@given(intrinsics(), st.floats(0.25, 4.0), st.floats(0.25, 4.0))
def test_scaled_intrinsics_follow_resize(k, sx, sy):
    """A point's pixel in the resized image is the original pixel mapped by (u + 0.5) * s - 0.5."""
    point = np.array([[0.3, -0.2, 2.0]])
    uv, _ = g.project(point, k)
    uv_scaled, _ = g.project(point, g.scale_intrinsics(k, sx, sy))
    np.testing.assert_allclose(uv_scaled[0], (uv[0] + 0.5) * [sx, sy] - 0.5, atol=1e-9)


def test_principal_point_is_a_pixel_centre():
    """Under the convention, a ray through the principal point hits pixel (cx, cy) exactly."""
    k = g.intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
    uv, _ = g.project(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 585.0]]), k)
    np.testing.assert_allclose(uv, [[320.0, 240.0], [321.0, 240.0]])


def test_project_agrees_with_opencv():
    k = g.intrinsics_matrix(570.3, 570.3, 320.0, 240.0)
    points = np.random.default_rng(0).uniform([-1, -1, 1], [1, 1, 4], size=(20, 3))
    ours, _ = g.project(points, k)
    theirs, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), k, None)
    np.testing.assert_allclose(ours, theirs[:, 0], atol=1e-9)


def test_depth_to_points_round_trip_and_invalid_pixels():
    k = g.intrinsics_matrix(100.0, 100.0, 31.5, 23.5)
    depth = np.full((48, 64), 2.0)
    depth[0, 0] = 0.0
    depth[1, 1] = 9.0
    points, uv = g.depth_to_points(depth, k, max_depth=6.0)
    assert len(points) == 48 * 64 - 2
    uv_back, z = g.project(points, k)
    np.testing.assert_allclose(uv_back, uv, atol=1e-9)
    np.testing.assert_allclose(z, 2.0)


def test_torch_and_numpy_agree():
    k = g.intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
    transform = g.make_transform(cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0], [0.1, 0.2, 0.3])
    points = np.random.default_rng(1).uniform(-1, 1, size=(10, 3)) + [0, 0, 3]
    uv_np, _ = g.project(g.apply_transform(transform, points), k)
    uv_t, _ = g.project(
        g.apply_transform(torch.from_numpy(transform), torch.from_numpy(points)), torch.from_numpy(k)
    )
    np.testing.assert_allclose(uv_t.numpy(), uv_np, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(rigid_transforms())
def test_quaternion_round_trip(transform):
    rotation = transform[:3, :3]
    q = g.rotation_to_quaternion(rotation)
    np.testing.assert_allclose(g.quaternion_to_rotation(*q), rotation, atol=1e-9)
    assert g.rotation_error_deg(rotation, g.quaternion_to_rotation(*q)) < 1e-4


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.eye(3), "4x4"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]), "last row"),
        (np.full((4, 4), np.nan), "NaN"),
    ],
)
def test_check_rigid_names_the_problem(matrix, message):
    with pytest.raises(g.NotRigidError, match=message) as error:
        g.check_rigid(matrix, name="seq-01/frame-000000.pose.txt")
    assert "seq-01/frame-000000.pose.txt" in str(error.value)
