"""Where one view puts its checkpoint scenes and its camera: comparison layouts and camera poses.

Side by side, scene B sits to the right of A as the ground-truth camera sees them, one scene width
apart; toggled, both sit at the origin and only one is visible, so the camera stays exactly where it
was. The overview looks over the ground-truth camera's shoulder; "look through" puts the camera at the
ground-truth camera with the whole picture in view. A pair without a ground-truth pose uses the estimated
camera instead (the picture's, :attr:`viz.app.scene.TraceGeometry.view_camera`); with no camera at all
the overview looks at the fragment along the cloud frame's z axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from viz.app.scene import PLANE_FRACTION, SIDE_GAP

if TYPE_CHECKING:
    from viz.app.scene import CheckpointScene, TraceGeometry


NO_CAMERA_FOV = math.radians(60.0)  # "look through" on a pair without any camera


@dataclass(frozen=True)
class CameraView:
    position: np.ndarray  # (3,) world
    look_at: np.ndarray  # (3,) world
    up: np.ndarray  # (3,) world
    fov: float | None = None  # vertical, radians; None: leave the viewer's


def rotation(wxyz: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a (4,) wxyz quaternion."""
    import viser.transforms as vtf

    return vtf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()


def place_scenes(
    scenes: list[CheckpointScene],
    geometries: list[TraceGeometry | None],
    *,
    comparing: bool,
    side_by_side: bool,
    show_second: bool,
) -> None:
    """Offset and show / hide the two scenes for the comparison layout."""
    ready = [g is not None for g in geometries]
    first = geometries[0]
    if not comparing or first is None:
        scenes[0].place(np.zeros(3), ready[0])
        scenes[1].hide()
        return
    if side_by_side:
        second = geometries[1] or first
        right = _camera_rotation(first)[:, 0]
        width = float(max(first.extent.max(), second.extent.max()))
        scenes[0].place(np.zeros(3), ready[0])
        scenes[1].place(first.centre - second.centre + right * width * (1.0 + SIDE_GAP), ready[1])
    else:
        scenes[0].place(np.zeros(3), ready[0] and not show_second)
        scenes[1].place(np.zeros(3), ready[1] and show_second)


def overview(first: TraceGeometry, second_offset: np.ndarray | None = None) -> CameraView:
    """Over the ground-truth camera's shoulder at the fragment's depth; with ``second_offset`` (side by
    side, scene B drawn) far enough back to see both scenes."""
    rot = _camera_rotation(first)
    forward, up = rot[:, 2], -rot[:, 1]
    if first.view_camera is None:  # no camera: the fragment's centre, from its extent away
        depth = float(np.linalg.norm(first.extent))
        look_at = first.centre.astype(np.float64)
    else:
        depth = first.plane_distance / PLANE_FRACTION  # the fragment's median depth
        look_at = first.view_camera.position + forward * depth
    back = 1.8 * depth  # from the look-at point: 0.8 depth behind the camera
    if second_offset is not None:
        look_at = look_at + second_offset / 2.0
        span = float(np.linalg.norm(second_offset) + first.extent.max())  # both scenes, side to side
        back = max(back, 1.1 * span)
    return CameraView(look_at - forward * back + up * 0.3 * depth, look_at, up)


def through_gt_camera(geometry: TraceGeometry, offset: np.ndarray, aspect: float) -> CameraView:
    """At ``geometry``'s ground-truth camera (moved by its scene's ``offset``), the whole picture in view
    on a canvas of ``aspect`` (width / height), with a little margin."""
    pose = geometry.view_camera
    if pose is None:  # nothing to look through: the overview, at a common field of view
        view = overview(geometry)
        return CameraView(view.position + offset, view.look_at + offset, view.up, NO_CAMERA_FOV)
    rot = rotation(pose.wxyz)
    position = pose.position + offset
    k, layout = pose.intrinsics, geometry.trace.layout
    half_height = layout.height / (2.0 * k[1, 1])  # tan of the half field of view
    half_width = layout.width / (2.0 * k[0, 0])
    fit = max(half_height, half_width / max(aspect, 1e-3)) * 1.08
    return CameraView(
        position, position + rot[:, 2] * geometry.plane_distance * 2.0, -rot[:, 1], 2.0 * math.atan(fit)
    )


def move_camera(client, view: CameraView) -> None:
    """Put a viser client's camera at ``view`` in one message (its field of view too, when it has one)."""
    with client.atomic():
        client.camera.position = view.position
        client.camera.look_at = view.look_at
        client.camera.up_direction = view.up
        if view.fov is not None:
            client.camera.fov = view.fov


def _camera_rotation(geometry: TraceGeometry) -> np.ndarray:
    """(3, 3) camera -> cloud rotation of the picture's camera; the identity (the cloud frame taken as a
    camera frame) when the pair has none."""
    camera = geometry.view_camera
    return np.eye(3) if camera is None else rotation(camera.wxyz)


__all__ = ["CameraView", "move_camera", "overview", "place_scenes", "rotation", "through_gt_camera"]
