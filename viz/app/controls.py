"""The GUI of one view: the control folders on the right and the inspector window on the left.

:func:`build_gui` creates every handle once, in the GUI API it is given (one browser tab's own, or the
server's); the session then wires the callbacks and only assigns properties afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from viz.app import panels
from viz.app.atlas_tab import AtlasPanel
from viz.app.panels import GapPanel, ImagePanel, MetricsPanel, stage_markdown
from viz.app.run_tab import RunPanel
from viz.app.scores import ScorePanel
from viz.app.state import COLOR_MODES, COMPARE_LAYOUTS
from viz.trace.stages import VIEW_MARKS, VIEW_STAGES

if TYPE_CHECKING:
    import viser

    from viz.app.assets import CheckpointSource

NO_COMPARISON = "none"
PREVIOUS, NEXT = "◀ previous", "next ▶"
INSPECTOR_WIDTH = 440  # px, the left window with the image, score maps, gap and metrics
# Every other stage is named under the slider: eight names crowded it ("score" touched "coarse"), and
# the stage text under it names the one chosen.
STAGE_MARKS = tuple((i, VIEW_MARKS[i]) for i in range(0, len(VIEW_MARKS), 2))
IDLE = "Nothing running in the background."  # the progress line when idle: it keeps its place


@dataclass
class Controls:
    """The GUI handles the user (or a test) drives."""

    status: Any
    progress: Any
    progress_text: Any
    pair: Any
    checkpoint: Any
    checkpoint_info: Any
    checkpoint_command: Any  # the whole "made by" command, in a collapsed folder
    command_folder: Any
    stage: Any
    stage_step: Any
    stage_text: Any
    color: Any
    color_legend: Any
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
class Panels:
    """The inspector's tabs."""

    image: ImagePanel
    scores: ScorePanel
    gap: GapPanel
    metrics: MetricsPanel
    atlas: AtlasPanel
    run: RunPanel | None = None  # only with followed runs (app.py --run)


def build_gui(
    gui: viser.GuiApi, names: list[str], source: CheckpointSource, first: int = 0, runs: bool = False
) -> tuple[Controls, Panels]:
    """Controls for checkpoints ``names``, opened on ``names[first]`` (``source``), and the panels;
    ``runs``: the app follows run folders (a Run tab)."""
    gui.configure_theme(control_width="large", show_share_button=False)
    gui.add_markdown("**B2-3Dnet debugger**: one image / point-cloud pair, per checkpoint and stage.")
    status = gui.add_markdown("Starting...")
    # Always shown (empty when idle): appearing and going, they moved every control below by 17 px.
    progress = gui.add_progress_bar(0.0, animated=True)
    progress_text = gui.add_markdown(IDLE)
    with gui.add_folder("Pair and checkpoint"):
        pair = gui.add_dropdown("Pair", ["(reading the pair list)"], disabled=True)
        checkpoint = gui.add_dropdown("Checkpoint", names, initial_value=names[first])
        checkpoint_info = gui.add_markdown("")
        with gui.add_folder("Full command", expand_by_default=False, visible=False) as command_folder:
            checkpoint_command = gui.add_markdown("")
    with gui.add_folder("Stage"):
        stage = gui.add_slider("Stage", 0, len(VIEW_STAGES) - 1, 1, 0, marks=STAGE_MARKS)
        stage_step = gui.add_button_group("Step", (PREVIOUS, NEXT))
        stage_text = gui.add_markdown(stage_markdown(0))
    with gui.add_folder("View"):
        color = gui.add_dropdown("Colour points by", COLOR_MODES)
        color_legend = gui.add_markdown(panels.color_legend(COLOR_MODES[0]))
        scale = gui.add_dropdown("Patch scale", ("0 (finest)", "1", "2 (coarsest)"))
        look_through = gui.add_button("Look through the ground-truth camera")
        reset_view = gui.add_button("Reset view")
        clear_selection = gui.add_button("Clear patch selection")
    with gui.add_folder("Compare checkpoints"):
        compare = gui.add_dropdown("Compare with", (NO_COMPARISON, *names))
        compare_layout = gui.add_dropdown("Layout", COMPARE_LAYOUTS)
        compare_show = gui.add_button_group("Show", ("A", "B"), visible=False)
    with gui.add_folder("Rerun"):
        record = gui.add_button("Write Rerun recording of this pair")
        record_text = gui.add_markdown("")
    # The views beside the 3D scene, in their own window docked on the left.
    inspector = gui.add_panel()
    with inspector.add_tab("Image"):
        image = ImagePanel(gui)
    with inspector.add_tab("Scores"):
        scores = ScorePanel(gui)
    with inspector.add_tab("Gap"):
        gap = GapPanel(gui)
    with inspector.add_tab("Metrics"):
        metrics = MetricsPanel(gui)
    with inspector.add_tab("Atlas"):
        atlas = AtlasPanel(gui)
    run = None
    if runs:
        with inspector.add_tab("Run"):
            run = RunPanel(gui)
    inspector.dock_left()
    inspector.set_width(INSPECTOR_WIDTH)
    gui.main_panel.dock_right()
    controls = Controls(
        status, progress, progress_text, pair, checkpoint, checkpoint_info, checkpoint_command,
        command_folder, stage, stage_step, stage_text, color, color_legend, scale, look_through,
        reset_view, clear_selection, compare, compare_layout, compare_show, record, record_text,
    )  # fmt: skip
    show_checkpoint(controls, source)
    return controls, Panels(image, scores, gap, metrics, atlas, run)


def show_checkpoint(controls: Controls, source: CheckpointSource) -> None:
    """What the controls say of the chosen checkpoint: one line, and its whole command on demand."""
    controls.checkpoint_info.content = source.markdown
    controls.checkpoint_command.content = source.command_markdown
    controls.command_folder.visible = bool(source.command)


__all__ = [
    "IDLE",
    "STAGE_MARKS",
    "show_checkpoint",
    "INSPECTOR_WIDTH",
    "NEXT",
    "NO_COMPARISON",
    "PREVIOUS",
    "Controls",
    "Panels",
    "build_gui",
]
