"""The viser app: GUI controls, two checkpoint scenes, panels and a background worker, wired together.

:class:`App` creates every handle once. A control's callback changes :class:`viz.app.state.AppState`
and pushes the change to the scenes and panels; anything slow (a trace not yet in memory, the modality
gap, a recording) goes to the :class:`viz.app.worker.Worker`, whose result is drawn when it arrives if
it is still wanted. Setting a control's ``.value`` from Python runs the same callback as a browser
does, which is how the tests drive the app. All drawing happens under one lock: callbacks come from
viser's thread pool and the worker's thread.
"""

from __future__ import annotations

import contextlib
import io
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser

from viz.app.assets import Sources
from viz.app.cache import TraceCache, default_cache_dir
from viz.app.jobs import Jobs, PairEntry
from viz.app.panels import GapPanel, ImagePanel, MetricsPanel, ScorePanel, stage_markdown
from viz.app.scene import PLANE_FRACTION, SIDE_GAP, CheckpointScene, TraceGeometry
from viz.app.state import (
    COLOR_MODES,
    COMPARE_LAYOUTS,
    SIDE_BY_SIDE,
    STAGE_MARKS,
    STAGES,
    AppState,
    PatchMatches,
    patch_matches,
    token_at,
)
from viz.app.worker import BACKGROUND, INTERACTIVE, Worker, WorkerStatus

LOOPBACK = "127.0.0.1"
NO_COMPARISON = "none"
PREVIOUS, NEXT = "◀ previous", "next ▶"
GEOMETRIES_KEPT = 24  # traces kept drawn-ready in memory
INSPECTOR_WIDTH = 440  # px, the left window with the image, score maps, gap and metrics


