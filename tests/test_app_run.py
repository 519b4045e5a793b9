"""app.py --run: the app follows a training run folder (checkpoints appear and disappear without a restart,
never read half-written) and its Run tab draws the timeline rows as curves over steps."""

from __future__ import annotations

import shutil
import time

import pytest

from tests.support.app import options
from tests.support.viz import live_run
from viz.app.assets import resolve_sources
from viz.app.follow import RunFollower
from viz.app.run_tab import CHOOSE, FIGURES
from viz.app.server import App

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")


def _wait(condition, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def test_a_checkpoint_being_copied_is_listed_only_once_complete(tiny_run, tmp_path):
    live = live_run(tiny_run, tmp_path)
    follower = RunFollower(
        (live,), lambda ready, present: None, known={live / "checkpoints" / "step-0000002.pt"}
    )
    target = live / "checkpoints" / "step-0000004.pt"
    data = (tiny_run / "checkpoints" / "step-0000004.pt").read_bytes()
    with target.open("wb") as handle:  # cp, still copying: the file grows between two looks
        handle.write(data[: len(data) // 3])
        handle.flush()
        assert follower.poll()[0] == []
        handle.write(data[len(data) // 3 : 2 * len(data) // 3])
        handle.flush()
        ready, present = follower.poll()
        assert ready == [] and target in present  # there, but not complete: not listed
        handle.write(data[2 * len(data) // 3 :])
    assert follower.poll()[0] == []  # changed since the last look
    (ready,), _ = follower.poll()  # the same size and time twice: complete
    assert ready.path == target and ready.step == 4 and ready.name == "live/step-0000004"
    assert follower.poll()[0] == []  # listed once


def test_the_app_follows_a_run_folder_and_its_run_tab_draws_the_rows(tiny_run, tiny_prepared, tmp_path):
    live = live_run(tiny_run, tmp_path)
    sources = resolve_sources(tmp_path / "no-assets", runs=[live], data=tiny_prepared, split="test")
    assert [c.name for c in sources.checkpoints] == ["live/step-0000002"] and sources.runs == (live,)
    app = App(sources, options(tmp_path, follow_seconds=0.2, timeline_pairs=2))
    try:
        view = app.local_session()
        assert app.wait_idle(240)
        panel = view.panels.run
        assert panel is not None and "measured 1 / 1 checkpoints on 2 test pairs" in panel.info.content
        assert all(handle.visible for handle in panel.figures)
        registration = panel.figures[[t for t, _ in FIGURES].index("Registration")].figure
        assert {t.name for t in registration.data} >= {"RR", "IR", "PIR"}
        assert list(registration.data[0].x) == [2]

        # The trainer writes step 4 (temporary file, then a rename): listed within a few polls.
        staged = live / "checkpoints" / ".step-0000004.pt.tmp"
        shutil.copyfile(tiny_run / "checkpoints" / "step-0000004.pt", staged)
        staged.rename(live / "checkpoints" / "step-0000004.pt")
        _wait(lambda: "live/step-0000004" in view.controls.checkpoint.options, 30, "step 4 listed")
        _wait(lambda: app.wait_idle(0.1) and "measured 2 / 2" in panel.info.content, 240, "step 4 measured")
        assert list(panel.figures[0].figure.data[0].x) == [2, 4]
        assert list(panel.open.options) == [CHOOSE, "live/step-0000002", "live/step-0000004"]

        # Opening a step from the Run tab shows it in this tab.
        panel.open.value = "live/step-0000004"
        assert app.wait_idle(120)
        assert view.state.checkpoint == 1 and view.shown[0].geometry.trace.info.step == 4

        # --keep-last prunes step 2: it leaves the choices, nothing says error.
        messages = len(view.messages)
        (live / "checkpoints" / "step-0000002.pt").unlink()
        _wait(lambda: "live/step-0000002" not in view.controls.checkpoint.options, 30, "step 2 unlisted")
        _wait(lambda: "measured 1 / 1" in panel.info.content, 30, "the Run tab without step 2")
        assert list(view.controls.checkpoint.options) == ["live/step-0000004"]
        assert not [m for m in view.messages[messages:] if "rror" in m]
    finally:
        app.close()


def test_run_folders_without_checkpoints_are_one_line(tmp_path, tiny_prepared):
    empty = tmp_path / "empty"
    (empty / "checkpoints").mkdir(parents=True)
    with pytest.raises(ValueError, match="no step-<n>.pt checkpoints yet") as error:
        resolve_sources(tmp_path, runs=[empty], data=tiny_prepared)
    assert str(empty) in str(error.value)
    with pytest.raises(ValueError, match="not a folder"):
        resolve_sources(tmp_path, runs=[tmp_path / "nowhere"], data=tiny_prepared)
