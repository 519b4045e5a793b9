"""Per-pair Rerun recordings: scrub the ``stage`` timeline to walk through B2-3Dnet on one pair.

``python -m viz record --checkpoint CK --data DIR --pair I [--out FILE.rrd]`` (or ``--trace FILE``,
:mod:`viz.cli.record`) writes one recording per (pair, checkpoint). Stages (the ``stage`` sequence timeline):

0. inputs: picture, depth, fragment, ground-truth camera frustum with the picture;
1. backbone: fine image and point features as PCA colours (one PCA for both modalities);
2. per-scale variance maps over the picture with the patch grid, green (certain) -> yellow -> red
   (uncertain) as in Figure 1a, normalised per scale; fragment points coloured by the variance of the
   image patch their node is matched to (its best coarse match);
3. the initial score maps and the final one (tensors, image tokens x point nodes), and the best final
   similarity of every finest-scale patch over the picture;
4. coarse matches, 5. fine matches, 6. RANSAC inliers: green = correct, red = wrong under the ground
   truth (:mod:`viz.trace.correctness`). In 2D each match is a line from its pixel (patch centre) to where the
   ground truth projects its point (node); in 3D a line from the pixel lifted onto the ground-truth
   frustum's image plane to the 3D point. Each set is one batch entity;
7. the estimated camera frustum next to the ground-truth one, and the pair's metrics.

A pair without ground truth (your own photo and scan, :mod:`viz.trace.user_inputs`) is recorded with what is
known: matches coloured by score instead of correctness (blue -> yellow,
:meth:`viz.trace.trace.Trace.match_colors`, the story says so), the picture on the estimated camera when there
is no ground-truth pose, 2D lines to where that camera projects the point, no depth image, and only the
metrics that can be computed.

Frames: the 3D view is the fragment's (cloud) frame; cameras are placed with the inverse of their
cloud -> camera transforms. Rerun puts pixel centres at half-integers, the project at integers
(:mod:`b23d.geometry`): 2D positions get ``+0.5`` and the pinhole's principal point likewise.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from b23d.fileio import atomic_write
from b23d.geometry import apply_transform, backproject, invert_transform, project
from viz.trace import colors
from viz.trace.stages import VIEW_STAGES as STAGES
from viz.trace.trace import Trace

APPLICATION_ID = "b23d"
OVERLAY_ALPHA = 150  # of the variance maps over the picture (0-255)
PLANE_FRACTION = 0.25  # frustum image plane at this fraction of the fragment's median depth


def to_viewer_pixels(uv: np.ndarray) -> np.ndarray:
    """(N, 2) project pixel coordinates (centre = integer) -> Rerun's (centre = integer + 0.5)."""
    return np.asarray(uv, dtype=np.float32) + 0.5


def viewer_intrinsics(intrinsics: np.ndarray) -> np.ndarray:
    """(3, 3) pinhole matrix in Rerun's pixel convention: the principal point shifted by half a pixel."""
    shifted = np.array(intrinsics, dtype=np.float64, copy=True)
    shifted[:2, 2] += 0.5
    return shifted


def recording_name(trace: Trace) -> str:
    """ "pair 003 (scene-01 seq-02/color_004) @ full step 4000": how the viewer lists the recording."""
    return f"{trace.info.name} @ {trace.info.checkpoint or 'untrained'}"


def recording_id(trace: Trace) -> str:
    """Deterministic id per (pair, checkpoint), so re-recording replaces rather than duplicates."""
    label = re.sub(r"[^A-Za-z0-9]+", "-", trace.info.checkpoint or "untrained").strip("-")
    index = trace.sample.index
    if index >= 0:
        return f"pair{index:03d}-{label}"
    image = re.sub(r"[^A-Za-z0-9]+", "-", Path(trace.sample.image_file).stem).strip("-")
    return f"pair-{image}-{label}" if image else f"pair-{label}"


