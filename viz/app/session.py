"""One view of the app: a browser tab's own pair, checkpoints, stage, selection, camera, GUI and scenes.

A :class:`Session` builds its controls (:mod:`viz.app.controls`) and two checkpoint scenes in the GUI and
scene APIs it is given: a viser client's own, so that tabs never see each other's choices, or the
server's (for tests and benchmarks). A callback changes the :class:`viz.app.state.ViewState` and redraws;
traces come from :class:`viz.app.results.SharedResults`. Setting a control's ``.value`` from Python runs
the same callback a browser does.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from viz.app import layout
from viz.app.controls import NEXT, NO_COMPARISON, PREVIOUS, build_gui, show_checkpoint
from viz.app.loading import show_progress, status_text
from viz.app.panels import color_legend, show_look_through, stage_markdown
from viz.app.recording import RecordingBox
from viz.app.results import USER_PAIRS_GAP, SharedResults
from viz.app.scene import CheckpointScene, Shown, TraceGeometry
from viz.app.selection import Selection
from viz.app.state import SIDE_BY_SIDE, ViewState
from viz.app.worker import one_line
from viz.trace.stages import POSE, VIEW_STAGES

if TYPE_CHECKING:
    import viser

    from viz.app.assets import Sources
    from viz.app.worker import Worker, WorkerStatus


class Session:
    """One view.

    Args:
        host: where its handles live: a ``viser.ClientHandle`` (one tab) or the ``viser.ViserServer``.
        cameras: the clients whose cameras "look through" / "reset view" move (the tab's own).
        sources, results, worker: the app's, shared by every session.
        lock: the app's lock, held by every callback.
        recordings: where "Write Rerun recording" puts its files.
    """

    def __init__(
        self,
        host: viser.ClientHandle | viser.ViserServer,
        cameras: Callable[[], list[viser.ClientHandle]],
        sources: Sources,
        results: SharedResults,
        worker: Worker,
        lock: threading.RLock,
        recordings,
    ) -> None:
        self.host, self._cameras, self.recordings = host, cameras, recordings
        self.sources, self.results, self.worker, self.lock = sources, results, worker, lock
        self.names = results.names
        self.state = ViewState(checkpoint=sources.default_checkpoint)
        self.selection = Selection()
        self.messages: list[str] = []  # every status message shown, newest last (for tests and logs)
        self.timings: dict[str, float] = {}  # seconds the latest stage change / patch click took
        self.shown = [Shown(), Shown()]
        self.first_drawn = threading.Event()  # set once the first pair is on screen
        self._framed: tuple | None = None  # what the view was last framed for (see _frame)
        self.framing = layout.Framing()  # where reset_view put each tab's camera
        self._closed = False
        host.scene.set_up_direction("-y")  # the cloud frame is a camera frame: y points down
        self.scenes = [CheckpointScene(host.scene, root, self._on_scene_click) for root in ("/a", "/b")]
        first = self.state.checkpoint
        self.controls, self.panels = build_gui(
            host.gui, self.names, sources.checkpoints[first], first, runs=bool(sources.runs)
        )
        self.rerun = RecordingBox(self.controls.record_text, worker, results.jobs, recordings, lock)
        self._wire()

    # ================================================================================= wiring

    def _wire(self) -> None:
        c = self.controls
        c.pair.on_update(lambda _: self._guarded(self._on_pair))
        c.checkpoint.on_update(lambda _: self._guarded(self._on_checkpoint))
        c.stage.on_update(lambda _: self._guarded(self._on_stage))
        c.stage_step.on_click(lambda event: self._guarded(self._on_step, event.target.value))
        c.color.on_update(lambda _: self._guarded(self._on_view))
        c.scale.on_update(lambda _: self._guarded(self._on_view))
        c.look_through.on_click(lambda _: self._guarded(self.look_through))
        c.reset_view.on_click(lambda _: self._guarded(self.reset_view))
        c.clear_selection.on_click(lambda _: self._guarded(self.select_pixel, None))
        c.compare.on_update(lambda _: self._guarded(self._on_compare))
        c.compare_layout.on_update(lambda _: self._guarded(self._on_compare))
        c.compare_show.on_click(lambda event: self._guarded(self._on_compare_show, event.target.value))
        c.record.on_click(lambda _: self._guarded(self.write_recording))
        self.panels.atlas.wire(self._guarded, self.open_pair, self.request_atlas)
        if self.panels.run is not None:
            self.panels.run.wire(self._guarded, self.open_checkpoint)

    def _guarded(self, action: Callable, *args: Any) -> None:
        """Run a GUI action under the lock; an unexpected error becomes a message, not a dead app."""
        try:
            with self.lock:
                if not self._closed:
                    action(*args)
        except Exception as error:  # noqa: BLE001 - the app must keep running
            self._message(f"error: {one_line(error)}", error=True)

    def close(self) -> None:
        """Stop reacting (the tab is gone); its handles went with its connection."""
        self._closed = True

    # ============================================================================== callbacks

    def _on_pair(self) -> None:
        index = self.results.pair_index(self.controls.pair.value)
        if index is None or index == self.state.pair:
            return
        self.state.pair = index
        self.state.selected_token = None
        self.selection.select(None, None)
        self.rerun.clear()
        self._refresh()

    def _on_checkpoint(self) -> None:
        index = self.names.index(self.controls.checkpoint.value)
        show_checkpoint(self.controls, self.sources.checkpoints[index])
        if index == self.state.checkpoint:
            return
        self.state.checkpoint = index
        self.rerun.clear()
        self._refresh()
        self.results.queue_background(index)
        self.gap_changed()
        self.atlas_changed()
        self.run_changed()
        self.checkpoints_changed()  # one unlisted while it was shown leaves the choices now

    def _on_stage(self) -> None:
        start = time.perf_counter()
        stage = int(np.clip(int(self.controls.stage.value), 0, len(VIEW_STAGES) - 1))
        if stage != self.controls.stage.value:
            self.controls.stage.value = stage  # runs this again with the clamped value
            return
        self.state.stage = stage
        self.controls.stage_text.content = stage_markdown(stage)
        self._redraw_stage()
        self.timings["stage"] = time.perf_counter() - start

    def _on_step(self, which: str) -> None:
        self.set_stage(self.state.stage + (1 if which == NEXT else -1 if which == PREVIOUS else 0))

    def _on_view(self) -> None:
        self.state.color_mode = self.controls.color.value
        self.controls.color_legend.content = color_legend(self.state.color_mode)
        self.state.scale = int(self.controls.scale.value[0])
        self._redraw_stage()

    def _on_compare(self) -> None:
        value = self.controls.compare.value
        self.state.compare = None if value == NO_COMPARISON else self.names.index(value)
        self.state.compare_layout = self.controls.compare_layout.value
        self.controls.compare_show.visible = self.state.compare is not None and not self._side_by_side
        if self.state.compare is not None and self.results.background:
            self.results.atlas.request(self.state.compare)
        self._refresh()
        self._frame()
        if self.state.compare is None:
            self._status_line()  # B's line goes with B, and A's name loses its "A: "
        self.atlas_changed()

    def _on_compare_show(self, which: str) -> None:
        self.state.show_second = which == "B"
        self._place_scenes()
        self._update_look_through()

    def _on_scene_click(self, scene: CheckpointScene, camera: str, origin, direction) -> None:
        self._guarded(self.click_ray, self.scenes.index(scene), camera, origin, direction)

    # ============================== actions: public, tests and benchmarks drive what the callbacks do

    def set_stage(self, stage: int) -> None:
        """Show ``stage`` (0-7, clamped) in every scene on screen, as the stage slider does."""
        with self.lock:
            stage = int(np.clip(stage, 0, len(VIEW_STAGES) - 1))
            if self.controls.stage.value != stage:
                self.controls.stage.value = stage  # runs _on_stage
            else:
                self._on_stage()

    def select_pixel(self, uv: np.ndarray | None, slot: int = 0) -> None:
        """Select the image patch under pixel ``uv`` of ``slot``'s image (None clears the selection)."""
        with self.lock:
            start = time.perf_counter()
            geometry = self.shown[slot].geometry
            if uv is not None and (geometry is None or self.shown[slot].kept):
                return  # nothing to click, or a previous view about to be replaced
            self.selection.select(uv, geometry)
            self._redraw_stage()
            self.timings["click"] = time.perf_counter() - start

    def click_ray(self, slot: int, camera: str, origin, direction) -> None:
        """A click on ``slot``'s image plane or frustum (``camera`` "gt" / "est") as a world-space ray."""
        uv = self.scenes[slot].pixel_from_ray(camera, origin, direction)
        if uv is not None:
            self.select_pixel(uv, slot)

    def look_through(self) -> None:
        """Put this view's camera at the ground-truth camera: the image plane fills the view."""
        with self.lock:
            slot = 1 if self._toggled_to_second else 0
            geometry = self.shown[slot].geometry
            if geometry is None:
                return
            for scene in self.scenes:
                scene.looking_through(True)
            for client in self._cameras():
                offset = self.scenes[slot].offset
                layout.move_camera(client, layout.through_gt_camera(geometry, offset, client.camera.aspect))

    def camera_reported(self, client: viser.ClientHandle, first: bool) -> None:
        """A tab's camera reported: frame it at its first report (framing before that moved nothing), and
        again when its canvas changed shape under the app's framing (the panels dock after it)."""
        if self._framed is not None and (first or self.framing.resized(client)):
            self._guarded(self.reset_view)

    def reset_view(self) -> None:
        """A view from behind and above the picture's camera that fits everything on screen."""
        with self.lock:
            first = self.shown[0].geometry
            if first is None:
                return
            drawn = [(first, self.scenes[0].offset)]
            if self._side_by_side and self.shown[1].geometry is not None:
                drawn.append((self.shown[1].geometry, self.scenes[1].offset))
            for scene in self.scenes:
                scene.looking_through(False)
            for client in self._cameras():
                view = layout.overview(drawn, client.camera.aspect, estimate=self.state.stage == POSE)
                layout.move_camera(client, view)
                self.framing.moved(client, view)

    def open_pair(self, pair: int, stage: str) -> None:
        """Show ``pair`` at the stepper stage named ``stage``, as a row of the Atlas tab opens it."""
        with self.lock:
            self.controls.pair.value = self.results.pairs[pair].label  # runs _on_pair
            self.set_stage(VIEW_STAGES.index(stage))

    def request_atlas(self) -> None:
        """Measure the failure atlas of the checkpoints on screen in the background (the tab's button)."""
        with self.lock:
            for checkpoint in self.state.slots:
                self.results.atlas.request(checkpoint)
            self.atlas_changed()

    def write_recording(self) -> None:
        """Write the current pair's Rerun recording (checkpoint A) in the background; say how to open it."""
        with self.lock:
            geometry = self.shown[0].geometry
            if geometry is None:
                self.controls.record_text.content = "Nothing to record yet."
                return
            self.rerun.write(geometry.trace, f"pair {self.state.pair}, {self.names[self.state.checkpoint]}")

    @property
    def recording(self):
        """The latest recording written."""
        return self.rerun.path

    # ====================================================================== shared results in

    def pairs_loaded(self) -> None:
        results = self.results
        if results.pairs_error is not None:
            self._message(results.pairs_error, error=True)
            self.controls.pair.options = ["(no pairs)"]
            return
        labels = [p.label for p in results.pairs]
        self.controls.pair.options = labels
        self.controls.pair.value = labels[self.state.pair]
        self.controls.pair.disabled = False
        self._message(self.results.pairs_description())
        self._refresh()
        self.atlas_changed()

    def trace_arrived(self, checkpoint: int, pair: int) -> None:
        if self._closed or pair != self.state.pair or checkpoint not in self.state.slots:
            return
        key = (checkpoint, pair)
        if key in self.results.errors:
            for slot, shown in enumerate(self.shown):
                if (shown.checkpoint, shown.pair) == key and shown.kept:  # the previous view goes now
                    self._blank(slot, Shown(checkpoint, pair))
            self._message(self.results.errors[key], error=True)
            return
        geometry = self.results.geometry(checkpoint, pair)
        for slot, shown in enumerate(self.shown):
            current = shown.geometry is not None and self.results.is_current(checkpoint, shown.geometry)
            stale = shown.kept or not current
            if shown.checkpoint == checkpoint and shown.pair == pair and stale:
                self._draw(slot, geometry)
        self._place_scenes()

    def metrics_changed(self) -> None:
        if self._closed:
            return
        rows = [
            (self._slot_name(slot), s.geometry.trace.metrics, int(s.geometry.trace.ransac_inliers.sum()))
            for slot, s in enumerate(self.shown)
            if s.geometry is not None and not s.kept
        ]
        self.panels.metrics.show_pair(rows)
        self.panels.metrics.show_demo(self.results.demo_summaries())

    def gap_changed(self) -> None:
        if not self._closed:
            r = self.results
            refused = USER_PAIRS_GAP if r.user_pairs else None
            wait = r.gap_wait(self.state.checkpoint, self.worker.status)
            self.panels.gap.show(
                r.gap, self.names, self.state.checkpoint, r.gap_errors, refused, r.background, wait
            )

    def checkpoints_changed(self) -> None:
        """A followed run listed or unlisted checkpoints: the choices follow (what is shown stays)."""
        if self._closed:
            return
        listed = self.results.listed(keep=self.state.slots)
        self.controls.checkpoint.options = listed
        compare = self.controls.compare
        compare.options = (compare.options[0], *listed)  # "no comparison" first

    def run_changed(self) -> None:
        if not self._closed and self.panels.run is not None:
            self.panels.run.show(self.results.timeline.view(), self.state.checkpoint)

    def open_checkpoint(self, index: int) -> None:
        """Show checkpoint ``index`` (the Run tab's "Open checkpoint")."""
        if index not in self.results.gone or index in self.state.slots:
            self.controls.checkpoint.value = self.names[index]  # runs _on_checkpoint

    def atlas_changed(self) -> None:
        if not self._closed:
            self.panels.atlas.show(self.results.atlas.view(self.state.slots))

    def worker_status(self, status: WorkerStatus) -> None:
        if self._closed:
            return
        show_progress(self.controls.progress, self.controls.progress_text, status)
        # What the Gap and Atlas tabs' jobs wait behind, as the status line says for the traces.
        self.panels.gap.waiting(self.results.gap_wait(self.state.checkpoint, status))
        self.panels.atlas.waiting([self.results.atlas.wait(c, status) for c in self.state.slots])
        if any(s.kept or s.geometry is None for s in self.shown[: len(self.state.slots)]):
            self._status_line(status)  # what the loading slots wait behind now

    def wanted(self) -> set[tuple[int, int]]:
        """The (checkpoint, pair) traces this view shows."""
        return {(checkpoint, self.state.pair) for checkpoint in self.state.slots}

    # ================================================================================ drawing

    def _refresh(self) -> None:
        """Bring each scene to (its checkpoint, the pair); request the traces that are not in memory."""
        if not self.results.pairs:
            return
        slots = self.state.slots
        for slot in range(2):
            if slot >= len(slots):
                self._blank(slot, Shown())
                continue
            checkpoint, pair = slots[slot], self.state.pair
            shown = self.shown[slot]
            if (
                shown.checkpoint == checkpoint
                and shown.pair == pair
                and shown.geometry is not None
                and not shown.kept
                and self.results.is_current(checkpoint, shown.geometry)  # not a file replaced since
            ):
                continue
            geometry = self.results.geometry(checkpoint, pair)
            if geometry is not None:
                self._draw(slot, geometry)
                continue
            if (checkpoint, pair) in self.results.errors:
                self._blank(slot, Shown(checkpoint, pair))
                self._message(self.results.errors[(checkpoint, pair)], error=True)
                continue
            if shown.geometry is None:
                self._blank(slot, Shown(checkpoint, pair))
            else:  # the previous view stays (without its selection) until the new trace is drawn
                self.shown[slot] = Shown(checkpoint, pair, shown.geometry, kept=True)
            self.results.request_trace(checkpoint, pair)
        self.results.reprioritize()
        if any(shown.kept for shown in self.shown):
            self._redraw_stage()
        self._place_scenes()
        self._status_line()
        self.metrics_changed()

    def _blank(self, slot: int, shown: Shown) -> None:
        self.shown[slot] = shown
        self.scenes[slot].hide()
        self.panels.image.hide(slot)

    def _draw(self, slot: int, geometry: TraceGeometry) -> None:
        """Put ``geometry`` on ``slot``'s scene and panels at the current stage."""
        self.shown[slot] = Shown(self.state.slots[slot], self.state.pair, geometry)
        name = self._slot_name(slot)
        with self.host.atomic():
            self.scenes[slot].show(geometry)
            self.panels.image.show_variances(slot, geometry, name)
            if slot == 0:
                self.panels.scores.show(geometry)
            self._draw_stage(slot)
        self.first_drawn.set()
        self._frame()
        self._status_line()
        self._update_look_through()
        self.metrics_changed()

    def _redraw_stage(self) -> None:
        with self.host.atomic():
            for slot, shown in enumerate(self.shown):
                if shown.geometry is not None:
                    self._draw_stage(slot)

    def _draw_stage(self, slot: int) -> None:
        shown, state = self.shown[slot], self.state
        shown.matches = self.selection.matches(shown.geometry, state.scale)
        if slot == 0:
            state.selected_token = None if shown.matches is None else shown.matches.token
        scene = self.scenes[slot]
        scene.set_stage(state.stage, state.color_mode, state.scale, shown.matches)
        name = self._slot_name(slot, drawn=True)
        self.panels.image.show_texture(slot, scene.texture, f"{name}: {VIEW_STAGES[state.stage]}")
        if slot == 0:
            # Without ground truth the stage text and the legend say what the colours show instead.
            self.controls.stage_text.content = stage_markdown(state.stage, shown.geometry.trace)
            self.panels.image.show_legend(shown.geometry.trace, state.stage)
            self.panels.scores.select(shown.matches, name)

    def _frame(self) -> None:
        """Reset the view once per pair and per side-by-side layout, when all its scenes are drawn;
        otherwise leave the user's camera alone (toggling A / B keeps it identical)."""
        key = (self.state.pair, self.state.compare if self._side_by_side else None)
        ready = all(s.geometry is not None and not s.kept for s in self.shown[: len(self.state.slots)])
        if key != self._framed and ready:
            self._framed = key
            self._place_scenes()
            self.reset_view()

    def _place_scenes(self) -> None:
        geometries = [shown.geometry for shown in self.shown]
        for slot, scene in enumerate(self.scenes):
            if geometries[slot] is not None:
                scene.set_title(self._slot_name(slot, drawn=True) if self.state.compare is not None else "")
        layout.place_scenes(
            self.scenes, geometries, comparing=self.state.compare is not None,
            side_by_side=self._side_by_side, show_second=self.state.show_second,
        )  # fmt: skip

    # ================================================================================ helpers

    @property
    def _side_by_side(self) -> bool:
        return self.state.compare is not None and self.state.compare_layout == SIDE_BY_SIDE

    @property
    def _toggled_to_second(self) -> bool:
        """Comparing in the toggle layout with B on screen."""
        return self.state.compare is not None and not self._side_by_side and self.state.show_second

    def _status_line(self, status: WorkerStatus | None = None) -> None:
        """Every scene's registration, or what it is loading, A's first (B's alone would hide A's, and
        outlive B when the comparison ends)."""
        shown = [(self._slot_name(i), s) for i, s in enumerate(self.shown[: len(self.state.slots)])]
        text = status_text(shown, self.results, self.state.pair, status or self.worker.status)
        if text and text != self.controls.status.content:
            self._message(text)

    def _update_look_through(self) -> None:
        show_look_through(self.controls.look_through, self.shown[int(self._toggled_to_second)].geometry)

    def _message(self, text: str, error: bool = False) -> None:
        self.messages.append(text)
        self.controls.status.content = f"**Error:** {text}" if error else text

    def _slot_name(self, slot: int, drawn: bool = False) -> str:
        """ "A: trained": the slot's checkpoint; ``drawn``: the one on screen (the previous while loading)."""
        checkpoint = self.state.slots[slot] if slot < len(self.state.slots) else self.state.checkpoint
        prefix = "" if self.state.compare is None else f"{'AB'[slot]}: "
        shown = self.shown[slot]
        if drawn and shown.kept and shown.geometry is not None:
            return prefix + shown.geometry.trace.info.checkpoint
        return prefix + self.names[checkpoint]


__all__ = ["Session", "Shown"]
