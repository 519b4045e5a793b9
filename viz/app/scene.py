"""The 3D scene of one checkpoint: per-stage geometry computed once per trace, handles updated in place.

:class:`TraceGeometry` turns a :class:`viz.trace.trace.Trace` into what each stage draws (the same stages and
colours as :mod:`viz.rerun.record`): fragment colours, the picture with its overlays, batched match lines,
camera poses. :class:`CheckpointScene` owns the viser handles of one checkpoint under one scene-tree
root, created once; a new trace, a stage change or a patch click only assigns their properties, so
nothing is rebuilt and a stage change costs a few property updates.

The picture lies on the ground-truth frustum's image plane (for a pair without a ground-truth pose, the
estimated camera's; with neither it has no place in 3D and is shown in the Image panel only), at
:data:`PLANE_FRACTION` of the fragment's median depth, and is drawn ``texture_scale`` times larger than
the image so that thin grid lines and match dots stay visible: pixel ``u`` maps to texel
``(u + 0.5) * s - 0.5``, the resize convention of :mod:`b23d.geometry`. Match lines run from the pixel
lifted onto that plane to the 3D point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from b23d.geometry import apply_transform, backproject, invert_transform
from viz.app import textures
from viz.app.state import (
    BEST_NODES,
    COLOR_BY_HEIGHT,
    COLOR_BY_SCORE,
    COLOR_BY_STAGE,
    COLOR_BY_UNCERTAINTY,
    PatchMatches,
    ray_to_pixel,
)
from viz.trace import colors
from viz.trace.stages import COARSE, FEATURES, FINE, INLIERS, POSE, SCORES, VARIANCE, VIEW_STAGES

if TYPE_CHECKING:
    import viser

    from viz.trace.trace import Trace

PLANE_FRACTION = 0.25  # image plane at this fraction of the fragment's median depth (as viz.rerun.record)
TEXTURE_WIDTH = 640  # textures are upscaled by an integer factor to at least this width
SELECTED = textures.SELECTED  # the clicked patch and its best point patches
SIDE_GAP = 0.3  # side-by-side comparison: gap between the two scenes, in scene widths
# Looking through the camera, points are at most this many image pixels wide at the 5th percentile of
# their depth: at the overview's size the nearest points were big squares over the picture.
THROUGH_POINT_PIXELS = 2.0
LABEL_GAP = 0.06  # of the fragment's diagonal: the least distance between two best-patch labels


@dataclass(frozen=True)
class CameraPose:
    """A camera placed in the cloud frame, as viser wants it."""

    cloud_to_camera: np.ndarray  # (4, 4)
    wxyz: np.ndarray  # (4,) camera -> cloud rotation
    position: np.ndarray  # (3,) camera centre in the cloud frame
    intrinsics: np.ndarray  # (3, 3) float64 the pair's pinhole (both cameras share it)

    @classmethod
    def from_transform(cls, cloud_to_camera: np.ndarray, intrinsics: np.ndarray) -> CameraPose:
        import viser.transforms as vtf

        camera_to_cloud = invert_transform(cloud_to_camera)
        return cls(
            np.asarray(cloud_to_camera, dtype=np.float64),
            vtf.SO3.from_matrix(camera_to_cloud[:3, :3]).wxyz,
            camera_to_cloud[:3, 3].copy(),
            np.asarray(intrinsics, dtype=np.float64),
        )


@dataclass
class TraceGeometry:
    """Everything :class:`CheckpointScene` and the panels draw for one trace, per stage."""

    trace: Trace
    points: np.ndarray  # (N, 3) float32 cloud frame
    point_colors: dict[str, np.ndarray]  # colour mode / stage name -> (N, 3) uint8
    stage_textures: list[np.ndarray]  # per stage (Hs, Ws, 3) uint8; the variance stage at scale 0
    variance_textures: list[np.ndarray | None]  # per scale (Hs, Ws, 3) uint8, None: no per-patch variance
    texture_scale: int
    plane_distance: float
    gt_camera: CameraPose | None  # None: the pair has no ground-truth pose
    est_camera: CameraPose | None
    view_camera: CameraPose | None  # the picture's camera: the ground truth, else the estimate
    coarse_segments: np.ndarray  # (K, 2, 3) float32 lifted patch centre -> node
    coarse_colors: np.ndarray  # (K, 2, 3) uint8 green correct / red wrong, or by score (no ground truth)
    fine_segments: np.ndarray  # (F, 2, 3) float32 lifted pixel -> point
    fine_colors: np.ndarray  # (F, 2, 3) uint8
    centre: np.ndarray  # (3,) of the fragment and the picture's camera
    extent: np.ndarray  # (3,) their bounding-box size (1st to 99th percentile of the points)
    point_size: float  # world units, from the fragment's density
    through_point_size: float  # world units, looking through the picture's camera (THROUGH_POINT_PIXELS)
    node_scores: np.ndarray  # (M,) best final similarity per node, NaN for invalid nodes
    sha256: str = ""  # the content digest of the checkpoint the trace ran, once the app files it

    @classmethod
    def from_trace(cls, trace: Trace) -> TraceGeometry:
        layout, output = trace.layout, trace.output
        intrinsics = np.asarray(trace.sample.intrinsics, dtype=np.float64)
        gt_pose, view_pose = trace.gt_pose, trace.view_pose
        gt = None if gt_pose is None else CameraPose.from_transform(gt_pose, intrinsics)
        est = None if output.pose is None else CameraPose.from_transform(output.pose, intrinsics)
        view = gt if gt is not None else est
        points = trace.points
        median, near = 1.0, math.inf
        if view_pose is not None:
            camera_points = apply_transform(view_pose, points.astype(np.float64))
            in_front = camera_points[:, 2] > 0
            if in_front.any():
                median, near = np.percentile(camera_points[in_front, 2], [50, 5]).tolist()
        plane = max(PLANE_FRACTION * median, 0.05)
        scale = max(1, math.ceil(TEXTURE_WIDTH / layout.width))
        coarse, fine = output.coarse, output.fine
        nodes = trace.nodes[coarse.node_indices].astype(np.float32)  # (K, 3)

        def lift(uv: np.ndarray, ends: np.ndarray) -> np.ndarray:
            """Pixels onto the picture's plane; without a camera, the lines' 3D ends (never drawn)."""
            if view_pose is None:
                return ends
            uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
            on_plane = backproject(uv, np.full(len(uv), plane), intrinsics)
            return apply_transform(invert_transform(view_pose), on_plane).astype(np.float32)

        inliers = trace.ransac_inliers
        coarse_colors, fine_colors = trace.match_colors("coarse"), trace.match_colors("fine")
        coarse_segments = np.stack(
            [lift(layout.token_centers[coarse.image_indices], nodes), nodes], 1
        ).astype(np.float32)  # (K, 2, 3)
        fine_points = fine.points.astype(np.float32).reshape(-1, 3)
        fine_segments = np.stack([lift(fine.pixels, fine_points), fine_points], 1)  # (F, 2, 3)

        picture = textures.upscale(trace.picture, scale, smooth=True)
        grids = [textures.draw_grid(picture, layout, s, scale) for s in range(layout.num_scales)]
        # Per-patch maps only: one variance for a whole level (the released code's) has no map to draw.
        patch_maps = [trace.patch_variance(s) for s in range(layout.num_scales)]
        variance = [
            None if v is None else textures.blend(grids[s], textures.patch_colors(v, layout, s, scale))
            for s, v in enumerate(patch_maps)
        ]
        stage_textures = [
            picture,
            textures.upscale(trace.colors.image, scale, smooth=False),
            variance[0] if variance[0] is not None else grids[0],
            textures.blend(grids[0], textures.best_score_colors(trace, scale)),
            textures.draw_boxes(
                picture, layout.token_boxes[coarse.image_indices], None, scale, item_colors=coarse_colors
            ),
            textures.draw_dots(picture, fine.pixels, None, scale, item_colors=fine_colors),
            textures.draw_dots(picture, fine.pixels[inliers], None, scale, item_colors=fine_colors[inliers]),
        ]
        stage_textures.append(stage_textures[INLIERS])

        node_scores = _node_best_scores(trace)
        neutral = np.broadcast_to(colors.NEUTRAL, points.shape).copy()
        point_colors = {
            COLOR_BY_HEIGHT: _height_colors(points),
            COLOR_BY_SCORE: _node_colors(trace, colors.similarity_colors(colors.normalize(node_scores))),
            COLOR_BY_UNCERTAINTY: trace.point_variance_colors(),
            "neutral": neutral,
            "features": trace.colors.points,
        }
        # Framing: the fragment and the picture's camera. Not an estimate beside the ground truth: a wrong
        # one can be far off.
        low, high = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
        if view is not None:
            low, high = np.minimum(low, view.position), np.maximum(high, view.position)
        extent = np.maximum(high - low, 1e-3)
        point_size = float(np.linalg.norm(extent) / 400.0)
        return cls(
            trace=trace,
            points=points.astype(np.float32),
            point_colors=point_colors,
            stage_textures=stage_textures,
            variance_textures=variance,
            texture_scale=scale,
            plane_distance=plane,
            gt_camera=gt,
            est_camera=est,
            view_camera=view,
            coarse_segments=coarse_segments,
            coarse_colors=_segment_colors(coarse_colors),
            fine_segments=fine_segments,
            fine_colors=_segment_colors(fine_colors),
            centre=(low + high) / 2.0,
            extent=extent,
            point_size=point_size,
            through_point_size=min(point_size, THROUGH_POINT_PIXELS * near / float(intrinsics[0, 0])),
            node_scores=node_scores,
        )

    def stage_colors(self, stage: int, mode: str) -> np.ndarray:
        """(N, 3) uint8 fragment colours at ``stage`` in colour ``mode``."""
        if mode != COLOR_BY_STAGE:
            return self.point_colors[mode]
        by_stage = {
            FEATURES: "features",
            VARIANCE: COLOR_BY_UNCERTAINTY,
            SCORES: COLOR_BY_SCORE,
        }
        return self.point_colors[by_stage.get(stage, "neutral")]

    def texture(self, stage: int, scale: int) -> np.ndarray:
        """(Hs, Ws, 3) uint8 picture with the overlays of ``stage`` (the variance stage at ``scale``)."""
        if stage == VARIANCE and self.variance_textures[scale] is not None:
            return self.variance_textures[scale]
        return self.stage_textures[stage]

    def with_patch(self, texture: np.ndarray, token: int) -> np.ndarray:
        """A copy of ``texture`` with a box around image ``token``."""
        box = self.trace.layout.token_boxes[token : token + 1]
        return textures.draw_boxes(texture, box, None, self.texture_scale, color=SELECTED, thickness=2)

    def selection_colors(self, token: int) -> np.ndarray:
        """(N, 3) uint8 fragment coloured by each point's node similarity to image ``token``."""
        scores = self.trace.output.uhmm.scores[token].astype(np.float64)  # (M,)
        scores[~self.trace.node_masks] = np.nan
        return _node_colors(self.trace, colors.similarity_colors(colors.normalize(scores)))

    def lift_tokens(self, tokens: np.ndarray) -> np.ndarray:
        """(n, 3) cloud-frame points of the token centres on the picture's image plane (needs a camera)."""
        if self.view_camera is None:
            raise ValueError("lift_tokens: the pair has no camera to place the picture with")
        uv = self.trace.layout.token_centers[np.asarray(tokens, dtype=np.int64)]
        on_plane = backproject(uv, np.full(len(uv), self.plane_distance), self.view_camera.intrinsics)
        return apply_transform(invert_transform(self.view_camera.cloud_to_camera), on_plane).astype(
            np.float32
        )