def default_blueprint(trace: Trace):
    """Views laid out so that scrubbing ``stage`` tells the story (see the module docstring)."""
    import rerun.blueprint as rrb

    layout = trace.layout
    variance_views = [
        rrb.Spatial2DView(
            name=f"variance, scale {s} ({layout.patch_pixels(s)} px patches)",
            origin="image",
            contents=["$origin/picture", f"$origin/variance/s{s}/**"],
        )
        for s in range(layout.num_scales)
    ]
    score_views = [
        rrb.TensorView(name=f"initial score map {k + 1}", origin=f"scores/initial/{k + 1}")
        for k in range(len(trace.output.uhmm.initial_scores))
    ]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(
                    name="image",
                    origin="image",
                    contents=["$origin/picture", "$origin/overlay", "$origin/matches/**"],
                ),
                rrb.Spatial3DView(name="3D (cloud frame)", origin="world"),
                rrb.Vertical(
                    rrb.TextDocumentView(name="stage", origin="story"),
                    rrb.TextDocumentView(name="metrics", origin="metrics"),
                ),
                column_shares=[3, 3, 1.4],
            ),
            rrb.Horizontal(*variance_views, rrb.Spatial2DView(name="depth", origin="depth")),
            rrb.Horizontal(*score_views, rrb.TensorView(name="final score map", origin="scores/final")),
            row_shares=[3, 2, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="stage", state="expanded"),
    )


def record_trace(trace: Trace, path: str | Path, *, application_id: str = APPLICATION_ID) -> Path:
    """Write ``trace`` as one Rerun recording to ``path`` (``.rrd``), atomically."""
    import rerun as rr

    def write(tmp: Path) -> None:
        # No recording properties (they hold the wall-clock start time) and no log time: the same
        # trace gives the same data.
        rec = rr.RecordingStream(application_id, recording_id=recording_id(trace), send_properties=False)
        rec.set_log_time_enabled(False)
        rec.save(tmp, default_blueprint=default_blueprint(trace))
        rec.send_recording_name(recording_name(trace))
        try:
            log_trace(rec, trace)
        finally:
            rec.disconnect()

    atomic_write(Path(path), write)
    return Path(path)


def log_trace(rec, trace: Trace) -> None:
    """Log every stage of ``trace`` into the recording stream ``rec`` on the ``stage`` timeline."""
    import rerun as rr

    scene = _Scene(trace)
    rec.log("world", rr.ViewCoordinates.RDF, static=True)  # the cloud frame is a camera frame
    for stage, log_stage in enumerate(
        (_inputs, _backbone, _variance, _scores, _coarse, _fine, _inliers, _pose)
    ):
        rec.set_time("stage", sequence=stage)
        story = log_stage(rec, scene)
        rec.log(
            "story", rr.TextDocument(f"## {stage}. {STAGES[stage]}\n\n{story}", media_type="text/markdown")
        )


