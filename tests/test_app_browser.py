"""The app in a real browser: headless Chromium (Debian's package) driven by Playwright.

A page loads and connects over viser's websocket and gets its own session; the tests step the stage and
switch the checkpoint by clicking the real controls, check that the 3D view is drawn (not blank) and
changes with each, click an image patch on the picture in the 3D view, check that a second tab keeps its
own view while the first changes, and that an app started with a token serves only the URL carrying it.
Screenshots go to pytest's temporary folder. Needs ``bash setup.sh --dev`` (it installs Chromium).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from tests.support.app import GOOD, OTHER, options
from tests.support.browser import CHROMIUM, CHROMIUM_ARGS, VIEWPORT, changed, settled_shot, wait
from viz.analysis.atlas import STEPPER_STAGE
from viz.app.assets import read_manifest
from viz.app.atlas_tab import row_label
from viz.app.controls import IDLE, NEXT
from viz.app.server import App
from viz.app.state import token_at
from viz.trace.stages import VIEW_STAGES

pytest_plugins = ["tests.support.viz"]


@pytest.fixture(scope="module")
def served(single_thread, demo_assets, tmp_path_factory):
    """The app with both checkpoints' first pair already traced (the cache makes the switch quick)."""
    app = App(read_manifest(demo_assets), options(tmp_path_factory.mktemp("browser_app")))
    assert app.wait_idle(120)
    app.worker.submit("warm", lambda progress: app.jobs.trace(1, 0, progress))
    assert app.wait_idle(120)
    yield app
    app.close()


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} not found: `bash setup.sh --dev` installs Debian's chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            yield browser
        finally:
            browser.close()


def _open(browser, app: App, url: str | None = None):
    """A new tab on the app, connected and drawn; returns (page, its session, its canvas)."""
    before = set(app.sessions)
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(url or app.url)
    wait(lambda: set(app.sessions) - before, 60, "the tab's session")
    (client_id,) = set(app.sessions) - before
    page.get_by_text("Connected").wait_for(timeout=60_000)
    canvas = page.locator("canvas").first
    canvas.wait_for(timeout=60_000)
    return page, app.sessions[client_id], canvas


def test_browser_steps_the_stage_and_switches_checkpoint(served, browser, tmp_path):
    app = served
    page, session, canvas = _open(browser, app)
    try:
        inputs = settled_shot(canvas, None)
        page.screenshot(path=str(tmp_path / "0-inputs.png"))
        assert inputs.std() > 10, "the 3D view is blank"

        for _ in range(2):
            page.get_by_role("button", name=NEXT).click()
        wait(lambda: session.state.stage == 2, 30, "stage 2 on the server")
        variance = settled_shot(canvas, inputs)
        page.screenshot(path=str(tmp_path / "2-variance.png"))
        assert variance.std() > 10
        assert changed(inputs, variance) > 0.002, "stepping the stage did not change the 3D view"

        page.get_by_label("Checkpoint").click()
        page.get_by_role("option", name=OTHER).click()
        wait(lambda: session.state.checkpoint == 1 and app.wait_idle(0.1), 60, f"checkpoint {OTHER}")
        assert session.shown[0].geometry.trace.info.checkpoint == OTHER
        other = settled_shot(canvas, variance)
        page.screenshot(path=str(tmp_path / "2-variance-other-checkpoint.png"))
        assert other.std() > 10
        assert changed(variance, other) > 0.002, "switching checkpoint did not change the 3D view"

        # A click on the picture: looking through the ground-truth camera, the canvas centre is the
        # principal point, so the selected patch is the one around it.
        page.get_by_role("button", name="Look through the ground-truth camera").click()
        looking = settled_shot(canvas, other)
        box = canvas.bounding_box()
        page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        wait(lambda: session.state.selected_token is not None, 30, "the clicked patch on the server")
        trace = session.shown[0].geometry.trace
        principal = trace.sample.intrinsics[:2, 2]
        around = {token_at(trace, principal + d, 0) for d in np.mgrid[-2:3, -2:3].reshape(2, -1).T}
        assert session.state.selected_token in around
        settled_shot(canvas, looking)
        page.screenshot(path=str(tmp_path / "2-clicked-patch.png"))
        assert not any(m.startswith("error") for m in session.messages)
    finally:
        page.close()
    assert len(list(tmp_path.glob("*.png"))) == 4