@dataclass
class Shown:
    """What one checkpoint scene of a session currently holds."""

    checkpoint: int | None = None
    pair: int | None = None
    geometry: TraceGeometry | None = None
    matches: PatchMatches | None = None
    # The geometry is the previous view's, kept on screen until (checkpoint, pair)'s trace is drawn:
    # blanking the view while the worker is busy elsewhere left nothing to look at for seconds.
    kept: bool = False


class CheckpointScene:
    """The viser handles of one checkpoint's scene under ``root``; created once, updated in place.

    Args:
        scene: the server's scene API.
        root: scene-tree root of this checkpoint ("/a", "/b").
        on_click: called with (this scene, camera name "gt" / "est", ray origin, ray direction) when the
            image plane or a frustum is clicked; rays are in world coordinates.
    """

    def __init__(self, scene: viser.SceneApi, root: str, on_click=None) -> None:
        self.root = root
        self.geometry: TraceGeometry | None = None
        self.offset = np.zeros(3)
        self._on_click = on_click
        dummy_points = np.zeros((1, 3), dtype=np.float32)
        dummy_segments = np.zeros((1, 2, 3), dtype=np.float32)
        blank = np.zeros((2, 2, 3), dtype=np.uint8)
        self.frame = scene.add_frame(root, show_axes=False, visible=False)
        self.fragment = scene.add_point_cloud(
            f"{root}/fragment", dummy_points, colors.NEUTRAL, point_size=0.01, precision="float32",
            point_shading="flat",
        )  # fmt: skip
        self.highlight = scene.add_point_cloud(
            f"{root}/best_patches", dummy_points, SELECTED, point_size=0.02, precision="float32",
            point_shading="flat", visible=False,
        )  # fmt: skip
        self.gt_frame = scene.add_frame(f"{root}/gt_camera", show_axes=False)
        self.gt_frustum = scene.add_camera_frustum(
            f"{root}/gt_camera/frustum", fov=1.0, aspect=4 / 3, color=tuple(colors.GT_CAMERA),
            thickness=2.0, thickness_units="screen",
        )  # fmt: skip
        self.image_plane = scene.add_image(f"{root}/gt_camera/image", blank, 1.0, 1.0, format="jpeg")
        self.est_frame = scene.add_frame(f"{root}/est_camera", show_axes=False, visible=False)
        self.est_frustum = scene.add_camera_frustum(
            f"{root}/est_camera/frustum", fov=1.0, aspect=4 / 3, color=tuple(colors.EST_CAMERA),
            thickness=2.0, thickness_units="screen", image=blank, format="jpeg",
        )  # fmt: skip
        lines = dict(thickness=1.5, thickness_units="screen", visible=False)
        # Per-vertex colours from the start: viser's browser client keeps a line batch's material, and one
        # made with a single colour never shows vertex colours set later (scene B's lines stayed grey).
        neutral, selected = _segment_colors(colors.NEUTRAL), _segment_colors(SELECTED)
        self.coarse = scene.add_line_segments(f"{root}/coarse_matches", dummy_segments, neutral, **lines)
        self.fine = scene.add_line_segments(f"{root}/fine_matches", dummy_segments, neutral, **lines)
        self.inliers = scene.add_line_segments(f"{root}/inliers", dummy_segments, neutral, **lines)
        self.selection = scene.add_line_segments(
            f"{root}/selected_patch_matches", dummy_segments, selected, thickness=2.5,
            thickness_units="screen", visible=False,
        )  # fmt: skip
        self.labels = [
            scene.add_label(f"{root}/best_patches/label_{i}", "", visible=False) for i in range(BEST_NODES)
        ]
        self.title = scene.add_label(f"{root}/title", "", visible=False)
        for handle, camera in (
            (self.image_plane, "gt"),
            (self.gt_frustum, "gt"),
            (self.est_frustum, "est"),
        ):
            handle.on_click(lambda event, camera=camera: self._clicked(camera, event))
        self.texture: np.ndarray = blank  # what the image plane shows now

    # ----------------------------------------------------------------------------------- updates

    def show(self, geometry: TraceGeometry) -> None:
        """Put a new trace on screen (the stage is set separately with :meth:`set_stage`)."""
        self.geometry = geometry
        trace = geometry.trace
        height, width = trace.layout.height, trace.layout.width
        k = np.asarray(trace.sample.intrinsics, dtype=np.float64)
        d = geometry.plane_distance
        self.fragment.points = geometry.points
        self.fragment.colors = geometry.point_colors["neutral"]
        self.fragment.point_size = geometry.point_size
        self.highlight.point_size = geometry.point_size * 3.0
        fov = 2.0 * math.atan(height / (2.0 * k[1, 1]))
        # The picture hangs in the ground-truth camera's frame: without a ground truth that frame sits at
        # the estimate with its own frustum hidden (nothing drawn where the truth is unknown).
        self.gt_frame.visible = geometry.view_camera is not None
        self.gt_frustum.visible = geometry.gt_camera is not None
        for frame, frustum, camera in (
            (self.gt_frame, self.gt_frustum, geometry.view_camera),
            (self.est_frame, self.est_frustum, geometry.est_camera),
        ):
            if camera is None:
                continue
            frame.wxyz, frame.position = camera.wxyz, camera.position
            frustum.fov, frustum.aspect = fov, width / height
            frustum.scale = d / frustum.compute_canonical_frustum_size()[2]
        self.est_frustum.image = geometry.stage_textures[0]
        # The picture spans pixel edges -0.5 .. W - 0.5 at depth d, centred where its middle projects.
        centre = backproject(np.array([[(width - 1) / 2.0, (height - 1) / 2.0]]), np.array([d]), k)[0]
        self.image_plane.position = tuple(centre)
        self.image_plane.render_width = width / k[0, 0] * d
        self.image_plane.render_height = height / k[1, 1] * d
        _set_segments(self.coarse, geometry.coarse_segments, geometry.coarse_colors)
        _set_segments(self.fine, geometry.fine_segments, geometry.fine_colors)
        inliers = trace.ransac_inliers
        _set_segments(self.inliers, geometry.fine_segments[inliers], geometry.fine_colors[inliers])
        self.title.position = tuple(geometry.centre - np.array([0.0, 0.6, 0.0]) * geometry.extent)
        self.frame.visible = True

    def looking_through(self, through: bool) -> None:
        """Set up for a look through the picture's camera, or for the overview. Through it, points are
        small (near ones covered the picture) and the estimated frustum shows no picture: at the pose
        stage it drew the photo a second time, offset by the pose error."""
        if self.geometry is not None:
            size = self.geometry.through_point_size if through else self.geometry.point_size
            self.fragment.point_size, self.highlight.point_size = size, size * 3.0
            self.est_frustum.image = None if through else self.geometry.stage_textures[0]

    def set_title(self, title: str) -> None:
        """A label above the fragment naming the checkpoint ("" hides it)."""
        self.title.text = title
        self.title.visible = bool(title)

    def set_stage(self, stage: int, color_mode: str, scale: int, matches: PatchMatches | None = None) -> None:
        """Show ``stage``: fragment colours, the picture's overlay, which lines and cameras are visible."""
        geometry = self.geometry
        if geometry is None:
            return
        if not 0 <= stage < len(VIEW_STAGES):
            raise ValueError(f"stage must be in 0..{len(VIEW_STAGES) - 1}, got {stage}")
        placed = geometry.view_camera is not None  # match lines start on the picture's plane
        self.coarse.visible = placed and stage == COARSE and len(geometry.coarse_segments) > 0
        self.fine.visible = placed and stage == FINE and len(geometry.fine_segments) > 0
        self.inliers.visible = placed and stage >= INLIERS and bool(geometry.trace.ransac_inliers.any())
        self.est_frame.visible = stage == POSE and geometry.est_camera is not None
        self.select(matches, stage=stage, color_mode=color_mode, scale=scale)

    def select(self, matches: PatchMatches | None, *, stage: int, color_mode: str, scale: int) -> None:
        """Highlight a clicked patch: its best point patches with their scores, and its fine matches."""
        geometry = self.geometry
        if geometry is None:
            return
        texture = geometry.texture(stage, scale)
        if matches is None:
            self.fragment.colors = geometry.stage_colors(stage, color_mode)
            self.highlight.visible = self.selection.visible = False
            for label in self.labels:
                label.visible = False
            self.texture = texture
            self.image_plane.image = texture
            return
        trace = geometry.trace
        self.texture = geometry.with_patch(texture, matches.token)
        self.image_plane.image = self.texture
        self.fragment.colors = geometry.selection_colors(matches.token)
        best = np.isin(trace.point_to_node, matches.nodes)
        self.highlight.points = geometry.points[best] if best.any() else geometry.points[:1]
        self.highlight.visible = bool(best.any())
        nodes = trace.nodes[matches.nodes]
        if geometry.view_camera is None:  # no picture in 3D for the lines to start from
            self.selection.visible = False
        else:
            start = geometry.lift_tokens(np.array([matches.token]))[0]
            to_nodes = np.stack([np.broadcast_to(start, nodes.shape), nodes], 1)  # (k, 2, 3)
            node_colors = np.broadcast_to(SELECTED, to_nodes.shape)
            segments = np.concatenate([to_nodes, geometry.fine_segments[matches.fine]])
            segment_colors = np.concatenate([node_colors, geometry.fine_colors[matches.fine]])
            _set_segments(self.selection, segments, segment_colors)
            self.selection.visible = len(segments) > 0
        labelled = _spread_out(nodes, LABEL_GAP * float(np.linalg.norm(geometry.extent)))
        for i, label in enumerate(self.labels):
            if i in labelled:
                label.text = f"#{i + 1} {float(matches.scores[i]):.2f}"
                label.position = tuple(nodes[i])
            label.visible = i in labelled

    def place(self, offset: np.ndarray, visible: bool) -> None:
        """Move this scene by ``offset`` (side by side) and show or hide it (toggle)."""
        self.offset = np.asarray(offset, dtype=np.float64)
        self.frame.position = tuple(self.offset)
        self.frame.visible = visible and self.geometry is not None

    def hide(self) -> None:
        self.frame.visible = False

    # ------------------------------------------------------------------------------------ clicks

    def pixel_from_ray(self, camera: str, origin, direction) -> np.ndarray | None:
        """(2,) pixel of the clicked camera's image where a world-space ray meets its image plane."""
        geometry = self.geometry
        if geometry is None:
            return None
        pose = geometry.view_camera if camera == "gt" else geometry.est_camera
        if pose is None:
            return None
        origin = np.asarray(origin, dtype=np.float64) - self.offset  # world -> this scene's cloud frame
        uv = ray_to_pixel(origin, direction, pose.cloud_to_camera, pose.intrinsics, geometry.plane_distance)
        layout = geometry.trace.layout
        if uv is None or not (-0.5 <= uv[0] < layout.width - 0.5 and -0.5 <= uv[1] < layout.height - 0.5):
            return None
        return uv

    def _clicked(self, camera: str, event) -> None:
        if self._on_click is not None:
            self._on_click(self, camera, event.ray_origin, event.ray_direction)