class _Scene:
    """Geometry shared by the stages: cameras, the frustum image plane, projections."""

    def __init__(self, trace: Trace) -> None:
        self.trace = trace
        self.layout = trace.layout
        self.intrinsics = np.asarray(trace.sample.intrinsics, dtype=np.float64)
        self.gt_pose = trace.gt_pose  # None: no ground-truth pose
        # The camera the picture hangs on and matches are projected with: the ground truth, else the
        # estimate, else none (then matches are pixels in 2D and points in 3D, without lines).
        self.view_pose = trace.view_pose
        median = 1.0
        if self.view_pose is not None:
            camera_points = apply_transform(self.view_pose, trace.points.astype(np.float64))
            in_front = camera_points[:, 2] > 0
            median = float(np.median(camera_points[in_front, 2])) if in_front.any() else 1.0
        self.plane_distance = max(PLANE_FRACTION * median, 0.05)
        self.picture = trace.picture

    @property
    def projected_by(self) -> str:
        """Which camera the 2D lines end at, for the story."""
        return "the ground truth" if self.gt_pose is not None else "the estimated pose"

    def lift(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) cloud-frame points on the picture's camera's image plane."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        on_plane = backproject(uv, np.full(len(uv), self.plane_distance), self.intrinsics)
        return apply_transform(invert_transform(self.view_pose), on_plane).astype(np.float32)

    def project_view(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) cloud-frame points -> (N, 2) pixels under the picture's camera and (N,) in-front mask."""
        camera = apply_transform(self.view_pose, np.asarray(points, dtype=np.float64).reshape(-1, 3))
        uv, z = project(camera, self.intrinsics)
        return uv, z > 1e-6

    def log_camera(self, rec, path: str, cloud_to_camera: np.ndarray, color: np.ndarray) -> None:
        import rerun as rr

        height, width = self.layout.height, self.layout.width
        camera_to_cloud = invert_transform(cloud_to_camera)
        rec.log(path, rr.Transform3D(translation=camera_to_cloud[:3, 3], mat3x3=camera_to_cloud[:3, :3]))
        rec.log(
            path,
            rr.Pinhole(
                image_from_camera=viewer_intrinsics(self.intrinsics),
                resolution=[width, height],
                image_plane_distance=self.plane_distance,
                color=color,
            ),
        )
        rec.log(f"{path}/image", rr.Image(self.picture))

    def log_matches(
        self,
        rec,
        pixels: np.ndarray,
        points: np.ndarray,
        match_colors: np.ndarray,
        labels: list[str],
    ) -> None:
        """One batch per view: 2D pixel -> projection lines, 3D lifted pixel -> point lines (both under the
        picture's camera; without one, pixels and points alone)."""
        import rerun as rr

        match_colors = np.asarray(match_colors, dtype=np.uint8).reshape(-1, 3)
        pixels = np.asarray(pixels, dtype=np.float32).reshape(-1, 2)
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        if self.view_pose is None:
            rec.log("image/matches/lines", rr.LineStrips2D([]))
            rec.log("world/matches/lines", rr.LineStrips3D([]))
        else:
            projected, in_front = self.project_view(points)
            strips_2d = np.stack([to_viewer_pixels(pixels), to_viewer_pixels(projected)], axis=1)  # (N, 2, 2)
            rec.log(
                "image/matches/lines",
                rr.LineStrips2D(
                    strips_2d[in_front], colors=match_colors[in_front], radii=rr.Radius.ui_points(1.0)
                ),
            )
            strips_3d = np.stack([self.lift(pixels), points], axis=1)  # (N, 2, 3)
            rec.log(
                "world/matches/lines",
                rr.LineStrips3D(strips_3d, colors=match_colors, radii=rr.Radius.ui_points(1.0)),
            )
        rec.log(
            "image/matches/pixels",
            rr.Points2D(
                to_viewer_pixels(pixels),
                colors=match_colors,
                labels=labels,
                show_labels=False,
                radii=rr.Radius.ui_points(2.5),
            ),
        )
        rec.log(
            "world/matches/points",
            rr.Points3D(
                points, colors=match_colors, labels=labels, show_labels=False, radii=rr.Radius.ui_points(3.0)
            ),
        )


# ----------------------------------------------------------------------------- stages
# Each logs its entities at the current ``stage`` time and returns the story text shown beside the views.


def _inputs(rec, scene: _Scene) -> str:
    import rerun as rr

    trace = scene.trace
    rec.log("image/picture", rr.Image(scene.picture))
    rec.log(
        "world/fragment", rr.Points3D(trace.points, colors=colors.NEUTRAL, radii=rr.Radius.ui_points(1.5))
    )
    text = f"Image {scene.layout.width}x{scene.layout.height}, {len(trace.points)} fragment points"
    if trace.sample.depth is not None:
        rec.log("depth", rr.DepthImage(trace.sample.depth, meter=1.0))
        text += f", {float(np.mean(trace.sample.depth > 0)):.0%} of pixels with depth"
    else:
        text += ", no depth"
    if scene.gt_pose is not None:
        scene.log_camera(rec, "world/camera_gt", scene.gt_pose, colors.GT_CAMERA)
        text += ". The green frustum is the ground-truth camera."
    elif scene.view_pose is not None:
        scene.log_camera(rec, "world/camera_est", scene.view_pose, colors.EST_CAMERA)
        text += (
            ". No ground-truth pose: the picture hangs on the estimated camera (magenta), and matches are "
            "coloured by score, not correctness."
        )
    else:
        text += ". No ground-truth pose and no estimate: the picture has no place in 3D."
    return text


def _backbone(rec, scene: _Scene) -> str:
    import rerun as rr

    feature_colors = scene.trace.colors
    rec.log("image/overlay", rr.Image(feature_colors.image, draw_order=1.0))
    rec.log("world/fragment", rr.Points3D.from_fields(colors=feature_colors.points))
    return (
        "Fine backbone features as colours: one PCA of image and point features together, so a pixel and "
        "a point with similar features look alike. A colour shift between the views is the modality gap."
    )


