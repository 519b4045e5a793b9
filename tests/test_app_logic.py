"""The viser app without a browser: setting a control's value runs the same callback a browser does.

One app (module scope) on the tiny prepared dataset and small checkpoints (``tests.support.app``),
driven through one session in the server's own handles (:meth:`App.local_session`). Tests set the state
they need through the controls and assert what the scene handles and panels then hold.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import viser

from tests.support.app import BROKEN, GOOD, MISSING, NO_POSE, OTHER, options
from viz.app.assets import (
    CheckpointSource,
    Sources,
    expand_checkpoints,
    read_manifest,
    resolve_sources,
)
from viz.app.controls import NEXT, NO_COMPARISON, PREVIOUS
from viz.app.server import App, AppOptions
from viz.app.state import (
    COLOR_BY_HEIGHT,
    COLOR_BY_SCORE,
    TOGGLE,
    patch_matches,
    ray_to_pixel,
)
from viz.app.worker import BACKGROUND, INTERACTIVE, Worker
from viz.trace.stages import POSE, VIEW_STAGES

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def app(single_thread, demo_assets, tmp_path_factory):
    app = App(read_manifest(demo_assets), options(tmp_path_factory.mktemp("app")))
    assert app.wait_idle(120)
    yield app
    app.close()


@pytest.fixture(scope="module")
def view(app):
    """The session the tests drive (in the server's own GUI and scene)."""
    view = app.local_session()
    assert app.wait_idle(120)
    return view


def show(
    app, view, *, checkpoint: str = GOOD, pair: int = 0, stage: int | None = None, compare=NO_COMPARISON
):
    """Drive the controls to a state and wait until its traces are drawn."""
    controls = view.controls
    controls.compare.value = compare
    controls.checkpoint.value = checkpoint
    controls.pair.value = app.results.pairs[pair].label
    assert app.wait_idle(120)
    if stage is not None:
        controls.stage.value = stage
    return view.shown[0].geometry


def ray_through(geometry, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A world-space ray from the ground-truth camera centre through pixel ``uv`` (scene A, no offset)."""
    pose = geometry.gt_camera
    direction = np.linalg.inv(geometry.trace.sample.intrinsics) @ np.array([uv[0], uv[1], 1.0])
    camera_to_cloud = np.linalg.inv(pose.cloud_to_camera)
    return pose.position, camera_to_cloud[:3, :3] @ direction


# ------------------------------------------------------------------------------------------ smoke


def test_serves_on_loopback_and_draws_the_first_pair(app, view):
    assert app.url.startswith("http://127.0.0.1:")
    assert len(view.controls.pair.options) == len(app.results.pairs) > 1
    assert not view.controls.pair.disabled
    geometry = view.shown[0].geometry
    assert geometry is not None and view.scenes[0].frame.visible
    np.testing.assert_array_equal(view.scenes[0].fragment.points, geometry.trace.points)
    assert not view.scenes[1].frame.visible  # no comparison yet
    assert any("pairs in" in m for m in view.messages)


def test_stage_names_are_the_recordings(app, view):
    from viz.rerun.record import STAGES as RECORDING_STAGES

    assert VIEW_STAGES == RECORDING_STAGES
    assert view.controls.stage.max == len(VIEW_STAGES) - 1


# ------------------------------------------------------------------------------- stage stepping


def test_each_stage_updates_the_same_handles_in_place(app, view):
    geometry = show(app, view, stage=0)
    scene = view.scenes[0]
    nodes_before = {name: id(handle) for name, handle in app.server.scene._handle_from_node_name.items()}
    trace = geometry.trace
    seen = {}
    for stage in range(len(VIEW_STAGES)):
        view.controls.stage.value = stage
        seen[stage] = (
            scene.fragment.colors.copy(),
            scene.image_plane.image.copy(),
            scene.coarse.visible,
            scene.fine.visible,
            scene.inliers.visible,
            scene.est_frame.visible,
        )
    # Nothing was added or replaced: every stage only assigned properties of the handles made at start.
    assert {name: id(h) for name, h in app.server.scene._handle_from_node_name.items()} == nodes_before
    np.testing.assert_array_equal(seen[1][0], trace.colors.points)  # features: PCA colours
    assert not np.array_equal(seen[0][0], seen[1][0])
    assert [seen[s][2] for s in range(8)] == [s == 4 for s in range(8)]  # coarse lines at stage 4 only
    assert [seen[s][3] for s in range(8)] == [s == 5 for s in range(8)]
    has_inliers = bool(trace.ransac_inliers.any())
    assert [seen[s][4] for s in range(8)] == [has_inliers and s >= 6 for s in range(8)]
    has_pose = trace.output.pose is not None
    assert [seen[s][5] for s in range(8)] == [has_pose and s == 7 for s in range(8)]
    for a, b in ((0, 1), (1, 2), (2, 3), (3, 4), (4, 5)):
        assert not np.array_equal(seen[a][1], seen[b][1]), f"stages {a} and {b} show the same picture"
    assert view.panels.image.main[0].label.endswith(VIEW_STAGES[7])


def test_coarse_lines_run_from_lifted_patch_centres_to_nodes(app, view):
    geometry = show(app, view, stage=4)
    trace = geometry.trace
    coarse, gt_pose, k = trace.output.coarse, trace.sample.cloud_to_image, trace.sample.intrinsics
    segments = view.scenes[0].coarse.points  # (K, 2, 3)
    assert len(segments) == len(coarse.scores) > 0
    np.testing.assert_allclose(segments[:, 1], trace.nodes[coarse.node_indices], atol=1e-6)
    # The start of each line is its patch centre on the ground-truth image plane: it projects back there.
    camera = segments[:, 0].astype(np.float64) @ gt_pose[:3, :3].T + gt_pose[:3, 3]
    np.testing.assert_allclose(camera[:, 2], geometry.plane_distance, rtol=1e-5)
    uv = camera[:, :2] / camera[:, 2:] * np.diag(k)[:2] + k[:2, 2]
    np.testing.assert_allclose(uv, trace.layout.token_centers[coarse.image_indices], atol=1e-3)
    green = np.all(view.scenes[0].coarse.colors[:, 0] == (40, 200, 90), axis=1)
    np.testing.assert_array_equal(green, trace.truth.coarse_correct)


def test_next_and_previous_buttons_step_and_clamp(app, view):
    show(app, view, stage=6)
    step = view.controls.stage_step
    step.value = NEXT
    assert view.state.stage == 7 and view.controls.stage.value == 7
    step.value = NEXT
    assert view.state.stage == 7  # clamped
    view.controls.stage.value = 1
    step.value = PREVIOUS
    step.value = PREVIOUS
    assert view.state.stage == 0 and "0. inputs" in view.controls.stage_text.content


def test_variance_overlay_follows_the_patch_scale(app, view):
    geometry = show(app, view, stage=2)
    for label, scale in zip(view.controls.scale.options, range(3), strict=True):
        view.controls.scale.value = label
        expected = geometry.variance_textures[scale]
        np.testing.assert_array_equal(view.scenes[0].image_plane.image, expected)
        np.testing.assert_array_equal(view.panels.image.main[0].image, expected)
    view.controls.scale.value = view.controls.scale.options[0]


def test_colour_modes(app, view):
    geometry = show(app, view, stage=0)
    view.controls.color.value = COLOR_BY_HEIGHT
    height_colors = view.scenes[0].fragment.colors.copy()
    view.controls.color.value = COLOR_BY_SCORE
    score_colors = view.scenes[0].fragment.colors.copy()
    assert not np.array_equal(height_colors, score_colors)
    # Height: the points highest up (smallest y, the cloud frame's y points down) are the brightest.
    y = geometry.trace.points[:, 1]
    top, bottom = y < np.percentile(y, 5), y > np.percentile(y, 95)
    assert height_colors[top].astype(int).sum(1).mean() > height_colors[bottom].astype(int).sum(1).mean()
    view.controls.color.value = view.controls.color.options[0]


def test_the_controls_keep_their_place_and_say_what_they_show(app, view):
    from viz.app.assets import COMMAND_CHARS
    from viz.app.controls import IDLE, show_checkpoint
    from viz.app.panels import PLOT_CONFIG
    from viz.app.state import COLOR_MODES

    show(app, view, stage=0)
    controls = view.controls
    # The progress line keeps its place when idle: nothing below it moves as jobs come and go.
    assert (
        controls.progress.visible
        and controls.progress_text.visible
        and controls.progress_text.content == IDLE
    )
    # Stage names under the slider at least two stages apart ("score" touched "coarse").
    positions = [mark.value for mark in controls.stage._impl.props._marks]
    assert positions[0] == 0 and all(b - a >= 2 for a, b in zip(positions, positions[1:], strict=False))
    # A long "made by" command: one line, the whole of it in a collapsed folder.
    command = "b23d train --config configs/full.yaml " + "--set optim.lr=0.0001 " * 12
    show_checkpoint(controls, CheckpointSource("long", Path("long.pt"), "full", 7, command))
    made_by = controls.checkpoint_info.content.split("made by ")[1]
    assert len(made_by) <= COMMAND_CHARS + 2 and made_by.endswith("…`")
    assert controls.command_folder.visible and command.strip() in controls.checkpoint_command.content
    show_checkpoint(controls, app.sources.checkpoints[view.state.checkpoint])
    assert not controls.command_folder.visible  # no command known: no folder
    # Plotly's toolbar is off on every chart (it covered their titles).
    for plot in (view.panels.gap.tsne, view.panels.gap.mmd, view.panels.atlas.counts):
        assert json.loads(plot._plotly_json_str)["config"] == PLOT_CONFIG
    # Each colour mode says what its colours mean.
    legends = set()
    for mode in COLOR_MODES:
        controls.color.value = mode
        legends.add(controls.color_legend.content)
    assert len(legends) == len(COLOR_MODES) and all(legends)
    controls.color.value = COLOR_MODES[0]


def test_looking_through_the_camera_keeps_near_points_small(app, view):
    geometry = show(app, view, stage=POSE)
    view.look_through()
    fragment = view.scenes[0].fragment
    assert view.scenes[0].est_frustum.image is None  # the photo once, not again offset by the pose error
    assert fragment.point_size == geometry.through_point_size <= geometry.point_size
    camera = (
        geometry.trace.points @ geometry.gt_camera.cloud_to_camera[:3, :3].T
        + geometry.gt_camera.cloud_to_camera[:3, 3]
    )
    near = np.percentile(camera[camera[:, 2] > 0, 2], 5)
    fx = geometry.trace.sample.intrinsics[0, 0]
    assert fragment.point_size * fx / near <= 2.0 + 1e-6  # image pixels wide, at the near points' depth
    view.reset_view()
    assert fragment.point_size == geometry.point_size
    assert view.scenes[0].est_frustum.image is not None


def _in_view(view, points: np.ndarray, aspect: float) -> np.ndarray:
    """(P, 2) where ``points`` land on a canvas of ``aspect`` seen from camera ``view``: -1..1 across."""
    forward = view.look_at - view.position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, view.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = points - view.position
    depth = rel @ forward
    assert np.all(depth > 0), "a point is behind the camera"
    tan = np.tan(view.fov / 2.0)
    return np.stack([rel @ right / (depth * tan * aspect), rel @ up / (depth * tan)], 1)


@pytest.mark.parametrize("aspect", [16 / 9, 0.8])
def test_reset_view_fits_the_fragment_and_both_cameras(app, view, aspect):
    from viz.app import layout

    geometry = show(app, view, pair=0)
    assert geometry.est_camera is not None and geometry.gt_camera is not None
    points = np.clip(geometry.points, *np.percentile(geometry.points, [1, 99], axis=0))
    cameras = np.stack([geometry.gt_camera.position, geometry.est_camera.position])
    fitted = layout.overview([(geometry, np.zeros(3))], aspect, estimate=True)
    on_canvas = _in_view(fitted, np.concatenate([points, cameras]), aspect)
    assert np.abs(on_canvas).max() <= 1.0  # the estimated camera too (it was off-screen)
    # ... and no farther back than fitting needs: something touches the margin on one axis.
    assert np.abs(on_canvas).max() >= 1.0 / layout.FIT_MARGIN - 0.02
    # Side by side, the two scenes together span at least 40 % of the canvas's width (the fixed distance
    # gave 30 % here on a wide canvas, and cut scene B on a narrow one).
    offset = np.array([2.0, 0.0, 0.0]) * geometry.extent.max()
    both = layout.overview([(geometry, np.zeros(3)), (geometry, offset)], aspect)
    left, right = _in_view(both, points, aspect), _in_view(both, points + offset, aspect)
    assert max(np.abs(left).max(), np.abs(right).max()) <= 1.0
    assert np.ptp(left[:, 0]) + np.ptp(right[:, 0]) >= 0.8  # widths in -1..1 units: 2 is the canvas


def test_a_flat_variance_map_shows_its_range_and_is_marked_flat(viz_trace):
    import copy

    from viz.app.panels import FLAT, FLAT_VARIANCE_SPREAD, stage_legend, variance_strip
    from viz.app.scene import TraceGeometry
    from viz.trace.stages import VARIANCE

    trace = copy.deepcopy(viz_trace)
    maps = trace.output.uhmm.variance_maps
    rng = np.random.default_rng(0)
    # Scale 0 as an untrained model's: 0.00994 .. 0.00997 (0.3 %); scale 1 spans a factor of 20.
    maps[0] = rng.uniform(0.00994, 0.00997, size=np.shape(maps[0])).astype(np.float32)
    maps[1] = rng.uniform(0.003, 0.06, size=np.shape(maps[1])).astype(np.float32)
    maps[1].flat[:2] = (0.003, 0.06)
    assert (0.00997 - 0.00994) / 0.009955 < FLAT_VARIANCE_SPREAD < (0.06 - 0.003) / 0.03
    geometry = TraceGeometry.from_trace(trace)
    image, ranges = variance_strip(geometry)
    assert ranges[0].startswith("scale 0: 0.00994 .. 0.00997") and FLAT in ranges[0]
    assert ranges[1] == "scale 1: 0.003 .. 0.06"  # not flat: no mark
    assert image.shape[0] > geometry.variance_textures[0].shape[0] // 3  # a band under the maps
    band = image[geometry.variance_textures[0].shape[0] // 3 :]
    assert (band < 128).any()  # the ranges are written under the maps
    legend = stage_legend(trace, VARIANCE)
    assert f"scale 0 0.00994 .. 0.00997 ({FLAT})" in legend and "scale 1 0.003 .. 0.06;" in legend


# -------------------------------------------------------------------------------- patch clicks


def test_click_on_the_image_plane_selects_the_patch_and_its_matches(app, view):
    geometry = show(app, view, stage=5)
    trace = geometry.trace
    # A patch that has fine matches, when there is one: then its fine lines must be highlighted too.
    coarse, fine = trace.output.coarse, trace.output.fine
    tokens = coarse.image_indices[fine.coarse_indices] if len(fine.scores) else [0]
    token = int(tokens[0])
    scale = int(trace.layout.token_scales[token])
    view.controls.scale.value = view.controls.scale.options[scale]
    origin, direction = ray_through(geometry, trace.layout.token_centers[token])
    # Through viser's own click dispatch: the handler the image plane registered.
    plane = view.scenes[0].image_plane
    event = viser.SceneNodePointerEvent(
        client=None, client_id=0, event="click", target=plane, ray_origin=tuple(origin),
        ray_direction=tuple(direction), screen_pos=(0.5, 0.5), instance_index=None, modifier=None,
    )  # fmt: skip
    for entry in plane._impl.click_cb:
        entry.callback(event)
    assert view.state.selected_token == token
    expected = patch_matches(trace, token)
    assert len(expected.fine) > 0  # APP_OVERRIDES give every coarse match fine matches
    scene = view.scenes[0]
    assert scene.highlight.visible
    # Labels: the best first, short, and none piled on a better one's node.
    from viz.app.scene import LABEL_GAP

    shown = [i for i, label in enumerate(scene.labels) if label.visible]
    assert shown[0] == 0 and shown[-1] < len(expected.nodes)
    for i in shown:
        rank, score = scene.labels[i].text.split()
        assert rank == f"#{i + 1}" and abs(float(score) - expected.scores[i]) <= 5e-3
    nodes = trace.nodes[expected.nodes]
    gap = LABEL_GAP * np.linalg.norm(geometry.extent)
    assert all(np.linalg.norm(nodes[i] - nodes[j]) >= gap for i in shown for j in shown if i < j)
    hidden = [i for i in range(len(expected.nodes)) if i not in shown]
    assert all(min(np.linalg.norm(nodes[i] - nodes[j]) for j in shown if j < i) < gap for i in hidden)
    assert len(scene.selection.points) == len(expected.nodes) + len(expected.fine)
    assert f"patch {token}" in view.panels.scores.selection.content
    # The yellow box is drawn on the picture, and the fragment is coloured by similarity to the patch.
    assert np.any(np.all(scene.texture == (255, 220, 0), axis=-1))
    np.testing.assert_array_equal(scene.fragment.colors, geometry.selection_colors(token))
    # The selection survives a stage change and is cleared by its button.
    view.controls.stage.value = 3
    assert view.state.selected_token == token and scene.highlight.visible
    view.controls.clear_selection.value = True
    assert view.state.selected_token is None and not scene.highlight.visible
    view.controls.scale.value = view.controls.scale.options[0]


def test_score_maps_have_a_block_per_scale_a_colour_bar_and_mark_ground_truth_matches(app, view):
    from viz.app.scores import SCORE_BAR, SCORE_BLOCK, SCORE_HEIGHT, token_column
    from viz.trace import colors

    geometry = show(app, view, stage=4)
    trace = geometry.trace
    truth, coarse, offsets = trace.truth, trace.output.coarse, trace.layout.offsets
    # The kept ground-truth patch pairs judge each coarse match as its own correctness does.
    for k in range(len(coarse.scores)):
        pair = truth.patch_pair(int(coarse.image_indices[k]), coarse.node_indices[k : k + 1])
        assert pair[0] == truth.coarse_correct[k]
    # The coarsest scale's few tokens spread over a block as wide as the finest's many.
    spans = [token_column(offsets[s + 1] - 1, offsets) - token_column(offsets[s], offsets) for s in range(3)]
    assert min(spans) > SCORE_BLOCK // 2 and offsets[3] - offsets[2] < (offsets[1] - offsets[0]) / 4
    image = view.panels.scores.maps[-1].image
    bar = image[:SCORE_HEIGHT, image.shape[1] - SCORE_BAR + 13]  # the colour bar, high on top
    np.testing.assert_array_equal(bar, colors.similarity_colors(np.linspace(1.0, 0.0, SCORE_HEIGHT)))
    # A clicked patch: its column marked, and its best point patches said to be ground-truth matches or not.
    token = int(coarse.image_indices[0])
    view.controls.scale.value = view.controls.scale.options[int(trace.layout.token_scales[token])]
    view.select_pixel(trace.layout.token_centers[token])
    assert view.state.selected_token == token
    marked = view.panels.scores.maps[-1].image
    assert tuple(marked[0, token_column(token, offsets)]) == (255, 220, 0)
    content = view.panels.scores.selection.content
    assert "| rank | node | score | ground-truth match |" in content
    rows = [line for line in content.splitlines() if line[:3] in {f"| {i}" for i in range(1, 6)}]
    expected = patch_matches(trace, token)
    flags = truth.patch_pair(token, expected.nodes)
    assert len(rows) == len(expected.nodes) > 0
    for row, node, flag in zip(rows, expected.nodes, flags, strict=True):
        assert row.startswith(f"| {rows.index(row) + 1} | {node} |") and row.endswith(
            f"{'yes' if flag else 'no'} |"
        )
    view.select_pixel(None)
    view.controls.scale.value = view.controls.scale.options[0]


def test_click_outside_the_picture_selects_nothing(app, view):
    geometry = show(app, view, stage=0)
    view.controls.clear_selection.value = True
    origin, direction = ray_through(geometry, np.array([-50.0, -50.0]))
    view.click_ray(0, "gt", origin, direction)
    assert view.state.selected_token is None


def test_ray_to_pixel_inverts_the_projection():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    intrinsics = np.array([[500.0, 0, 319.5], [0, 510.0, 241.0], [0, 0, 1]])
    cloud_to_camera = np.eye(4)
    cloud_to_camera[:3, :3] = Rotation.random(random_state=1).as_matrix()
    cloud_to_camera[:3, 3] = [0.3, -0.2, 1.5]
    camera_to_cloud = np.linalg.inv(cloud_to_camera)
    for uv in rng.uniform([0, 0], [640, 480], size=(20, 2)):
        # The texel showing pixel uv sits where uv's ray from the camera centre meets the plane z = 0.3;
        # a click ray from any viewpoint through that spot must give uv back.
        on_plane = np.linalg.inv(intrinsics) @ np.array([*uv, 1.0]) * 0.3  # camera frame
        viewer = rng.normal(size=3) * 0.2 - np.array([0.0, 0.0, 0.5])
        origin = camera_to_cloud[:3, :3] @ viewer + camera_to_cloud[:3, 3]
        direction = camera_to_cloud[:3, :3] @ (on_plane - viewer) * 3.0
        pixel = ray_to_pixel(origin, direction, cloud_to_camera, intrinsics, 0.3)
        np.testing.assert_allclose(pixel, uv, atol=1e-7)
    centre = camera_to_cloud[:3, 3]
    sideways = camera_to_cloud[:3, :3] @ np.array([1.0, 0.0, 0.0])
    assert ray_to_pixel(centre, sideways, cloud_to_camera, intrinsics, 0.3) is None  # parallel to the plane
    backwards = camera_to_cloud[:3, :3] @ np.array([0.0, 0.0, -1.0])
    assert ray_to_pixel(centre, backwards, cloud_to_camera, intrinsics, 0.3) is None  # plane behind


def test_patch_matches_rank_valid_nodes_by_the_final_score(viz_trace):
    trace = viz_trace
    scores = trace.output.uhmm.scores
    token = int(np.argmax(scores.max(axis=1)))
    matches = patch_matches(trace, token, k=4)
    valid = np.flatnonzero(trace.node_masks)
    best = valid[np.argsort(-scores[token, valid], kind="stable")[:4]]
    np.testing.assert_array_equal(matches.nodes, best)
    assert np.all(np.diff(matches.scores) <= 0)
    assert np.all(trace.output.coarse.image_indices[matches.coarse] == token)
    assert set(trace.output.fine.coarse_indices[matches.fine]) <= set(matches.coarse)


# ----------------------------------------------------------------------- checkpoints, comparison


def test_switching_checkpoint_draws_its_trace_and_keeps_the_stage(app, view):
    show(app, view, stage=1)
    first = view.scenes[0].fragment.colors.copy()
    view.controls.checkpoint.value = OTHER
    assert app.wait_idle(120)
    geometry = view.shown[0].geometry
    assert geometry.trace.info.checkpoint == OTHER
    assert view.state.stage == 1
    np.testing.assert_array_equal(view.scenes[0].fragment.colors, geometry.trace.colors.points)
    assert not np.array_equal(first, view.scenes[0].fragment.colors)


def test_switching_checkpoint_keeps_the_old_view_and_says_what_the_new_one_waits_behind(app, view):
    import threading

    show(app, view, stage=1)
    before = view.shown[0].geometry
    with app.lock:  # not in memory: the switch must go through the worker
        app.results.geometries.pop((app.results.content(1), 0), None)
    gate, order = threading.Event(), []
    app.worker.submit("t-SNE of BL", lambda progress: gate.wait(30), priority=BACKGROUND)
    for n in range(3):  # background work queued before the tab asks: it must not run first
        app.worker.submit(
            f"bg {n}", lambda p, n=n: order.append((n, view.shown[0].geometry)), priority=BACKGROUND
        )
    try:
        assert _wait_for(lambda: app.worker.status.label == "t-SNE of BL")
        view.controls.checkpoint.value = OTHER
        # The previous view stays on screen, scene and Image tab, until the new trace is drawn.
        assert view.scenes[0].frame.visible and view.panels.image.main[0].visible
        assert view.shown[0].geometry is before and view.shown[0].kept
        status = view.controls.status.content
        assert status.startswith(f"{OTHER}: loading pair 0") and "waiting behind: t-SNE of BL" in status
        assert "1st in the queue" in status  # ahead of the three background jobs queued before it
        assert "registered" not in status  # not the previous checkpoint's line any more
    finally:
        gate.set()
    assert app.wait_idle(120)
    assert [n for n, _ in order] == [0, 1, 2]
    assert all(g.trace.info.checkpoint == OTHER for _, g in order)  # drawn before any of them ran
    assert not view.shown[0].kept and view.shown[0].geometry.trace.info.checkpoint == OTHER
    assert "loading" not in view.controls.status.content and "on pair 0" in view.controls.status.content


def _wait_for(condition, seconds: float = 30.0) -> bool:
    import time

    end = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def test_compare_side_by_side_then_toggled(app, view):
    show(app, view, stage=2, compare=OTHER)
    a, b = view.scenes
    assert a.frame.visible and b.frame.visible
    right = np.linalg.inv(view.shown[0].geometry.gt_camera.cloud_to_camera)[:3, 0]
    assert b.offset @ right > 0  # B to the right of A, as the ground-truth camera looks
    assert view.shown[1].geometry.trace.info.checkpoint == OTHER
    assert a.title.text == f"A: {GOOD}" and b.title.text == f"B: {OTHER}"
    # Both checkpoints' patch variances are on screen.
    assert view.panels.image.variances[0].visible and view.panels.image.variances[1].visible
    assert view.panels.image.variances[1].label.startswith(f"B: {OTHER}")
    view.controls.compare_layout.value = TOGGLE
    assert np.allclose(b.offset, 0) and a.frame.visible and not b.frame.visible
    assert view.controls.compare_show.visible
    view.controls.compare_show.value = "B"
    assert b.frame.visible and not a.frame.visible
    view.controls.compare_show.value = "A"
    view.controls.compare_layout.value = view.controls.compare_layout.options[0]
    view.controls.compare.value = NO_COMPARISON
    assert not b.frame.visible and not view.panels.image.variances[1].visible and a.title.text == ""


def test_status_and_rerun_messages_follow_what_is_on_screen(app, view):
    show(app, view, compare=OTHER)
    status = view.controls.status.content
    assert f"A: {GOOD}: " in status and f"B: {OTHER}: " in status  # both scenes' lines, A's first
    view.controls.compare.value = NO_COMPARISON  # B's line goes with B
    status = view.controls.status.content
    assert status.startswith(f"{GOOD}: ") and "B: " not in status and "on pair 0" in status
    view.controls.record.value = True
    assert app.wait_idle(120)
    assert f"(pair 0, {GOOD})" in view.controls.record_text.content  # names what it wrote
    show(app, view, pair=1)
    assert view.controls.record_text.content == ""  # not the pair on screen any more
    estimated = 0
    for pair in (1, 2, 4):  # not 3: test_progress_bar_reports_the_running_job needs it not yet traced
        geometry = show(app, view, pair=pair)
        assert f"on pair {pair}" in view.controls.status.content  # success or not, the pair is named
        estimated += bool(geometry.trace.metrics["pose_success"])
    assert estimated, "no pose was estimated: the success messages were not checked"


# ------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize(("name", "says"), [(BROKEN, "not a readable"), (MISSING, "not found")])
def test_a_bad_checkpoint_shows_a_message_and_the_app_keeps_working(app, view, name, says):
    show(app, view, stage=3)
    view.controls.checkpoint.value = name
    assert app.wait_idle(60)
    assert view.messages[-1].startswith(name) and says in view.messages[-1]
    assert view.controls.status.content.startswith("**Error:**")
    assert not view.scenes[0].frame.visible
    view.controls.checkpoint.value = GOOD
    assert app.wait_idle(60)
    assert view.scenes[0].frame.visible and view.shown[0].geometry.trace.info.checkpoint == GOOD
    view.controls.stage.value = 4
    assert view.scenes[0].coarse.visible


def test_a_pair_that_fails_registration_says_so(app, view):
    show(app, view, checkpoint=NO_POSE, stage=7)
    trace = view.shown[0].geometry.trace
    assert not trace.output.pose_estimate.success and trace.output.pose is None
    status = view.controls.status.content
    assert "not registered on pair" in status and not status.startswith("**Error:**")
    text = view.controls.stage_text.content  # stage 7 promises no estimated (magenta) camera
    assert "No pose was estimated: " in text and "magenta" not in text
    assert not view.scenes[0].est_frame.visible
    assert "| pose estimated | no |" in view.panels.metrics.pair.content


def test_a_missing_pair_file_fails_that_pair_only(demo_assets, tiny_prepared, tmp_path):
    import shutil

    data = tmp_path / "prepared"
    shutil.copytree(tiny_prepared, data)
    good = read_manifest(demo_assets)
    sources = Sources(data=data, split="test", checkpoints=good.checkpoints[:1])
    from b23d.data import PairDataset

    broken = data / "data" / PairDataset(data, "test").entries[1]["cloud_file"]
    broken.unlink()
    app = App(sources, options(tmp_path))
    try:
        view = app.local_session()
        assert app.wait_idle(120) and view.scenes[0].frame.visible
        view.controls.pair.value = app.results.pairs[1].label
        assert app.wait_idle(60)
        assert str(broken) in view.controls.status.content and not view.scenes[0].frame.visible
        view.controls.pair.value = app.results.pairs[2].label
        assert app.wait_idle(60)
        assert view.scenes[0].frame.visible and view.shown[0].geometry.trace.sample.index == 2
    finally:
        app.close()


# ---------------------------------------------------------------------- cache, background work


def test_a_second_visit_reads_the_disk_cache_without_loading_a_model(app, view, demo_assets):
    show(app, view, pair=1)
    reopened = App(read_manifest(demo_assets), dataclasses.replace(app.options, port=0))
    try:
        second = reopened.local_session()
        assert reopened.wait_idle(60)
        second.controls.pair.value = reopened.results.pairs[1].label
        assert reopened.wait_idle(60)
        assert second.shown[0].geometry.trace.sample.index == 1
        assert not reopened.jobs._models  # served from disk: no checkpoint was loaded
    finally:
        reopened.close()


def test_demo_set_metrics_aggregate_every_pair(app, view):
    from b23d.metrics import PairMetrics, aggregate

    show(app, view)
    with app.lock:
        app.results.request_demo(0)
    assert app.wait_idle(180)
    per_pair = [app.jobs.metrics(0, p)[1:] for p in range(len(app.results.pairs))]  # from the cache now
    expected = aggregate((scene, PairMetrics(**metrics)) for scene, metrics in per_pair)
    content = view.panels.metrics.demo.content
    row = next(line for line in content.splitlines() if line.startswith(f"| {GOOD} "))
    assert f"| {len(app.results.pairs)} / {len(app.results.pairs)} |" in row
    assert f"| {100 * expected.mean.inlier_ratio:.1f} |" in row


def test_demo_set_metrics_show_pir_and_the_n_of_every_figure(app, view):
    from b23d.metrics import PairMetrics, aggregate

    show(app, view)
    with app.lock:
        app.results.request_demo(0)
    assert app.wait_idle(180)
    per_pair = [app.jobs.metrics(0, p)[1:] for p in range(len(app.results.pairs))]  # from the cache now
    expected = aggregate((scene, PairMetrics(**metrics)) for scene, metrics in per_pair)
    registered = sum(bool(metrics["registered"]) for _, metrics in per_pair)
    content = view.panels.metrics.demo.content
    assert "| checkpoint | IR % | FMR % | RR % | PIR % | RRE deg | RTE m | n |" in content
    row = next(line for line in content.splitlines() if line.startswith(f"| {GOOD} "))
    cells = [cell.strip() for cell in row.split("|")[1:-1]]
    assert cells[4] == f"{100 * expected.mean.patch_inlier_ratio:.1f}"
    assert cells[5].endswith(f"(n {registered})") and cells[6].endswith(f"(n {registered})")
    assert cells[7] == f"{len(per_pair)} / {len(per_pair)}"


def test_modality_gap_plots_tsne_and_mmd_across_checkpoints(app, view):
    show(app, view)
    with app.lock:
        for checkpoint in (0, 1, 3):  # 3: the broken one, an error row, not a crash
            app.results.request_gap(checkpoint)
    assert app.wait_idle(240)
    tsne = view.panels.gap.tsne.figure
    assert [t.name for t in tsne.data] == ["image f_i'", "point f_p'"]
    assert all(len(t.x) > 0 for t in tsne.data)
    bars = view.panels.gap.mmd.figure.data[0]
    assert list(bars.x) == [GOOD, OTHER]
    from viz.trace import colors

    modalities = {f"rgb({r},{g},{b})" for r, g, b in (colors.IMAGE, colors.POINT)}
    assert not set(bars.marker.color) & modalities  # the selected checkpoint is not f_i' orange
    assert np.allclose(bars.y, [app.results.gap[0].mmd, app.results.gap[1].mmd])
    assert f"| {BROKEN} | error |" in view.panels.gap.info.content


def test_the_gap_tab_says_how_far_it_is_instead_of_drawing_empty_axes(app, view):
    import threading

    show(app, view, checkpoint=NO_POSE)  # a checkpoint no other test computes the gap of
    gap = view.panels.gap
    assert not gap.tsne.visible  # no plot, with made-up axes, until there is data
    assert (
        gap.tsne_note.visible
        and "**t-SNE of no-pose**: not computed (--no-background)" in gap.tsne_note.content
    )
    gate = threading.Event()
    app.worker.submit("t-SNE of BL", lambda progress: gate.wait(30), priority=BACKGROUND)
    try:
        assert _wait_for(lambda: app.worker.status.label == "t-SNE of BL")
        with app.lock:
            app.results.request_gap(2)
            view.gap_changed()
        done = len(app.results.gap)
        note = gap.tsne_note.content
        assert f"computing ({done} of {len(app.names)} checkpoints done)" in note
        assert "waiting behind: t-SNE of BL, 1st in the queue" in note and not gap.tsne.visible
        assert gap.mmd.visible == (done > 0) and gap.mmd_note.visible == (done == 0)
    finally:
        gate.set()
    assert app.wait_idle(240)
    assert gap.tsne.visible and not gap.tsne_note.visible and gap.mmd.visible and not gap.mmd_note.visible
    view.controls.checkpoint.value = GOOD
    assert app.wait_idle(60)


def test_recording_button_writes_the_rrd_and_says_how_to_open_it(app, view):
    show(app, view, pair=0)
    view.controls.record.value = True
    assert app.wait_idle(120)
    path = view.recording
    assert path.is_file() and path.suffix == ".rrd" and path.parent == app.options.recordings
    assert f"rerun {path}" in view.controls.record_text.content


def test_progress_bar_reports_the_running_job(app, view):
    show(app, view)
    seen = []
    original = app._on_worker_status

    def spy(status):
        seen.append((status.busy, status.fraction, status.label))
        original(status)

    app.worker._on_status = spy
    try:
        view.controls.pair.value = app.results.pairs[3].label
        assert app.wait_idle(60)
    finally:
        app.worker._on_status = original
    assert any(busy and label.endswith("pair 3") for busy, _, label in seen)
    assert seen[-1][0] is False and view.controls.progress.visible  # kept in place, empty
    assert view.controls.progress.value == 0.0


# ------------------------------------------------------------------------------------- worker


def test_worker_says_where_a_job_stands_in_the_queue():
    import threading

    gate = threading.Event()
    worker = Worker()
    try:
        worker.submit("blocker", lambda progress: gate.wait(10), key="run")
        assert _wait_for(lambda: worker.status.busy)
        worker.submit("bg", lambda p: None, priority=BACKGROUND, key="bg")
        worker.submit("mine", lambda p: None, key="mine")
        assert (worker.place("run"), worker.place("mine"), worker.place("bg"), worker.place("no")) == (
            0,
            1,
            2,
            None,
        )
    finally:
        gate.set()
        worker.close()


def test_worker_runs_by_priority_and_dedupes_keys():
    import threading

    order, gate = [], threading.Event()
    worker = Worker()
    try:
        worker.submit("blocker", lambda progress: gate.wait(10))
        background = worker.submit("bg", lambda p: order.append("bg"), priority=BACKGROUND, key="bg")
        worker.submit("first", lambda p: order.append("first"), key="a")
        again = worker.submit("first again", lambda p: order.append("twice"), key="a")
        later = worker.submit("bg2", lambda p: order.append("bg2"), priority=BACKGROUND, key="late")
        assert worker.reprioritize(lambda k: k == "late", INTERACTIVE) == 1
        failing = worker.submit("fails", lambda p: 1 / 0, priority=BACKGROUND)
        cancelled = worker.submit("dropped", lambda p: order.append("dropped"), key="drop")
        assert worker.cancel_pending(lambda k: k == "drop") == 1
        gate.set()
        assert worker.wait_idle(10)
        assert order == ["first", "bg2", "bg"]
        assert background.done() and later.done() and cancelled.cancelled()
        assert again is not None and isinstance(failing.exception(), ZeroDivisionError)
        assert not worker.status.busy
    finally:
        worker.close()
    with pytest.raises(RuntimeError, match="closed"):
        worker.submit("late", lambda p: None)


# ------------------------------------------------------------------------------- assets, CLI


def test_manifest_paths_are_relative_to_its_folder(demo_assets):
    sources = read_manifest(demo_assets)
    assert [c.name for c in sources.checkpoints] == [GOOD, OTHER, NO_POSE, BROKEN, MISSING]
    assert sources.checkpoints[0].path == demo_assets / f"{GOOD}.safetensors"
    assert sources.checkpoints[0].step == 0 and sources.split == "test"


def test_a_new_tab_opens_on_the_manifests_default_else_the_most_trained(demo_assets, tmp_path):
    assert read_manifest(demo_assets).default_checkpoint == 0  # "default": GOOD
    manifest = json.loads((demo_assets / "manifest.json").read_text())
    del manifest["default"]
    bare = tmp_path / "bare"
    bare.mkdir()
    for entry in manifest["checkpoints"]:
        entry["path"] = str(demo_assets / entry["path"])
    (bare / "manifest.json").write_text(json.dumps(manifest))
    sources = read_manifest(bare)
    assert sources.checkpoints[sources.default_checkpoint].name == OTHER  # step 1, the highest
    manifest["default"] = "nobody"
    (bare / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="'default' 'nobody' is not one of the checkpoints"):
        read_manifest(bare)
    unknown = resolve_sources(tmp_path, data=tmp_path, checkpoints=[str(tmp_path / "a.pt")])
    assert unknown.default_checkpoint == 0  # no step known: the first


def test_command_line_sources_replace_the_manifest(demo_assets, tmp_path):
    pattern = str(demo_assets / "*.safetensors")
    sources = resolve_sources(tmp_path, data=tmp_path / "d", checkpoints=[pattern], split="val")
    assert sources.manifest is None and sources.split == "val" and sources.data == tmp_path / "d"
    assert [c.path for c in sources.checkpoints] == sorted(Path(p) for p in demo_assets.glob("*.safetensors"))
    with pytest.raises(ValueError, match="no file matches"):
        expand_checkpoints([str(tmp_path / "*.pt")])
    assert expand_checkpoints([str(tmp_path / "later.pt")]) == [tmp_path / "later.pt"]  # listed, errors later
    run = tmp_path / "run" / "checkpoints"
    same = resolve_sources(tmp_path, data=tmp_path, checkpoints=[str(run / "a.pt"), str(tmp_path / "a.pt")])
    assert [c.name for c in same.checkpoints] == ["run/a", "a"]
    twice = resolve_sources(
        tmp_path, data=tmp_path, checkpoints=[str(tmp_path / "x/a.pt"), str(tmp_path / "a.pt")]
    )
    assert [c.name for c in twice.checkpoints] == ["a", "a (2)"]
    assert isinstance(twice.checkpoints[0], CheckpointSource)


@pytest.mark.parametrize(
    ("content", "says"),
    [
        ("{not json", "not valid JSON"),
        ('{"data": "d"}', "missing 'checkpoints'"),
        ('{"data": "d", "checkpoints": []}', "non-empty"),
    ],
)
def test_bad_manifests_name_the_file(tmp_path, content, says):
    (tmp_path / "manifest.json").write_text(content)
    with pytest.raises(ValueError, match=says) as error:
        read_manifest(tmp_path)
    assert str(tmp_path / "manifest.json") in str(error.value)


def test_app_py_without_a_manifest_says_so_in_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, str(REPO / "app.py"), "--assets", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "manifest.json not found" in lines[0] and "--data" in lines[0]


@pytest.mark.parametrize(
    ("changes", "says"),
    [({"port": 70000}, "--port"), ({"threads": -1}, "--threads"), ({"demo_pairs": -2}, "--demo-pairs")],
)
def test_bad_options_name_the_argument(changes, says):
    with pytest.raises(ValueError, match=says):
        AppOptions(**changes)


# ------------------------------------------------------------------------------------- structure


def test_the_app_imports_without_torch():
    """The URL is printed before the model code loads: the server and its modules do not import torch."""
    code = "import sys, app, viz.app.server; print('torch' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


def test_no_viz_module_is_over_500_lines():
    long = {
        str(path.relative_to(REPO)): n
        for path in (REPO / "viz").rglob("*.py")
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > 500
    }
    assert not long
