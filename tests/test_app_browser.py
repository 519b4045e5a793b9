"""The app in a real browser: headless Chromium (Debian's package) driven by Playwright.

The page loads and connects over viser's websocket; the test steps the stage and switches the checkpoint
by clicking the real controls, checks that the 3D view is drawn (not blank) and changes with each, and
clicks an image patch on the picture in the 3D view.
Screenshots go to pytest's temporary folder. Needs ``bash setup.sh --dev`` (it installs Chromium).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.test_app_logic import GOOD, OTHER, demo_assets, options  # noqa: F401 - demo_assets: a fixture
from viz.app.assets import read_manifest
from viz.app.server import NEXT, App
from viz.app.state import token_at

pytest_plugins = ["tests.viz_support"]

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",  # root in CI containers
    "--enable-unsafe-swiftshader",  # software WebGL: no GPU here
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
VIEWPORT = {"width": 1400, "height": 900}


@pytest.fixture(scope="module")
def served(single_thread, demo_assets, tmp_path_factory):  # noqa: F811 - the imported fixture
    """The app with both checkpoints' first pair already traced (the cache makes the switch quick)."""
    app = App(read_manifest(demo_assets), options(tmp_path_factory.mktemp("browser_app")))
    assert app.wait_idle(120)
    app.worker.submit("warm", lambda progress: app.jobs.trace(1, 0, progress))
    assert app.wait_idle(120)
    yield app
    app.close()


def _decode(png: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_COLOR)


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels whose colour moved by more than 30 levels in some channel."""
    return float(np.mean(np.abs(a.astype(int) - b.astype(int)).max(axis=-1) > 30))


def _wait(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.1)


def _settled_shot(canvas, before: np.ndarray | None, timeout: float = 30.0) -> np.ndarray:
    """A canvas screenshot once it differs from ``before`` (if given) and has stopped changing."""
    deadline = time.monotonic() + timeout
    shot = _decode(canvas.screenshot())
    while time.monotonic() < deadline:
        time.sleep(0.5)
        again = _decode(canvas.screenshot())
        moved = before is None or _changed(again, before) > 0.002
        if moved and _changed(again, shot) < 0.0005:
            return again
        shot = again
    return shot


def test_browser_steps_the_stage_and_switches_checkpoint(served, tmp_path):
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} not found: `bash setup.sh --dev` installs Debian's chromium")
    from playwright.sync_api import sync_playwright

    app = served
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(app.url)
            _wait(lambda: len(app.server.get_clients()) > 0, 60, "the page's websocket")
            page.get_by_text("Connected").wait_for(timeout=60_000)
            canvas = page.locator("canvas").first
            canvas.wait_for(timeout=60_000)

            inputs = _settled_shot(canvas, None)
            page.screenshot(path=str(tmp_path / "0-inputs.png"))
            assert inputs.std() > 10, "the 3D view is blank"

            for _ in range(2):
                page.get_by_role("button", name=NEXT).click()
            _wait(lambda: app.state.stage == 2, 30, "stage 2 on the server")
            variance = _settled_shot(canvas, inputs)
            page.screenshot(path=str(tmp_path / "2-variance.png"))
            assert variance.std() > 10
            assert _changed(inputs, variance) > 0.002, "stepping the stage did not change the 3D view"

            page.get_by_label("Checkpoint").click()
            page.get_by_role("option", name=OTHER).click()
            _wait(lambda: app.state.checkpoint == 1 and app.wait_idle(0.1), 60, f"checkpoint {OTHER}")
            assert app._shown[0].geometry.trace.info.checkpoint == OTHER
            other = _settled_shot(canvas, variance)
            page.screenshot(path=str(tmp_path / "2-variance-other-checkpoint.png"))
            assert other.std() > 10
            assert _changed(variance, other) > 0.002, "switching checkpoint did not change the 3D view"

            # A click on the picture: looking through the ground-truth camera, the canvas centre is the
            # principal point, so the selected patch is the one around it.
            page.get_by_role("button", name="Look through the ground-truth camera").click()
            looking = _settled_shot(canvas, other)
            box = canvas.bounding_box()
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            _wait(lambda: app.state.selected_token is not None, 30, "the clicked patch on the server")
            trace = app._shown[0].geometry.trace
            principal = trace.inputs.intrinsics[:2, 2]
            around = {token_at(trace, principal + d, 0) for d in np.mgrid[-2:3, -2:3].reshape(2, -1).T}
            assert app.state.selected_token in around
            _settled_shot(canvas, looking)
            page.screenshot(path=str(tmp_path / "2-clicked-patch.png"))
            assert not any(m.startswith("error") for m in app.messages)
        finally:
            browser.close()
    assert len(list(tmp_path.glob("*.png"))) == 4
