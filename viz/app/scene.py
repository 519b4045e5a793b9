"""The 3D scene of one checkpoint: per-stage geometry computed once per trace, handles updated in place.

:class:`TraceGeometry` turns a :class:`viz.trace.Trace` into what each stage draws (the same stages and
colours as :mod:`viz.record`): fragment colours, the picture with its overlays, batched match lines,
camera poses. :class:`CheckpointScene` owns the viser handles of one checkpoint under one scene-tree
root, created once; a new trace, a stage change or a patch click only assigns their properties, so
nothing is rebuilt and a stage change costs a few property updates.

The picture lies on the ground-truth frustum's image plane, at :data:`PLANE_FRACTION` of the fragment's
median depth, and is drawn ``texture_scale`` times larger than the image so that thin grid lines and
match dots stay visible: pixel ``u`` maps to texel ``(u + 0.5) * s - 0.5``, the resize convention of
:mod:`b23d.geometry`. Match lines run from the pixel lifted onto that plane to the 3D point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from b23d.geometry import apply_transform, backproject, invert_transform
from viz import colors
from viz.app.state import (
    BEST_NODES,
    COLOR_BY_HEIGHT,
    COLOR_BY_SCORE,
    COLOR_BY_STAGE,
    COLOR_BY_UNCERTAINTY,
    STAGES,
    PatchMatches,
    ray_to_pixel,
)

if TYPE_CHECKING:
    import viser

    from viz.trace import Trace

PLANE_FRACTION = 0.25  # image plane at this fraction of the fragment's median depth (as viz.record)
TEXTURE_WIDTH = 640  # textures are upscaled by an integer factor to at least this width
OVERLAY_ALPHA = 0.6  # of the variance and score overlays over the picture
SELECTED = np.array([255, 220, 0], dtype=np.uint8)  # the clicked patch and its best point patches
GRID = np.array([255, 255, 255], dtype=np.uint8)
SIDE_GAP = 0.3  # side-by-side comparison: gap between the two scenes, in scene widths
STAGE_COARSE, STAGE_FINE, STAGE_INLIERS, STAGE_POSE = 4, 5, 6, 7
SCORE_STAGE, VARIANCE_STAGE, FEATURE_STAGE = 3, 2, 1


@dataclass(frozen=True)
class CameraPose:
    """A camera placed in the cloud frame, as viser wants it."""

    cloud_to_camera: np.ndarray  # (4, 4)
    wxyz: np.ndarray  # (4,) camera -> cloud rotation
    position: np.ndarray  # (3,) camera centre in the cloud frame

    @classmethod
    def from_transform(cls, cloud_to_camera: np.ndarray) -> CameraPose:
        import viser.transforms as vtf

        camera_to_cloud = invert_transform(cloud_to_camera)
        return cls(
            np.asarray(cloud_to_camera, dtype=np.float64),
            vtf.SO3.from_matrix(camera_to_cloud[:3, :3]).wxyz,
            camera_to_cloud[:3, 3].copy(),
        )


@dataclass
class TraceGeometry:
    """Everything :class:`CheckpointScene` and the panels draw for one trace, per stage."""

    trace: Trace
    points: np.ndarray  # (N, 3) float32 cloud frame
    point_colors: dict[str, np.ndarray]  # colour mode / stage name -> (N, 3) uint8
    stage_textures: list[np.ndarray]  # per stage (Hs, Ws, 3) uint8; the variance stage at scale 0
    variance_textures: list[np.ndarray | None]  # per scale (Hs, Ws, 3) uint8, None: no uncertainty
    texture_scale: int
    plane_distance: float
    gt_camera: CameraPose
    est_camera: CameraPose | None
    coarse_segments: np.ndarray  # (K, 2, 3) float32 lifted patch centre -> node
    coarse_colors: np.ndarray  # (K, 2, 3) uint8 green correct / red wrong
    fine_segments: np.ndarray  # (F, 2, 3) float32 lifted pixel -> point
    fine_colors: np.ndarray  # (F, 2, 3) uint8
    centre: np.ndarray  # (3,) of the fragment and the ground-truth camera
    extent: np.ndarray  # (3,) their bounding-box size (1st to 99th percentile of the points)
    point_size: float  # world units, from the fragment's density
    node_scores: np.ndarray  # (M,) best final similarity per node, NaN for invalid nodes

    @classmethod
    def from_trace(cls, trace: Trace) -> TraceGeometry:
        layout, inputs = trace.layout, trace.inputs
        gt = CameraPose.from_transform(inputs.gt_pose)
        est = None if trace.pose.transform is None else CameraPose.from_transform(trace.pose.transform)
        camera_points = apply_transform(inputs.gt_pose, inputs.points.astype(np.float64))
        in_front = camera_points[:, 2] > 0
        median = float(np.median(camera_points[in_front, 2])) if in_front.any() else 1.0
        plane = max(PLANE_FRACTION * median, 0.05)
        scale = max(1, math.ceil(TEXTURE_WIDTH / layout.width))

        def lift(uv: np.ndarray) -> np.ndarray:
            uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
            on_plane = backproject(uv, np.full(len(uv), plane), inputs.intrinsics)
            return apply_transform(invert_transform(inputs.gt_pose), on_plane).astype(np.float32)

        coarse, fine = trace.coarse, trace.fine
        coarse_segments = np.stack(
            [lift(layout.token_centers[coarse.image_indices]), trace.patches.nodes[coarse.node_indices]], 1
        ).astype(np.float32)  # (K, 2, 3)
        fine_segments = np.stack([lift(fine.pixels), fine.points.astype(np.float32)], 1)  # (F, 2, 3)

        picture = _upscale(_picture(trace), scale, smooth=True)
        grids = [_draw_grid(picture, layout, s, scale) for s in range(layout.num_scales)]
        variance = [
            None if v is None else _blend(grids[s], _patch_colors(v, layout, s, scale)) for s, v in
            enumerate(trace.uhmm.variance_maps)
        ]  # fmt: skip
        stage_textures = [
            picture,
            _upscale(trace.backbone.image_colors, scale, smooth=False),
            variance[0] if variance[0] is not None else grids[0],
            _blend(grids[0], _best_score_colors(trace, scale)),
            _draw_boxes(picture, layout.token_boxes[coarse.image_indices], coarse.correct, scale),
            _draw_dots(picture, fine.pixels, fine.correct, scale),
            _draw_dots(picture, fine.pixels[trace.pose.inliers], fine.correct[trace.pose.inliers], scale),
        ]
        stage_textures.append(stage_textures[STAGE_INLIERS])

        node_scores = _node_best_scores(trace)
        neutral = np.broadcast_to(colors.NEUTRAL, inputs.points.shape).copy()
        point_colors = {
            COLOR_BY_HEIGHT: _height_colors(inputs.points),
            COLOR_BY_SCORE: _node_colors(trace, colors.similarity_colors(colors.normalize(node_scores))),
            COLOR_BY_UNCERTAINTY: _uncertainty_colors(trace),
            "neutral": neutral,
            "features": trace.backbone.point_colors,
        }
        # Framing: the fragment and the ground-truth camera. Not the estimate: a wrong one can be far off.
        low, high = np.percentile(inputs.points, 1, axis=0), np.percentile(inputs.points, 99, axis=0)
        low, high = np.minimum(low, gt.position), np.maximum(high, gt.position)
        extent = np.maximum(high - low, 1e-3)
        return cls(
            trace=trace,
            points=inputs.points.astype(np.float32),
            point_colors=point_colors,
            stage_textures=stage_textures,
            variance_textures=variance,
            texture_scale=scale,
            plane_distance=plane,
            gt_camera=gt,
            est_camera=est,
            coarse_segments=coarse_segments,
            coarse_colors=_segment_colors(coarse.correct),
            fine_segments=fine_segments,
            fine_colors=_segment_colors(fine.correct),
            centre=(low + high) / 2.0,
            extent=extent,
            point_size=float(np.linalg.norm(extent) / 400.0),
            node_scores=node_scores,
        )

    def stage_colors(self, stage: int, mode: str) -> np.ndarray:
        """(N, 3) uint8 fragment colours at ``stage`` in colour ``mode``."""
        if mode != COLOR_BY_STAGE:
            return self.point_colors[mode]
        by_stage = {
            FEATURE_STAGE: "features",
            VARIANCE_STAGE: COLOR_BY_UNCERTAINTY,
            SCORE_STAGE: COLOR_BY_SCORE,
        }
        return self.point_colors[by_stage.get(stage, "neutral")]

    def texture(self, stage: int, scale: int) -> np.ndarray:
        """(Hs, Ws, 3) uint8 picture with the overlays of ``stage`` (the variance stage at ``scale``)."""
        if stage == VARIANCE_STAGE and self.variance_textures[scale] is not None:
            return self.variance_textures[scale]
        return self.stage_textures[stage]

    def with_patch(self, texture: np.ndarray, token: int) -> np.ndarray:
        """A copy of ``texture`` with a box around image ``token``."""
        box = self.trace.layout.token_boxes[token : token + 1]
        return _draw_boxes(texture, box, None, self.texture_scale, color=SELECTED, thickness=2)

    def selection_colors(self, token: int) -> np.ndarray:
        """(N, 3) uint8 fragment coloured by each point's node similarity to image ``token``."""
        scores = self.trace.uhmm.scores[token].astype(np.float64)  # (M,)
        scores[~self.trace.patches.node_masks] = np.nan
        return _node_colors(self.trace, colors.similarity_colors(colors.normalize(scores)))

    def lift_tokens(self, tokens: np.ndarray) -> np.ndarray:
        """(n, 3) cloud-frame points of the token centres on the ground-truth image plane."""
        uv = self.trace.layout.token_centers[np.asarray(tokens, dtype=np.int64)]
        on_plane = backproject(uv, np.full(len(uv), self.plane_distance), self.trace.inputs.intrinsics)
        return apply_transform(invert_transform(self.trace.inputs.gt_pose), on_plane).astype(np.float32)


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
        self.coarse = scene.add_line_segments(
            f"{root}/coarse_matches", dummy_segments, colors.NEUTRAL, **lines
        )
        self.fine = scene.add_line_segments(f"{root}/fine_matches", dummy_segments, colors.NEUTRAL, **lines)
        self.inliers = scene.add_line_segments(f"{root}/inliers", dummy_segments, colors.NEUTRAL, **lines)
        self.selection = scene.add_line_segments(
            f"{root}/selected_patch_matches", dummy_segments, SELECTED, thickness=2.5,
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
        k = trace.inputs.intrinsics
        d = geometry.plane_distance
        self.fragment.points = geometry.points
        self.fragment.colors = geometry.point_colors["neutral"]
        self.fragment.point_size = geometry.point_size
        self.highlight.point_size = geometry.point_size * 3.0
        fov = 2.0 * math.atan(height / (2.0 * k[1, 1]))
        for frame, frustum, camera in (
            (self.gt_frame, self.gt_frustum, geometry.gt_camera),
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
        inliers = trace.pose.inliers
        _set_segments(self.inliers, geometry.fine_segments[inliers], geometry.fine_colors[inliers])
        self.title.position = tuple(geometry.centre - np.array([0.0, 0.6, 0.0]) * geometry.extent)
        self.frame.visible = True

    def set_title(self, title: str) -> None:
        """A label above the fragment naming the checkpoint ("" hides it)."""
        self.title.text = title
        self.title.visible = bool(title)

    def set_stage(self, stage: int, color_mode: str, scale: int, matches: PatchMatches | None = None) -> None:
        """Show ``stage``: fragment colours, the picture's overlay, which lines and cameras are visible."""
        geometry = self.geometry
        if geometry is None:
            return
        if not 0 <= stage < len(STAGES):
            raise ValueError(f"stage must be in 0..{len(STAGES) - 1}, got {stage}")
        self.coarse.visible = stage == STAGE_COARSE and len(geometry.coarse_segments) > 0
        self.fine.visible = stage == STAGE_FINE and len(geometry.fine_segments) > 0
        self.inliers.visible = stage >= STAGE_INLIERS and bool(geometry.trace.pose.inliers.any())
        self.est_frame.visible = stage == STAGE_POSE and geometry.est_camera is not None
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
        best = np.isin(trace.patches.point_to_node, matches.nodes)
        self.highlight.points = geometry.points[best] if best.any() else geometry.points[:1]
        self.highlight.visible = bool(best.any())
        start = geometry.lift_tokens(np.array([matches.token]))[0]
        nodes = trace.patches.nodes[matches.nodes]
        to_nodes = np.stack([np.broadcast_to(start, nodes.shape), nodes], 1)  # (k, 2, 3)
        node_colors = np.broadcast_to(SELECTED, to_nodes.shape)
        segments = np.concatenate([to_nodes, geometry.fine_segments[matches.fine]])
        segment_colors = np.concatenate([node_colors, geometry.fine_colors[matches.fine]])
        _set_segments(self.selection, segments, segment_colors)
        self.selection.visible = len(segments) > 0
        for i, label in enumerate(self.labels):
            if i < len(matches.nodes):
                label.text = f"#{i + 1} node {int(matches.nodes[i])}: {float(matches.scores[i]):.3f}"
                label.position = tuple(nodes[i])
            label.visible = i < len(matches.nodes)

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
        pose = geometry.gt_camera if camera == "gt" else geometry.est_camera
        if pose is None:
            return None
        origin = np.asarray(origin, dtype=np.float64) - self.offset  # world -> this scene's cloud frame
        uv = ray_to_pixel(
            origin, direction, pose.cloud_to_camera, geometry.trace.inputs.intrinsics, geometry.plane_distance
        )
        layout = geometry.trace.layout
        if uv is None or not (-0.5 <= uv[0] < layout.width - 0.5 and -0.5 <= uv[1] < layout.height - 0.5):
            return None
        return uv

    def _clicked(self, camera: str, event) -> None:
        if self._on_click is not None:
            self._on_click(self, camera, event.ray_origin, event.ray_direction)


# ----------------------------------------------------------------------------------- helpers


def _set_segments(handle, segments: np.ndarray, segment_colors: np.ndarray) -> None:
    """Replace a line-segment batch; an empty batch keeps one degenerate segment (viser needs N >= 1)."""
    if len(segments) == 0:
        segments = np.zeros((1, 2, 3), dtype=np.float32)
        segment_colors = np.zeros((1, 2, 3), dtype=np.uint8)
    handle.points = np.ascontiguousarray(segments, dtype=np.float32)
    handle.colors = np.ascontiguousarray(segment_colors, dtype=np.uint8)


def _segment_colors(correct: np.ndarray) -> np.ndarray:
    per_match = colors.correctness_colors(correct)  # (n, 3)
    return np.repeat(per_match[:, None], 2, axis=1)  # (n, 2, 3): both ends


def _picture(trace: Trace) -> np.ndarray:
    """(H, W, 3) uint8 colour picture, or the network's grayscale input stretched to 0-255."""
    if trace.inputs.rgb is not None:
        return trace.inputs.rgb
    gray = np.rint(colors.normalize(trace.inputs.image) * 255.0).astype(np.uint8)
    return np.repeat(gray[..., None], 3, axis=2)


def _upscale(image: np.ndarray, scale: int, *, smooth: bool) -> np.ndarray:
    if scale == 1:
        return np.ascontiguousarray(image)
    height, width = image.shape[:2]
    interpolation = cv2.INTER_LINEAR if smooth else cv2.INTER_NEAREST
    return cv2.resize(image, (width * scale, height * scale), interpolation=interpolation)


def _patch_colors(values: np.ndarray, layout, s: int, scale: int) -> np.ndarray:
    """(Hs, Ws, 3) uint8 Figure 1a colours of a (h_s, w_s) per-patch map, normalised per scale."""
    size = layout.patch_pixels(s) * scale
    rgb = colors.uncertainty_colors(colors.normalize(values))
    return np.repeat(np.repeat(rgb, size, axis=0), size, axis=1)


def _best_score_colors(trace: Trace, scale: int) -> np.ndarray:
    """(Hs, Ws, 3) uint8: each finest patch's best final similarity over the valid nodes."""
    layout, scores = trace.layout, trace.uhmm.scores
    valid = trace.patches.node_masks
    finest = scores[: layout.offsets[1], valid] if valid.any() else np.zeros((layout.offsets[1], 1))
    best = finest.max(axis=1).reshape(layout.grid_shapes[0])  # (h0, w0)
    size = layout.patch_pixels(0) * scale
    rgb = colors.similarity_colors(colors.normalize(best))
    return np.repeat(np.repeat(rgb, size, axis=0), size, axis=1)


def _blend(base: np.ndarray, overlay: np.ndarray, alpha: float = OVERLAY_ALPHA) -> np.ndarray:
    return cv2.addWeighted(overlay, alpha, base, 1.0 - alpha, 0.0)


def _draw_grid(texture: np.ndarray, layout, s: int, scale: int) -> np.ndarray:
    """A copy with the patch grid of scale ``s``: lines on the first texel row / column of each patch."""
    out = texture.copy()
    size = layout.patch_pixels(s) * scale
    out[::size] = (out[::size] // 2 + GRID // 2).astype(np.uint8)
    out[:, ::size] = (out[:, ::size] // 2 + GRID // 2).astype(np.uint8)
    return out


def _draw_boxes(
    texture: np.ndarray,
    boxes: np.ndarray,
    correct: np.ndarray | None,
    scale: int,
    *,
    color: np.ndarray | None = None,
    thickness: int = 1,
) -> np.ndarray:
    """A copy with rectangle outlines around (n, 4) ``[u0, v0, u1, v1)`` pixel-centre boxes."""
    out = texture.copy()
    box_colors = colors.correctness_colors(correct) if correct is not None else None
    for i, (u0, v0, u1, v1) in enumerate(np.asarray(boxes, dtype=np.int64)):
        rgb = color if box_colors is None else box_colors[i]
        top_left = (int(u0 * scale), int(v0 * scale))
        bottom_right = (int(u1 * scale) - 1, int(v1 * scale) - 1)
        cv2.rectangle(out, top_left, bottom_right, tuple(int(c) for c in rgb), thickness)
    return out


def _draw_dots(texture: np.ndarray, pixels: np.ndarray, correct: np.ndarray, scale: int) -> np.ndarray:
    """A copy with a square dot per (n, 2) pixel, green where ``correct`` else red (vectorised)."""
    out = texture.copy()
    if len(pixels) == 0:
        return out
    height, width = out.shape[:2]
    centres = np.rint((np.asarray(pixels, dtype=np.float64) + 0.5) * scale - 0.5).astype(np.int64)
    radius = max(1, scale // 2 + 1)
    offsets = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(offsets, offsets)
    u = np.clip(centres[:, 0, None] + du.ravel(), 0, width - 1)  # (n, (2r+1)^2)
    v = np.clip(centres[:, 1, None] + dv.ravel(), 0, height - 1)
    dot_colors = colors.correctness_colors(correct)
    out[v, u] = dot_colors[:, None]
    return out


def _node_best_scores(trace: Trace) -> np.ndarray:
    """(M,) each valid node's best final similarity over all image tokens; NaN for invalid nodes."""
    scores = trace.uhmm.scores
    best = scores.max(axis=0).astype(np.float64) if scores.size else np.zeros(scores.shape[1])
    best[~trace.patches.node_masks] = np.nan
    return best


def _node_colors(trace: Trace, node_colors: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: each point takes its node's colour; points in no patch are neutral."""
    table = np.concatenate([node_colors, colors.NEUTRAL[None]])  # index -1 -> neutral
    return table[trace.patches.point_to_node]


def _uncertainty_colors(trace: Trace) -> np.ndarray:
    """(N, 3) uint8: the Figure 1a colour of the image patch each point's node is best matched to."""
    from viz.record import node_variance

    values = np.append(node_variance(trace), np.nan)  # index -1 (no patch) -> NaN -> neutral
    return colors.uncertainty_colors(values[trace.patches.point_to_node])


def _height_colors(points: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 viridis by height: -y of the cloud frame (a camera frame, y down)."""
    height = -np.asarray(points, dtype=np.float64)[:, 1]
    low, high = np.percentile(height, [2, 98]) if len(height) else (0.0, 1.0)
    t = colors.normalize(height, float(low), float(high))
    bgr = cv2.applyColorMap(np.rint(t * 255).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0]
    return bgr[:, ::-1].copy()


__all__ = ["PLANE_FRACTION", "CameraPose", "CheckpointScene", "TraceGeometry"]