def _coloured(shot: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels clearly red or green (match lines), not the grey of the fragment or white."""
    b, g, r = (shot[..., i].astype(int) for i in range(3))
    return (r - np.maximum(g, b) > 50) | (g - np.maximum(r, b) > 50)


def test_checkpoint_b_draws_its_coarse_matches_in_their_colours(served, browser, tmp_path):
    app = served
    page, session, canvas = _open(browser, app)
    try:
        before = settled_shot(canvas, None)
        for _ in range(4):  # the coarse matches, in A alone first: B's lines exist but are hidden
            page.get_by_role("button", name=NEXT).click()
        wait(lambda: session.state.stage == 4, 30, "stage 4 on the server")
        alone = settled_shot(canvas, before)
        page.get_by_label("Compare with").click()
        page.get_by_role("option", name=OTHER).click()
        wait(lambda: session.shown[1].geometry is not None and app.wait_idle(0.1), 60, "B drawn")
        both = settled_shot(canvas, alone)
        page.screenshot(path=str(tmp_path / "side-by-side.png"))
        b = session.scenes[1]
        assert b.coarse.visible and len(b.coarse.points) > 10
        held = np.unique(b.coarse.colors.reshape(-1, 3), axis=0)
        assert {tuple(c) for c in held} <= {(40, 200, 90), (235, 50, 50)}  # green / red on the server
        # B's line pixels: those that change when only its coarse lines are hidden; they must be in colour.
        for scene in session.scenes:
            with app.lock:
                scene.coarse.visible = False
            hidden = settled_shot(canvas, both)
            with app.lock:
                scene.coarse.visible = True
            lines = np.abs(both.astype(int) - hidden.astype(int)).max(axis=-1) > 30
            assert lines.sum() > 20, f"{scene.root}: its coarse lines are not on screen"
            share = float(_coloured(both)[lines].mean())
            assert share > 0.5, f"{scene.root}: {share:.0%} of its coarse-line pixels are red or green"
            both = settled_shot(canvas, hidden)
    finally:
        page.close()


def test_at_the_pose_stage_reset_view_keeps_the_estimated_camera_in_the_canvas(served, browser, tmp_path):
    """Reset view once left the estimated camera off-screen: its frustum's pixels (those that change when
    only it is hidden) must be on the canvas, clear of its edges."""
    app = served
    page, session, canvas = _open(browser, app)
    try:
        before = settled_shot(canvas, None)
        for _ in range(len(VIEW_STAGES) - 1):
            page.get_by_role("button", name=NEXT).click()
        wait(lambda: session.state.stage == len(VIEW_STAGES) - 1, 30, "the pose stage on the server")
        page.get_by_role("button", name="Reset view").click()
        shown = settled_shot(canvas, before)
        page.screenshot(path=str(tmp_path / "pose-reset.png"))
        scene = session.scenes[0]
        assert scene.est_frame.visible and session.shown[0].geometry.est_camera is not None
        with app.lock:
            scene.est_frame.visible = False
        hidden = settled_shot(canvas, shown)
        with app.lock:
            scene.est_frame.visible = True
        estimate = np.abs(shown.astype(int) - hidden.astype(int)).max(axis=-1) > 30  # (H, W)
        assert estimate.sum() > 50, "the estimated camera is not on screen"
        rows, cols = np.nonzero(estimate)
        height, width = estimate.shape
        assert rows.min() > 2 and cols.min() > 2 and rows.max() < height - 3 and cols.max() < width - 3, (
            "the estimated camera runs off the canvas"
        )
    finally:
        page.close()


def test_the_controls_keep_their_place_while_a_job_comes_and_goes(served, browser, tmp_path):
    """The progress line appeared with a job and went with it, moving every control below by 17 px."""
    app = served
    page, session, _ = _open(browser, app)
    release = threading.Event()

    def job(progress) -> None:
        progress(0.5, "half way")
        release.wait(30)

    try:
        checkpoint = page.get_by_label("Checkpoint")
        idle = checkpoint.bounding_box()
        app.worker.submit("a slow job", job)
        page.get_by_text("a slow job: half way").wait_for(timeout=30_000)
        busy = checkpoint.bounding_box()
        release.set()
        assert app.wait_idle(30)
        page.get_by_text(IDLE).wait_for(timeout=30_000)
        again = checkpoint.bounding_box()
        page.screenshot(path=str(tmp_path / "idle-again.png"))
        assert idle["y"] == busy["y"] == again["y"], (idle["y"], busy["y"], again["y"])
    finally:
        release.set()
        page.close()


def test_two_tabs_keep_their_own_views(served, browser, tmp_path):
    app = served
    first, one, canvas_one = _open(browser, app)
    second, two, canvas_two = _open(browser, app)
    try:
        wait(
            lambda: one.shown[0].geometry is not None and two.shown[0].geometry is not None, 60, "both drawn"
        )
        seen_two = settled_shot(canvas_two, None)
        camera_two = np.array(two.host.camera.position)
        # Change everything in the first tab: checkpoint, stage, selection and camera.
        first.get_by_label("Checkpoint").click()
        first.get_by_role("option", name=OTHER).click()
        for _ in range(3):
            first.get_by_role("button", name=NEXT).click()
        first.get_by_role("button", name="Look through the ground-truth camera").click()
        wait(lambda: one.state.checkpoint == 1 and one.state.stage == 3 and app.wait_idle(0.1), 60, "tab 1")
        seen_one = settled_shot(canvas_one, None)
        first.screenshot(path=str(tmp_path / "tab-1.png"))
        assert one.shown[0].geometry.trace.info.checkpoint == OTHER
        # The second tab still shows its own choice, on the server and on screen.
        assert (two.state.checkpoint, two.state.stage) == (0, 0)
        assert two.shown[0].geometry.trace.info.checkpoint == GOOD
        assert two.controls.checkpoint.value == GOOD and two.controls.stage.value == 0
        np.testing.assert_allclose(two.host.camera.position, camera_two, atol=1e-6)
        again_two = settled_shot(canvas_two, None)
        second.screenshot(path=str(tmp_path / "tab-2.png"))
        assert changed(seen_two, again_two) < 0.002, "the second tab's view changed with the first's"
        assert changed(seen_one, again_two) > 0.002, "both tabs show the same picture"
        # One model run served both tabs: the shared results hold one trace per (checkpoint, pair).
        assert {(app.results.content(c), 0) for c in (0, 1)} <= set(app.results.geometries)
    finally:
        first.close()
        second.close()
    wait(lambda: one not in app.sessions.values() and two not in app.sessions.values(), 30, "tabs gone")


def test_atlas_tab_opens_a_pair_at_its_failing_stage(served, browser, tmp_path):
    app = served
    page, session, _ = _open(browser, app)
    try:
        page.get_by_role("tab", name="Atlas").click()
        page.get_by_role("button", name="Compute the atlas of the checkpoints on screen").click()
        tab = session.panels.atlas
        wait(lambda: tab.rows and app.wait_idle(0.1), 180, "the atlas on the server")
        page.get_by_text(f"{len(tab.rows)} of {len(tab.rows)} pairs").wait_for(timeout=30_000)
        row = next(r for r in reversed(tab.rows) if r.index != session.state.pair)
        page.get_by_label("Open pair").click()
        page.get_by_role("option", name=row_label(row), exact=True).click()
        stage = VIEW_STAGES.index(STEPPER_STAGE[row.stage])
        wait(lambda: (session.state.pair, session.state.stage) == (row.index, stage), 30, "the row opened")
        wait(lambda: app.wait_idle(0.1), 60, "its trace")
        assert session.shown[0].geometry.trace.sample.index == row.index
        page.screenshot(path=str(tmp_path / "atlas.png"))
    finally:
        page.close()


def test_a_token_gates_every_tab(demo_assets, browser, tmp_path):
    app = App(read_manifest(demo_assets), options(tmp_path, token="s3cret-Token"))
    try:
        assert app.wait_idle(120)
        assert "token=s3cret-Token" in app.url
        with pytest.raises(RuntimeError, match="not with a token"):
            app.local_session()
        plain = f"http://{app.server.get_host()}:{app.server.get_port()}/"
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(plain)
        page.get_by_text("Access denied").wait_for(timeout=60_000)
        assert app.refused and not app.sessions  # nothing was built for it
        page.goto(plain + "?websocket=ws://" + plain.split("//")[1] + "?token=wrong")
        wait(lambda: len(app.refused) >= 2, 60, "the wrong token refused")
        assert not app.sessions
        page.close()
        page, session, _ = _open(browser, app)
        assert session.controls.pair.options[0] == app.results.pairs[0].label
        page.close()
    finally:
        app.close()


def test_a_checkpoint_copied_into_a_followed_run_appears_in_the_browser(
    tiny_run, tiny_prepared, browser, tmp_path
):
    """app.py --run: the trainer writes a new checkpoint while a tab is open; the tab lists it and its Run tab
    counts it, without a reload."""
    import shutil

    from tests.support.viz import live_run
    from viz.app.assets import resolve_sources

    live = live_run(tiny_run, tmp_path)
    sources = resolve_sources(tmp_path, runs=[live], data=tiny_prepared, split="test")
    app = App(sources, options(tmp_path, follow_seconds=0.5, timeline_pairs=2))
    try:
        page, session, _ = _open(browser, app)
        page.get_by_role("tab", name="Run").click()
        page.get_by_text("measured 1 / 1 checkpoints").wait_for(timeout=120_000)
        staged = live / "checkpoints" / ".step-0000004.pt.tmp"  # the trainer's write, then its rename
        shutil.copyfile(tiny_run / "checkpoints" / "step-0000004.pt", staged)
        staged.rename(live / "checkpoints" / "step-0000004.pt")
        page.get_by_text("measured 2 / 2 checkpoints").wait_for(timeout=120_000)
        page.screenshot(path=str(tmp_path / "run-tab.png"))
        page.get_by_label("Checkpoint", exact=True).click()  # not the Run tab's "Open checkpoint"
        page.get_by_role("option", name="live/step-0000004").click()
        wait(lambda: session.state.checkpoint == 1 and app.wait_idle(0.1), 60, "step 4 opened")
        assert session.shown[0].geometry.trace.info.step == 4
    finally:
        page.close()
        app.close()


@pytest.mark.parametrize("launch", range(2))
def test_a_cold_launch_opens_framed_as_reset_view_frames_it(demo_assets, browser, tmp_path, launch):
    """The first view is the framing "Reset view" gives: on a cold launch (nothing cached, the tab open
    before its pair is ready) it once ran off the bottom in 3 of 4 launches."""
    app = App(read_manifest(demo_assets), options(tmp_path))
    try:
        page, session, canvas = _open(browser, app)
        wait(lambda: session.shown[0].geometry is not None and app.wait_idle(0.1), 120, "the first pair")
        first = settled_shot(canvas, None)
        page.get_by_role("button", name="Reset view").click()
        reset = settled_shot(canvas, None)
        page.screenshot(path=str(tmp_path / f"framed-{launch}.png"))
        assert changed(first, reset) < 0.002, "the first view is not the reset view"
        page.close()
    finally:
        app.close()