@dataclass(frozen=True)
class AppOptions:
    host: str = LOOPBACK  # viser's own default is every interface
    port: int = 8080  # taken: viser tries the next ones
    cache: Path | None = None  # default: ~/.cache/b23d/app
    recordings: Path = Path("recordings")  # where "Write Rerun recording" puts .rrd files
    device: str = "auto"
    threads: int = 0  # torch threads in the worker, 0: torch's default
    background: bool = True  # fill in the demo-set metrics and the modality gap behind the current pair
    demo_pairs: int = 100  # the demo-set metrics run on at most this many pairs, spread over the split
    gap_pairs: int = 8  # pairs pooled for the modality gap
    gap_points: int = 1000  # features per modality in the t-SNE / MMD

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {self.port}")
        for name in ("threads", "demo_pairs"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if self.gap_pairs < 1 or self.gap_points < 2:
            raise ValueError(
                f"gap_pairs must be >= 1 and gap_points >= 2, got {self.gap_pairs}, {self.gap_points}"
            )


@dataclass
class Controls:
    """The GUI handles the user (or a test) drives."""

    status: Any
    progress: Any
    progress_text: Any
    pair: Any
    checkpoint: Any
    checkpoint_info: Any
    stage: Any
    stage_step: Any
    stage_text: Any
    color: Any
    scale: Any
    look_through: Any
    reset_view: Any
    clear_selection: Any
    compare: Any
    compare_layout: Any
    compare_show: Any
    record: Any
    record_text: Any


@dataclass
class _Shown:
    """What a checkpoint scene currently holds."""

    checkpoint: int | None = None
    pair: int | None = None
    geometry: TraceGeometry | None = None
    matches: PatchMatches | None = None


class App:
    """The browser app for ``sources``; serving as soon as it is constructed. Call :meth:`close` to stop."""

    def __init__(self, sources: Sources, options: AppOptions = AppOptions()) -> None:
        self.sources = sources
        self.options = options
        self.names = [c.name for c in sources.checkpoints]
        self.state = AppState()
        self.pairs: list[PairEntry] = []
        self.messages: list[str] = []  # every status message shown, newest last (for tests and logs)
        self.timings: dict[str, float] = {}  # seconds the latest stage change / patch click took
        self._lock = threading.RLock()
        self._geometries: OrderedDict[tuple[int, int], TraceGeometry] = OrderedDict()
        self._errors: dict[tuple[int, int], str] = {}
        self._demo: dict[int, dict[int, tuple[str, dict]]] = {}  # checkpoint -> pair -> (scene, metrics)
        self._demo_pairs: list[int] = []  # the pairs the demo-set metrics cover
        self._requests: dict[tuple, Any] = {}  # key -> future of the jobs waiting or running
        self._gap: dict[int, Any] = {}
        self._gap_errors: dict[int, str] = {}
        self._shown = [_Shown(), _Shown()]
        self._framed: tuple | None = None  # what the view was last framed for (see _frame)
        self.started = time.perf_counter()
        self.first_drawn = threading.Event()  # set once the first pair is on screen

        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: serve() prints the URL itself
            self.server = viser.ViserServer(host=options.host, port=options.port, verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        self.server.scene.set_up_direction("-y")  # the cloud frame is a camera frame: y points down
        self.scenes = [
            CheckpointScene(self.server.scene, root, self._on_scene_click) for root in ("/a", "/b")
        ]
        self.controls = self._build_gui()
        self.jobs = Jobs(
            sources,
            TraceCache(options.cache or default_cache_dir()),
            device=options.device,
            threads=options.threads,
            gap_pairs=options.gap_pairs,
            gap_points=options.gap_points,
        )
        self.worker = Worker(on_status=self._on_worker_status)
        self.worker.submit("reading the pair list", self.jobs.pairs, key=("pairs",)).add_done_callback(
            self._pairs_loaded
        )

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until the worker has nothing left to do (and its results are drawn)."""
        return self.worker.wait_idle(timeout)

    def close(self) -> None:
        self.worker.close(wait=True)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

    # ===================================================================================== GUI

    def _build_gui(self) -> Controls:
        gui = self.server.gui
        gui.add_markdown("**B2-3Dnet debugger**: one image / point-cloud pair, per checkpoint and stage.")
        status = gui.add_markdown("Starting...")
        progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        progress_text = gui.add_markdown("", visible=False)
        with gui.add_folder("Pair and checkpoint"):
            pair = gui.add_dropdown("Pair", ["(reading the pair list)"], disabled=True)
            checkpoint = gui.add_dropdown("Checkpoint", self.names)
            checkpoint_info = gui.add_markdown(self._checkpoint_markdown(0))
        with gui.add_folder("Stage"):
            stage = gui.add_slider("Stage", 0, len(STAGES) - 1, 1, 0, marks=tuple(enumerate(STAGE_MARKS)))
            stage_step = gui.add_button_group("Step", (PREVIOUS, NEXT))
            stage_text = gui.add_markdown(stage_markdown(0))
        with gui.add_folder("View"):
            color = gui.add_dropdown("Colour points by", COLOR_MODES)
            scale = gui.add_dropdown("Patch scale", ("0 (finest)", "1", "2 (coarsest)"))
            look_through = gui.add_button("Look through the ground-truth camera")
            reset_view = gui.add_button("Reset view")
            clear_selection = gui.add_button("Clear patch selection")
        with gui.add_folder("Compare checkpoints"):
            compare = gui.add_dropdown("Compare with", (NO_COMPARISON, *self.names))
            compare_layout = gui.add_dropdown("Layout", COMPARE_LAYOUTS)
            compare_show = gui.add_button_group("Show", ("A", "B"), visible=False)
        with gui.add_folder("Rerun"):
            record = gui.add_button("Write Rerun recording of this pair")
            record_text = gui.add_markdown("")
        # The views beside the 3D scene, in their own window docked on the left.
        self.inspector = gui.add_panel()
        with self.inspector.add_tab("Image"):
            self.image_panel = ImagePanel(gui)
        with self.inspector.add_tab("Scores"):
            self.score_panel = ScorePanel(gui)
        with self.inspector.add_tab("Gap"):
            self.gap_panel = GapPanel(gui)
        with self.inspector.add_tab("Metrics"):
            self.metrics_panel = MetricsPanel(gui)
        self.inspector.dock_left()
        self.inspector.set_width(INSPECTOR_WIDTH)
        gui.main_panel.dock_right()

        controls = Controls(
            status, progress, progress_text, pair, checkpoint, checkpoint_info, stage, stage_step,
            stage_text, color, scale, look_through, reset_view, clear_selection, compare, compare_layout,
            compare_show, record, record_text,
        )  # fmt: skip
        pair.on_update(lambda _: self._guarded(self._on_pair))
        checkpoint.on_update(lambda _: self._guarded(self._on_checkpoint))
        stage.on_update(lambda _: self._guarded(self._on_stage))
        stage_step.on_click(lambda event: self._guarded(self._on_step, event.target.value))
        color.on_update(lambda _: self._guarded(self._on_view))
        scale.on_update(lambda _: self._guarded(self._on_view))
        look_through.on_click(lambda event: self._guarded(self.look_through, event.client))
        reset_view.on_click(lambda event: self._guarded(self.reset_view, event.client))
        clear_selection.on_click(lambda _: self._guarded(self.select_pixel, None))
        compare.on_update(lambda _: self._guarded(self._on_compare))
        compare_layout.on_update(lambda _: self._guarded(self._on_compare))
        compare_show.on_click(lambda event: self._guarded(self._on_compare_show, event.target.value))
        record.on_click(lambda _: self._guarded(self.write_recording))
        return controls

    def _guarded(self, action: Callable, *args: Any) -> None:
        """Run a GUI action under the lock; an unexpected error becomes a message, not a dead app."""
        try:
            with self._lock:
                action(*args)
        except Exception as error:  # noqa: BLE001 - the app must keep running
            self._message(f"error: {_one_line(error)}", error=True)

    # ================================================================================ callbacks

    def _on_pair(self) -> None:
        index = self._pair_index(self.controls.pair.value)
        if index is None or index == self.state.pair:
            return
        self.state.pair = index
        self.state.selected_token = None
        self._selected_uv = None
        self._refresh()

    def _on_checkpoint(self) -> None:
        index = self.names.index(self.controls.checkpoint.value)
        self.controls.checkpoint_info.content = self._checkpoint_markdown(index)
        if index == self.state.checkpoint:
            return
        self.state.checkpoint = index
        self._refresh()
        self._queue_background(index)
        self._show_gap()

    def _on_stage(self) -> None:
        start = time.perf_counter()
        stage = int(np.clip(int(self.controls.stage.value), 0, len(STAGES) - 1))
        if stage != self.controls.stage.value:
            self.controls.stage.value = stage  # runs this again with the clamped value
            return
        self.state.stage = stage
        self.controls.stage_text.content = stage_markdown(self.state.stage)
        self._redraw_stage()
        self.timings["stage"] = time.perf_counter() - start

    def _on_step(self, which: str) -> None:
        self.set_stage(self.state.stage + (1 if which == NEXT else -1 if which == PREVIOUS else 0))

    def _on_view(self) -> None:
        self.state.color_mode = self.controls.color.value
        self.state.scale = int(self.controls.scale.value[0])
        self._redraw_stage()

    def _on_compare(self) -> None:
        value = self.controls.compare.value
        self.state.compare = None if value == NO_COMPARISON else self.names.index(value)
        self.state.compare_layout = self.controls.compare_layout.value
        self.controls.compare_show.visible = (
            self.state.compare is not None and self.state.compare_layout != SIDE_BY_SIDE
        )
        self._refresh()
        self._frame()

    def _frame(self) -> None:
        """Reset the view once per pair and per side-by-side layout, when all its scenes are drawn;
        otherwise leave the user's camera alone (toggling A / B keeps it identical)."""
        side_by_side = self.state.compare is not None and self.state.compare_layout == SIDE_BY_SIDE
        key = (self.state.pair, self.state.compare if side_by_side else None)
        ready = all(shown.geometry is not None for shown in self._shown[: len(self.state.slots)])
        if key != self._framed and ready:
            self._framed = key
            self._place_scenes()
            self.reset_view()

    def _on_compare_show(self, which: str) -> None:
        self.state.show_second = which == "B"
        self._place_scenes()

    # ================================================================================== actions
    # Public so that tests and benchmarks drive exactly what the callbacks do.

    def set_stage(self, stage: int) -> None:
        """Show ``stage`` (0-7, clamped) in every scene on screen, as the stage slider does."""
        with self._lock:
            stage = int(np.clip(stage, 0, len(STAGES) - 1))
            if self.controls.stage.value != stage:
                self.controls.stage.value = stage  # runs _on_stage
            else:
                self._on_stage()

    def select_pixel(self, uv: np.ndarray | None, slot: int = 0) -> None:
        """Select the image patch under pixel ``uv`` of ``slot``'s image (None clears the selection)."""
        start = time.perf_counter()
        if uv is None:
            self._selected_uv = None
        else:
            geometry = self._shown[slot].geometry
            if geometry is None:
                return
            layout = geometry.trace.layout
            # Kept as a fraction of the image, so a compared checkpoint with another size picks the same spot.
            self._selected_uv = (np.asarray(uv, dtype=np.float64) + 0.5) / (layout.width, layout.height)
        self._redraw_stage()
        self.timings["click"] = time.perf_counter() - start

    def click_ray(self, slot: int, camera: str, origin, direction) -> None:
        """A click on ``slot``'s image plane or frustum (``camera`` "gt" / "est") as a world-space ray."""
        uv = self.scenes[slot].pixel_from_ray(camera, origin, direction)
        if uv is None:
            return
        self.select_pixel(uv, slot)

    def look_through(self, client: viser.ClientHandle | None = None) -> None:
        """Put the viewer's camera at the ground-truth camera: the image plane fills the view."""
        slot = 1 if self._toggled_to_second() else 0
        geometry = self._shown[slot].geometry
        if geometry is None:
            return
        pose = geometry.gt_camera
        rotation = _rotation(pose.wxyz)
        position = pose.position + self.scenes[slot].offset
        k, layout = geometry.trace.inputs.intrinsics, geometry.trace.layout
        half_height = layout.height / (2.0 * k[1, 1])  # tan of the half field of view
        half_width = layout.width / (2.0 * k[0, 0])
        for target in self._clients(client):
            # The whole picture in view, whatever the canvas's shape (a little margin around it).
            fit = max(half_height, half_width / max(target.camera.aspect, 1e-3)) * 1.08
            with target.atomic():
                target.camera.position = position
                target.camera.look_at = position + rotation[:, 2] * geometry.plane_distance * 2.0
                target.camera.up_direction = -rotation[:, 1]
                target.camera.fov = 2.0 * math.atan(fit)

    def reset_view(self, client: viser.ClientHandle | None = None) -> None:
        """A view from behind and above the ground-truth camera, on everything on screen."""
        view = self._overview()
        if view is None:
            return
        position, look_at, up = view
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at
        self.server.initial_camera.up = up
        for target in self._clients(client):
            with target.atomic():
                target.camera.position = position
                target.camera.look_at = look_at
                target.camera.up_direction = up

    def write_recording(self) -> None:
        """Write the current pair's Rerun recording (checkpoint A) in the background; say how to open it."""
        geometry = self._shown[0].geometry
        if geometry is None:
            self.controls.record_text.content = "Nothing to record yet."
            return
        trace = geometry.trace
        folder = self.options.recordings
        self.controls.record_text.content = "Writing the recording..."
        future = self.worker.submit(
            "Rerun recording", lambda progress: self.jobs.record(trace, folder, progress), key=None
        )
        future.add_done_callback(self._recording_written)

    # ================================================================================== loading

    def _pairs_loaded(self, future) -> None:
        with self._lock:
            try:
                self.pairs = future.result()
            except Exception as error:  # noqa: BLE001
                where = f"{self.sources.data} ({self.sources.split})"
                self._message(f"cannot read the pairs of {where}: {_one_line(error)}", error=True)
                self.controls.pair.options = ["(no pairs)"]
                return
            from viz.gap import pair_indices

            self._demo_pairs = pair_indices(len(self.pairs), self.options.demo_pairs)
            labels = [p.label for p in self.pairs]
            self.controls.pair.options = labels
            self.controls.pair.value = labels[0]
            self.controls.pair.disabled = False
            self._message(f"{len(self.pairs)} pairs in {self.sources.data} ({self.sources.split}).")
            self._refresh()
            self._queue_background(self.state.checkpoint, gap_all=True)

    def _refresh(self) -> None:
        """Bring each scene to (its checkpoint, the pair); request the traces that are not in memory."""
        if not self.pairs:
            return
        slots = self.state.slots
        for slot in range(2):
            if slot >= len(slots):
                self._shown[slot] = _Shown()
                self.scenes[slot].hide()
                self.image_panel.hide(slot)
                continue
            checkpoint, pair = slots[slot], self.state.pair
            shown = self._shown[slot]
            if shown.checkpoint == checkpoint and shown.pair == pair and shown.geometry is not None:
                continue
            key = (checkpoint, pair)
            if key in self._geometries:
                self._geometries.move_to_end(key)
                self._draw(slot, self._geometries[key])
                continue
            self._shown[slot] = _Shown(checkpoint, pair)
            self.scenes[slot].hide()
            self.image_panel.hide(slot)
            if key in self._errors:
                self._message(self._errors[key], error=True)
                continue
            self._request_trace(checkpoint, pair, INTERACTIVE)
        # Waiting interactive requests for what is no longer on screen fall behind the current ones.
        wanted = {("trace", c, self.state.pair) for c in slots}
        self.worker.reprioritize(lambda k: k is not None and k[0] == "trace" and k not in wanted, BACKGROUND)
        self._place_scenes()
        self._update_metrics()

    def _request_trace(self, checkpoint: int, pair: int, priority: int) -> None:
        self._submit_once(
            ("trace", checkpoint, pair),
            f"{self.names[checkpoint]}, pair {pair}",
            lambda progress: self.jobs.trace(checkpoint, pair, progress),
            priority,
            lambda future: self._trace_done(checkpoint, pair, future),
        )

    def _submit_once(self, key, label: str, fn, priority: int, on_done) -> None:
        """Submit a keyed job with one done callback, however often it is requested while it waits."""
        future = self.worker.submit(label, fn, priority=priority, key=key)
        if self._requests.get(key) is not future:
            self._requests[key] = future
            future.add_done_callback(on_done)

    def _trace_done(self, checkpoint: int, pair: int, future) -> None:
        if future.cancelled():
            return
        trace = geometry = error = None
        try:
            trace = future.result()
            # Drawing-ready geometry is built before taking the lock: the GUI stays responsive meanwhile.
            geometry = TraceGeometry.from_trace(trace) if self._wanted(checkpoint, pair) else None
        except Exception as caught:  # noqa: BLE001 - shown in the GUI
            error = caught
        with self._lock:
            self._requests.pop(("trace", checkpoint, pair), None)
            if error is not None:
                message = f"{self.names[checkpoint]}, pair {pair}: {_one_line(error)}"
                self._errors[(checkpoint, pair)] = message
                if self._wanted(checkpoint, pair):
                    self._message(message, error=True)
            else:
                self._demo.setdefault(checkpoint, {})[pair] = (trace.info.scene_name, dict(trace.metrics))
                if geometry is None and self._wanted(checkpoint, pair):  # wanted again meanwhile
                    geometry = TraceGeometry.from_trace(trace)
                if geometry is not None:
                    self._remember(checkpoint, pair, geometry)
                    for slot, shown in enumerate(self._shown):
                        if shown.checkpoint == checkpoint and shown.pair == pair and shown.geometry is None:
                            self._draw(slot, geometry)
                    self._place_scenes()
            self._update_metrics()

    def _draw(self, slot: int, geometry: TraceGeometry) -> None:
        """Put ``geometry`` on ``slot``'s scene and panels at the current stage."""
        trace = geometry.trace
        checkpoint = self.state.slots[slot]
        self._shown[slot] = _Shown(checkpoint, self.state.pair, geometry)
        name = self._slot_name(slot)
        with self.server.atomic():
            self.scenes[slot].show(geometry)
            self.image_panel.show_variances(slot, geometry, name)
            if slot == 0:
                self.score_panel.show(geometry)
            self._draw_stage(slot)
        self.first_drawn.set()
        self._frame()
        metrics = trace.metrics
        if not metrics.get("pose_success"):
            self._message(
                f"{name}: registration failed on pair {self.state.pair} "
                f"({metrics.get('num_correspondences', 0)} fine matches, no pose).",
                error=True,
            )
        elif not metrics.get("registered"):
            self._message(f"{name}: pose estimated but not registered (RMSE {metrics.get('rmse', 0):.3f} m).")
        else:
            self._message(f"{name}: registered (RMSE {metrics.get('rmse', 0):.3f} m).")

    def _redraw_stage(self) -> None:
        with self.server.atomic():
            for slot, shown in enumerate(self._shown):
                if shown.geometry is not None:
                    self._draw_stage(slot)

    def _draw_stage(self, slot: int) -> None:
        shown = self._shown[slot]
        geometry = shown.geometry
        state = self.state
        shown.matches = None
        if self._selected_uv is not None:
            layout = geometry.trace.layout
            uv = self._selected_uv * (layout.width, layout.height) - 0.5
            scale = min(state.scale, layout.num_scales - 1)
            token = token_at(geometry.trace, uv, scale)
            shown.matches = None if token is None else patch_matches(geometry.trace, token)
        if slot == 0:
            state.selected_token = None if shown.matches is None else shown.matches.token
        self.scenes[slot].set_stage(state.stage, state.color_mode, state.scale, shown.matches)
        name = self._slot_name(slot)
        self.image_panel.show_texture(slot, self.scenes[slot].texture, f"{name}: {STAGES[state.stage]}")
        if slot == 0:
            self.score_panel.select(shown.matches, name)

    # ============================================================================== background

    def _queue_background(self, checkpoint: int, gap_all: bool = False) -> None:
        """Fill in behind the current pair: this checkpoint's gap, its demo-set traces, the others' gaps."""
        if not self.options.background or not self.pairs:
            return
        others = [i for i in range(len(self.names)) if i != checkpoint] if gap_all else []
        self._request_gap(checkpoint)
        self._request_demo(checkpoint)
        for other in others:
            self._request_gap(other)

    def request_demo_metrics(self, checkpoint: int) -> None:
        """Run ``checkpoint`` on every pair of the split in the background, for the demo-set metrics."""
        with self._lock:
            self._request_demo(checkpoint)

    def _request_demo(self, checkpoint: int) -> None:
        for pair in self._demo_pairs:
            if pair not in self._demo.get(checkpoint, {}) and (checkpoint, pair) not in self._errors:
                self._request_trace(checkpoint, pair, BACKGROUND)

    def request_gap(self, checkpoint: int) -> None:
        """Compute (or read from the cache) the modality gap of ``checkpoint`` in the background."""
        with self._lock:
            self._request_gap(checkpoint)

    def _request_gap(self, checkpoint: int) -> None:
        if checkpoint in self._gap or checkpoint in self._gap_errors:
            return
        self._submit_once(
            ("gap", checkpoint),
            f"modality gap of {self.names[checkpoint]}",
            lambda progress: self.jobs.gap(checkpoint, progress),
            BACKGROUND,
            lambda future: self._gap_done(checkpoint, future),
        )

    def _gap_done(self, checkpoint: int, future) -> None:
        if future.cancelled():
            return
        with self._lock:
            self._requests.pop(("gap", checkpoint), None)
            error = future.exception()
            if error is not None:
                self._gap_errors[checkpoint] = _one_line(error)
            else:
                self._gap[checkpoint] = future.result()
            self._show_gap()

    def _show_gap(self) -> None:
        self.gap_panel.show(self._gap, self.names, self.state.checkpoint, self._gap_errors)

    def _recording_written(self, future) -> None:
        with self._lock:
            try:
                path = future.result()
            except Exception as error:  # noqa: BLE001
                self.controls.record_text.content = f"Could not write the recording: {_one_line(error)}"
                return
            self.recording = path
            self.controls.record_text.content = (
                f"Wrote `{path}`. Open it with `rerun {path}` (native viewer) or "
                f"`python -m viz serve {path}` (browser viewer on 127.0.0.1); scrub the `stage` timeline."
            )

    # ================================================================================= helpers

    def _update_metrics(self) -> None:
        rows = []
        for slot, shown in enumerate(self._shown):
            if shown.geometry is not None:
                trace = shown.geometry.trace
                rows.append((self._slot_name(slot), trace.metrics, int(trace.pose.inliers.sum())))
        self.metrics_panel.show_pair(rows)
        from viz.app.state import demo_summary

        summaries = []
        demo = set(self._demo_pairs)
        for checkpoint, name in enumerate(self.names):
            done = {p: m for p, m in self._demo.get(checkpoint, {}).items() if p in demo}
            failed = sum(1 for c, p in self._errors if c == checkpoint and p in demo)
            summary = demo_summary(done.values()) if done else None
            summaries.append((name, summary, len(done), failed, len(demo)))
        self.metrics_panel.show_demo(summaries)

    def _place_scenes(self) -> None:
        ready = [shown.geometry is not None for shown in self._shown]
        for slot, scene in enumerate(self.scenes):
            if ready[slot]:
                scene.set_title(self._slot_name(slot) if self.state.compare is not None else "")
        first = self._shown[0].geometry
        if self.state.compare is None or first is None:
            self.scenes[0].place(np.zeros(3), ready[0])
            self.scenes[1].hide()
            return
        if self.state.compare_layout == SIDE_BY_SIDE:
            # B to the right of A as the ground-truth camera sees them, one scene width apart.
            second = self._shown[1].geometry or first
            right = _rotation(first.gt_camera.wxyz)[:, 0]
            width = float(max(first.extent.max(), second.extent.max()))
            self.scenes[0].place(np.zeros(3), ready[0])
            self.scenes[1].place(first.centre - second.centre + right * width * (1.0 + SIDE_GAP), ready[1])
        else:
            self.scenes[0].place(np.zeros(3), ready[0] and not self.state.show_second)
            self.scenes[1].place(np.zeros(3), ready[1] and self.state.show_second)

    def _overview(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(position, look_at, up): over the ground-truth camera's shoulder, at the fragment's depth."""
        first = self._shown[0].geometry
        if first is None:
            return None
        rotation = _rotation(first.gt_camera.wxyz)
        forward, up = rotation[:, 2], -rotation[:, 1]
        depth = first.plane_distance / PLANE_FRACTION  # the fragment's median depth
        look_at = first.gt_camera.position + forward * depth
        back = 1.8 * depth  # from the look-at point: 0.8 depth behind the camera
        if self.state.compare is not None and self.state.compare_layout == SIDE_BY_SIDE:
            if self._shown[1].geometry is not None:
                offset = self.scenes[1].offset
                look_at = look_at + offset / 2.0
                span = float(np.linalg.norm(offset) + first.extent.max())  # both scenes, side to side
                back = max(back, 1.1 * span)
        position = look_at - forward * back + up * 0.3 * depth
        return position, look_at, up

    def _clients(self, client: viser.ClientHandle | None) -> list[viser.ClientHandle]:
        return [client] if client is not None else list(self.server.get_clients().values())

    def _on_scene_click(self, scene: CheckpointScene, camera: str, origin, direction) -> None:
        self._guarded(self.click_ray, self.scenes.index(scene), camera, origin, direction)

    def _on_worker_status(self, status: WorkerStatus) -> None:
        bar, text = self.controls.progress, self.controls.progress_text
        bar.visible = text.visible = status.busy
        if status.busy:
            bar.value = round(100.0 * status.fraction, 1)
            queued = f" ({status.queued} more queued)" if status.queued else ""
            text.content = f"{status.label}: {status.message}{queued}"

    def _message(self, text: str, error: bool = False) -> None:
        self.messages.append(text)
        self.controls.status.content = f"**Error:** {text}" if error else text

    def _remember(self, checkpoint: int, pair: int, geometry: TraceGeometry) -> None:
        self._geometries[(checkpoint, pair)] = geometry
        while len(self._geometries) > GEOMETRIES_KEPT:
            self._geometries.popitem(last=False)

    def _wanted(self, checkpoint: int, pair: int) -> bool:
        return pair == self.state.pair and checkpoint in self.state.slots

    def _toggled_to_second(self) -> bool:
        return (
            self.state.compare is not None
            and self.state.compare_layout != SIDE_BY_SIDE
            and (self.state.show_second)
        )

    def _slot_name(self, slot: int) -> str:
        checkpoint = self.state.slots[slot] if slot < len(self.state.slots) else self.state.checkpoint
        prefix = "" if self.state.compare is None else f"{'AB'[slot]}: "
        return prefix + self.names[checkpoint]

    def _pair_index(self, label: str) -> int | None:
        for entry in self.pairs:
            if entry.label == label:
                return entry.index
        return None

    def _checkpoint_markdown(self, index: int) -> str:
        source = self.sources.checkpoints[index]
        parts = [f"`{source.path}`"]
        if source.ablation:
            parts.append(f"ablation {source.ablation}")
        if source.step is not None:
            parts.append(f"step {source.step}")
        text = ", ".join(parts)
        return text + (f"  \nmade by `{source.command}`" if source.command else "")

    _selected_uv: np.ndarray | None = None


def _rotation(wxyz: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def serve(sources: Sources, options: AppOptions = AppOptions()) -> int:
    """Run the app until Ctrl-C; prints the URL. Returns the exit code."""
    app = App(sources, options)
    print(f"b23d app: {app.url}  (Ctrl-C to stop)", flush=True)
    try:
        if app.first_drawn.wait(timeout=600):
            print(
                f"b23d app: first pair drawn {time.perf_counter() - app.started:.1f} s after start",
                flush=True,
            )
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
    return 0


__all__ = ["LOOPBACK", "App", "AppOptions", "Controls", "serve"]