def _variance(rec, scene: _Scene) -> str:
    import rerun as rr

    trace, layout = scene.trace, scene.layout
    rec.log("image/overlay", rr.Clear(recursive=False))
    lines = [
        "Per-patch variance (channel mean), green = certain -> red = uncertain, each scale normalised "
        "to its own range:",
        "",
    ]
    for s in range(layout.num_scales):
        variance = trace.patch_variance(s)
        if variance is None:  # no layer, or one variance for the whole level: no map to draw
            lines.append(f"- scale {s}: {trace.level_variance_text(s)}")
            continue
        size = layout.patch_pixels(s)
        rgba = np.empty((*variance.shape, 4), dtype=np.uint8)
        rgba[..., :3] = colors.uncertainty_colors(colors.normalize(variance))
        rgba[..., 3] = OVERLAY_ALPHA
        overlay = np.repeat(np.repeat(rgba, size, axis=0), size, axis=1)  # (H, W, 4)
        rec.log(f"image/variance/s{s}/map", rr.Image(overlay, draw_order=1.0))
        rec.log(
            f"image/variance/s{s}/grid", rr.LineStrips2D(_grid_lines(layout, s), colors=[255, 255, 255, 90])
        )
        rec.log(f"variance/s{s}", rr.Tensor(variance, dim_names=("patch row", "patch column")))
        lines.append(f"- scale {s} ({size} px): variance {variance.min():.3g} .. {variance.max():.3g}")
    rec.log("world/fragment", rr.Points3D.from_fields(colors=trace.point_variance_colors()))
    lines += [
        "",
        "Fragment points: the variance of the image patch their node's best coarse match points to "
        "(grey: node not matched).",
    ]
    return "\n".join(lines)


def _scores(rec, scene: _Scene) -> str:
    import rerun as rr

    uhmm, layout, trace = scene.trace.output.uhmm, scene.layout, scene.trace
    names = ("image token", "point node")
    for k, initial in enumerate(uhmm.initial_scores):
        rec.log(f"scores/initial/{k + 1}", rr.Tensor(initial, dim_names=names))
    rec.log("scores/final", rr.Tensor(uhmm.scores, dim_names=names))
    rec.log("world/fragment", rr.Points3D.from_fields(colors=colors.NEUTRAL))
    valid = trace.node_masks
    finest = uhmm.scores[: layout.offsets[1], valid] if valid.any() else np.zeros((layout.offsets[1], 1))
    best = finest.max(axis=1).reshape(layout.grid_shapes[0])  # (h0, w0)
    size = layout.patch_pixels(0)
    overlay = np.repeat(np.repeat(colors.similarity_colors(colors.normalize(best)), size, 0), size, 1)
    rec.log("image/overlay", rr.Image(overlay, opacity=0.75, draw_order=1.0))
    return (
        f"{len(uhmm.initial_scores)} initial score maps (cosine similarity of all {layout.num_tokens} image "
        f"tokens with f_p1..f_p{len(uhmm.initial_scores)}) and their element-wise max, the final map. "
        f"Over the picture: each finest patch's best final similarity ({best.min():.2f} dark .. "
        f"{best.max():.2f} bright)."
    )


def _coarse(rec, scene: _Scene) -> str:
    import rerun as rr

    coarse, layout, trace = scene.trace.output.coarse, scene.layout, scene.trace
    rec.log("image/overlay", rr.Clear(recursive=False))
    boxes = layout.token_boxes[coarse.image_indices]  # (K, 4) [u0, v0, u1, v1) pixel centres
    match_colors = trace.match_colors("coarse")
    # A patch covering pixel centres [u0, u1) spans [u0, u1] in the viewer's corner-based coordinates.
    rec.log(
        "image/matches/boxes",
        rr.Boxes2D(mins=boxes[:, :2], sizes=boxes[:, 2:] - boxes[:, :2], colors=match_colors),
    )
    fields = (coarse.image_indices, coarse.scales, coarse.node_indices, coarse.scores)
    labels = [
        f"coarse {i}: token {t} (scale {s}) <-> node {n}, score {c:.3f}"
        for i, (t, s, n, c) in enumerate(zip(*fields, strict=True))
    ]
    if trace.truth is not None:
        labels = [
            f"{label}, gt overlap {o:.2f}"
            for label, o in zip(labels, trace.truth.coarse_overlaps, strict=True)
        ]
    scene.log_matches(
        rec,
        layout.token_centers[coarse.image_indices],
        trace.nodes[coarse.node_indices],
        match_colors,
        labels,
    )
    per_scale = ", ".join(f"scale {s}: {int(np.sum(coarse.scales == s))}" for s in range(layout.num_scales))
    text = f"{len(labels)} coarse patch matches ({per_scale}); "
    if trace.truth is not None:
        correct = trace.truth.coarse_correct
        text += f"{int(correct.sum())} overlap under the ground truth (green), the rest do not (red)."
    else:
        text += f"{trace.match_legend('coarse')}."
    if scene.view_pose is not None:
        text += f" Lines: patch centre to where {scene.projected_by} projects the node."
    return text