# ----------------------------------------------------------------------------------- helpers


def _spread_out(positions: np.ndarray, gap: float) -> set[int]:
    """Indices of ``positions`` (K, 3), best first, that keep ``gap`` from every better one kept: the
    labels of the top-5 best patches piled up into unreadable text where patches are neighbours (the
    Scores tab lists all five)."""
    kept: list[int] = []
    for i, position in enumerate(positions):
        if all(np.linalg.norm(position - positions[j]) >= gap for j in kept):
            kept.append(i)
    return set(kept)


def _set_segments(handle, segments: np.ndarray, segment_colors: np.ndarray) -> None:
    """Replace a line-segment batch; an empty batch keeps one degenerate segment (viser needs N >= 1)."""
    if len(segments) == 0:
        segments = np.zeros((1, 2, 3), dtype=np.float32)
        segment_colors = np.zeros((1, 2, 3), dtype=np.uint8)
    handle.points = np.ascontiguousarray(segments, dtype=np.float32)
    handle.colors = np.ascontiguousarray(segment_colors, dtype=np.uint8)


def _segment_colors(per_match: np.ndarray) -> np.ndarray:
    """(n, 2, 3) uint8: each match's (n, 3) colour at both ends of its line."""
    return np.repeat(np.asarray(per_match, dtype=np.uint8).reshape(-1, 1, 3), 2, axis=1)


def _node_best_scores(trace: Trace) -> np.ndarray:
    """(M,) each valid node's best final similarity over all image tokens; NaN for invalid nodes."""
    scores = trace.output.uhmm.scores
    best = scores.max(axis=0).astype(np.float64) if scores.size else np.zeros(scores.shape[1])
    best[~trace.node_masks] = np.nan
    return best


def _node_colors(trace: Trace, node_colors: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: each point takes its node's colour; points in no patch are neutral."""
    table = np.concatenate([node_colors, colors.NEUTRAL[None]])  # index -1 -> neutral
    return table[trace.point_to_node]


def _height_colors(points: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 viridis by height: -y of the cloud frame (a camera frame, y down)."""
    height = -np.asarray(points, dtype=np.float64)[:, 1]
    low, high = np.percentile(height, [2, 98]) if len(height) else (0.0, 1.0)
    t = colors.normalize(height, float(low), float(high))
    bgr = cv2.applyColorMap(np.rint(t * 255).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]
    return bgr[:, ::-1].copy()


__all__ = ["PLANE_FRACTION", "CameraPose", "CheckpointScene", "Shown", "TraceGeometry"]
