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

from viz.app.scene import SIDE_GAP

if TYPE_CHECKING:
    from viz.app.scene import CheckpointScene, TraceGeometry


OVERVIEW_FOV = math.radians(50.0)  # vertical; the overview sets it (look-through narrows it)
FIT_MARGIN = 1.15  # the overview leaves this much room around what it fits
FIT_POINTS = 4000  # of the fragment's points, enough to find its outline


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


def overview(
    drawn: list[tuple[TraceGeometry, np.ndarray]], aspect: float, *, estimate: bool = False
) -> CameraView:
    """From behind and above the picture's camera, just far enough back that everything drawn fits a
    canvas of ``aspect`` (width / height) at :data:`OVERVIEW_FOV`.

    drawn: (geometry, scene offset) of each scene on screen, A first (its camera sets the direction).
    estimate: fit the estimated cameras too (the pose stage shows them).

    A fixed distance (1.8 median depths) left the estimated camera off-screen and cut the match lines at
    the right edge; side by side, each scene filled about a quarter of the canvas.
    """
    first = drawn[0][0]
    rot = _camera_rotation(first)
    forward, up = rot[:, 2], -rot[:, 1]
    direction = _unit(1.8 * forward - 0.3 * up)  # over the camera's shoulder, a little from above
    right = _unit(np.cross(direction, up))
    screen_up = np.cross(right, direction)
    points = np.concatenate([_drawn_points(g, estimate) + offset for g, offset in drawn])  # (P, 3)
    centre = (points.min(0) + points.max(0)) / 2.0
    rel = points - centre
    x, y, z = rel @ right, rel @ screen_up, rel @ direction
    tan_v = math.tan(OVERVIEW_FOV / 2.0) / FIT_MARGIN
    tan_h = tan_v * max(aspect, 1e-3)
    # The nearest distance at which every point is inside the view: |x| <= tan_h * (distance + z), ...
    distance = float(np.max(np.maximum(np.abs(x) / tan_h, np.abs(y) / tan_v) - z))
    distance = max(distance, float(np.max(-z)) + 0.05 * float(np.ptp(z) + 1e-3))
    return CameraView(centre - direction * distance, centre, screen_up, OVERVIEW_FOV)


def _drawn_points(geometry: TraceGeometry, estimate: bool) -> np.ndarray:
    """(P, 3) what a view must keep in sight: the fragment (at most FIT_POINTS of its points, clipped
    to their 1st-99th percentiles so stray points do not shrink it) and the cameras drawn."""
    points = geometry.points[:: max(1, len(geometry.points) // FIT_POINTS)].astype(np.float64)
    if len(points):
        low, high = np.percentile(points, [1, 99], axis=0)
        points = np.clip(points, low, high)
    cameras = [geometry.view_camera] + ([geometry.est_camera] if estimate else [])
    positions = np.array([c.position for c in cameras if c is not None], dtype=np.float64).reshape(-1, 3)
    drawn = np.concatenate([points.reshape(-1, 3), positions])
    return drawn if len(drawn) else np.zeros((1, 3))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def through_gt_camera(geometry: TraceGeometry, offset: np.ndarray, aspect: float) -> CameraView:
    """At ``geometry``'s ground-truth camera (moved by its scene's ``offset``), the whole picture in view
    on a canvas of ``aspect`` (width / height), with a little margin."""
    pose = geometry.view_camera
    if pose is None:  # nothing to look through: the overview
        return overview([(geometry, offset)], aspect)
    rot = rotation(pose.wxyz)
    position = pose.position + offset
    k, layout = pose.intrinsics, geometry.trace.layout
    half_height = layout.height / (2.0 * k[1, 1])  # tan of the half field of view
    half_width = layout.width / (2.0 * k[0, 0])
    fit = max(half_height, half_width / max(aspect, 1e-3)) * 1.08
    return CameraView(
        position, position + rot[:, 2] * geometry.plane_distance * 2.0, -rot[:, 1], 2.0 * math.atan(fit)
    )


class Framing:
    """Where the app last put each tab's camera with :func:`overview`, so that a canvas that changes
    shape under an untouched view is framed again for its new aspect: the panels dock after a tab's
    first camera message, and the first view, fitted to the whole window, differed from "Reset view"."""

    def __init__(self) -> None:
        self._views: dict[int, tuple[float, np.ndarray]] = {}  # client id -> (aspect, _distances)

    def moved(self, client, view: CameraView) -> None:
        self._views[client.client_id] = (client.camera.aspect, _distances(view.position, view.look_at))

    def resized(self, client) -> bool:
        """Whether ``client``'s canvas changed shape while its camera stayed where the app put it."""
        if (last := self._views.get(client.client_id)) is None:
            return False
        aspect, distances = last
        camera = client.camera
        # Compared by distances, which a turn of the whole frame keeps: a tab's first camera reports can
        # come in a frame turned by the scene's up direction (about half the cold launches of a 2nd tab),
        # and compared coordinate by coordinate they read as the user's move, so the docked canvas kept
        # the view fitted to the whole window.
        untouched = np.allclose(_distances(camera.position, camera.look_at), distances, rtol=1e-3, atol=1e-6)
        return untouched and abs(camera.aspect - aspect) > 0.01 * aspect


def _distances(position, look_at) -> np.ndarray:
    """(3,) |position|, |look_at| and |position - look_at|: a camera placement up to a turn of the frame."""
    position, look_at = np.asarray(position, dtype=np.float64), np.asarray(look_at, dtype=np.float64)
    return np.array([np.linalg.norm(position), np.linalg.norm(look_at), np.linalg.norm(position - look_at)])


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


__all__ = [
    "CameraView",
    "Framing",
    "move_camera",
    "overview",
    "place_scenes",
    "rotation",
    "through_gt_camera",
]