def _fine(rec, scene: _Scene) -> str:
    import rerun as rr

    trace = scene.trace
    fine = trace.output.fine
    rec.log("image/matches/boxes", rr.Clear(recursive=False))
    labels = [
        f"fine {i}: score {c:.3f}, scale {s}"
        for i, (c, s) in enumerate(zip(fine.scores, fine.scales, strict=True))
    ]
    scene.log_matches(rec, fine.pixels, fine.points, trace.match_colors("fine"), labels)
    if trace.truth is None:
        return f"{len(labels)} fine pixel-point matches, {trace.match_legend('fine')}."
    correct = trace.truth.fine_correct
    return (
        f"{len(correct)} fine pixel-point matches, {int(correct.sum())} within 5 cm under the "
        "ground truth (green, IR inliers)."
    )


def _inliers(rec, scene: _Scene) -> str:
    trace = scene.trace
    fine = trace.output.fine
    keep = trace.ransac_inliers
    labels = [f"fine {i}: score {fine.scores[i]:.3f}" for i in np.flatnonzero(keep)]
    scene.log_matches(rec, fine.pixels[keep], fine.points[keep], trace.match_colors("fine")[keep], labels)
    text = f"{int(keep.sum())} of {len(keep)} fine matches are RANSAC inliers; "
    if trace.truth is None:
        return text + f"{trace.match_legend('fine')}."
    return text + f"{int(trace.truth.fine_correct[keep].sum())} of them are correct (green)."


def _pose(rec, scene: _Scene) -> str:
    import rerun as rr

    trace = scene.trace
    if trace.output.pose is not None:
        scene.log_camera(rec, "world/camera_est", trace.output.pose, colors.EST_CAMERA)
    rec.log("metrics", rr.TextDocument(_metrics_markdown(trace), media_type="text/markdown"))
    if trace.output.pose is None:
        return "No pose estimate (too few matches or PnP failed)."
    if scene.gt_pose is None:
        return "Magenta: the estimated camera; no ground-truth pose to compare it with."
    return "Magenta: the estimated camera; green: the ground truth."


# ----------------------------------------------------------------------------- helpers


def _grid_lines(layout, scale: int) -> np.ndarray:
    """(L, 2, 2) the patch grid's lines at ``scale`` in viewer coordinates (patch edges at multiples of P)."""
    size = layout.patch_pixels(scale)
    rows, cols = layout.grid_shapes[scale]
    width, height = cols * size, rows * size
    vertical = [[[x, 0.0], [x, height]] for x in np.arange(cols + 1) * size]
    horizontal = [[[0.0, y], [width, y]] for y in np.arange(rows + 1) * size]
    return np.asarray(vertical + horizontal, dtype=np.float32)


def _metrics_markdown(trace: Trace) -> str:
    m = trace.metrics
    rows = [
        ("IR (inlier ratio)", m.get("inlier_ratio")),
        ("feature matched (IR >= 0.1)", m.get("feature_matched")),
        ("correspondences", m.get("num_correspondences")),
        ("pose estimated", m.get("pose_success")),
        ("RMSE (m)", m.get("rmse")),
        ("registered (RMSE < 0.1 m)", m.get("registered")),
        ("RRE (deg)", m.get("rre")),
        ("RTE (m)", m.get("rte")),
        ("PIR (patch inlier ratio)", m.get("patch_inlier_ratio")),
        ("RANSAC inliers", int(trace.ransac_inliers.sum())),
    ]
    # A pair without ground truth lacks some metrics: they are named as not computed, never shown.
    judged = trace.truth is not None
    absent = [] if judged else [name.split(" (")[0] for name, value in rows if value is None]
    body = "\n".join(f"| {name} | {_format(value)} |" for name, value in rows if judged or value is not None)
    text = f"**{recording_name(trace)}**\n\n| metric | value |\n|---|---|\n{body}\n"
    if absent:
        missing = "no depth" if trace.gt_pose is not None else "no ground truth"
        text += f"\nNot computed ({missing} for this pair): {', '.join(absent)}.\n"
    return text


def _format(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
