"""The inspector's Run tab (``app.py --run``): the followed runs' timeline rows as curves over steps.

One line per run (dash style) and figure (colour): registration (RR, IR, PIR), the fine in-patch recall
against chance, the collapse meter of the fine features and of the coarse tokens, the modality gap (MMD)
and the variance AUROC, the failure classes as a stacked area (one run at a time), and the training
losses. The checkpoint the tab shows is a vertical line in each. "Open checkpoint" opens a step in this
tab: viser 1.1's Plotly element reports no clicks, so a choice stands in for clicking a point. The rows
come from :class:`viz.app.timeline_results.SharedTimeline` as a :class:`~viz.app.timeline_results.RunView`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from viz.analysis.atlas import STAGES
from viz.app.panels import PLOT_CONFIG

if TYPE_CHECKING:
    import viser

    from viz.app.timeline_results import RunCurves, RunView

CHOOSE = "(choose a checkpoint to open it)"
DASHES = ("solid", "dash", "dot", "dashdot")  # run 1, 2, ...
STAGE_COLORS = {
    "no_overlap": "rgb(150,150,150)",
    "coarse": "rgb(214,39,40)",
    "fine": "rgb(255,127,14)",
    "pose": "rgb(148,103,189)",
    "registered": "rgb(44,160,44)",
}
# (figure title, [(label, colour, value of a row)])
FIGURES: tuple[tuple[str, list[tuple[str, str, Callable[[Any], float | None]]]], ...] = (
    ("Registration", [
        ("RR", "rgb(44,160,44)", lambda r: r.rr), ("IR", "rgb(31,119,180)", lambda r: r.ir),
        ("PIR", "rgb(214,39,40)", lambda r: r.pir), ("FMR", "rgb(148,103,189)", lambda r: r.fmr),
    ]),
    ("Fine matching in the patch", [
        ("recall", "rgb(31,119,180)", lambda r: r.patch_recall),
        ("chance", "rgb(150,150,150)", lambda r: r.patch_chance),
    ]),
    ("Collapse meter, fine features (mean cosine)", [
        ("pixel-pixel", "rgb(255,127,14)", lambda r: r.fine["pixel_pixel"]),
        ("point-point", "rgb(31,119,180)", lambda r: r.fine["point_point"]),
        ("pixel-point", "rgb(150,150,150)", lambda r: r.fine["pixel_point"]),
        ("pixel-point GT", "rgb(44,160,44)", lambda r: r.fine["pixel_point_gt"]),
    ]),
    ("Collapse meter, coarse tokens (mean cosine)", [
        ("image-image", "rgb(255,127,14)", lambda r: r.coarse["pixel_pixel"]),
        ("node-node", "rgb(31,119,180)", lambda r: r.coarse["point_point"]),
        ("image-node", "rgb(150,150,150)", lambda r: r.coarse["pixel_point"]),
        ("image-node GT", "rgb(44,160,44)", lambda r: r.coarse["pixel_point_gt"]),
    ]),
    ("Modality gap (MMD) and variance AUROC", [
        ("MMD", "rgb(255,127,14)", lambda r: r.mmd), ("AUROC", "rgb(31,119,180)", lambda r: r.auroc),
    ]),
    ("Training losses (mean of the 50 steps up to the checkpoint)", [
        ("loss", "rgb(0,0,0)", lambda r: r.losses.get("loss")),
        ("coarse", "rgb(214,39,40)", lambda r: r.losses.get("coarse")),
        ("fine", "rgb(31,119,180)", lambda r: r.losses.get("fine")),
    ]),
)  # fmt: skip


def _figure(title: str, traces: list, selected_step: int | None):
    import plotly.graph_objects as go

    figure = go.Figure(traces)
    figure.update_layout(
        title=title, margin=dict(l=10, r=10, t=40, b=10), legend=dict(orientation="h"),
        xaxis=dict(title="step"), hovermode="x unified",
    )  # fmt: skip
    if selected_step is not None:
        figure.add_vline(x=selected_step, line=dict(color="rgb(255,150,30)", width=2))
    return figure


def curve_traces(runs: list[RunCurves], lines: list[tuple[str, str, Callable]]) -> list:
    """One Plotly line per (run, quantity): colour by quantity, dash by run; missing values skipped."""
    import plotly.graph_objects as go

    traces = []
    for r, run in enumerate(runs):
        rows = [p for p in run.points if p.row is not None]
        for label, colour, value in lines:
            points = [(p.step, value(p.row), p.name) for p in rows if value(p.row) is not None]
            if not points:
                continue
            x, y, names = zip(*points, strict=True)
            traces.append(
                go.Scatter(
                    x=x, y=y, mode="lines+markers", name=f"{label} ({run.name})" if len(runs) > 1 else label,
                    line=dict(color=colour, dash=DASHES[r % len(DASHES)]), customdata=names,
                    hovertemplate="%{customdata}: %{y:.3f}",
                )
            )  # fmt: skip
    return traces


def atlas_traces(run: RunCurves) -> list:
    """The run's failure classes over steps as a stacked area (pairs per class)."""
    import plotly.graph_objects as go

    rows = [p for p in run.points if p.row is not None]
    return [
        go.Scatter(
            x=[p.step for p in rows], y=[p.row.atlas.get(str(stage), 0) for p in rows], name=str(stage),
            mode="lines", stackgroup="classes", line=dict(color=STAGE_COLORS.get(str(stage))),
        )
        for stage in STAGES
    ]  # fmt: skip


class RunPanel:
    """The Run tab's handles; :meth:`show` renders a :class:`RunView`."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.info = gui.add_markdown("**Training runs**: reading the run folders...")
        self.open = gui.add_dropdown("Open checkpoint", (CHOOSE,))
        self.classes_of = gui.add_dropdown("Failure classes of", ("(no run yet)",))
        self.figures = [
            gui.add_plotly(_figure(title, [], None), config=PLOT_CONFIG, aspect=1.6, visible=False)
            for title, _ in FIGURES
        ]
        self.atlas = gui.add_plotly(
            _figure("Failure classes", [], None), config=PLOT_CONFIG, aspect=1.6, visible=False
        )
        self._view: RunView | None = None
        self._selected: int | None = None
        self._choices: dict[str, int] = {}

    def wire(self, guarded: Callable, open_checkpoint: Callable[[int], None]) -> None:
        def opened(_: Any) -> None:
            index = self._choices.get(self.open.value)
            if index is not None:
                open_checkpoint(index)

        self.open.on_update(lambda event: guarded(opened, event))
        self.classes_of.on_update(lambda _: guarded(self._draw_atlas))

    def show(self, view: RunView, selected: int | None) -> None:
        """Draw ``view``; ``selected``: the checkpoint the tab shows (marked in every figure)."""
        self._view, self._selected = view, selected
        step = self._selected_step()
        lines = [
            f"**Training runs**, measured {view.measured} / {view.total} checkpoints on "
            f"{view.settings.pairs} {view.settings.split} pairs each (`python -m viz timeline`)."
        ]
        for run in view.runs:
            done = sum(p.row is not None for p in run.points)
            lines.append(f"- `{run.folder}`: {len(run.points)} checkpoints, {done} measured")
            lines += [f"  - {p.name}: not measured: {p.error}" for p in run.points if p.error][:3]
        if view.measured < view.total:
            left = view.total - view.measured
            lines.append(f"\nMeasuring the other {left} in the background, newest first.")
        self.info.content = "\n".join(lines)
        any_rows = any(p.row is not None for run in view.runs for p in run.points)
        for handle, (title, quantities) in zip(self.figures, FIGURES, strict=True):
            handle.visible = any_rows
            if any_rows:
                handle.figure = _figure(title, curve_traces(view.runs, quantities), step)
        choices = {p.name: p.checkpoint for run in view.runs for p in run.points}
        if list(choices) != list(self._choices):
            self._choices = choices
            self.open.options = (CHOOSE, *choices)
            self.open.value = CHOOSE
        names = tuple(run.name for run in view.runs) or ("(no run yet)",)
        if tuple(self.classes_of.options) != names:
            self.classes_of.options = names
        self._draw_atlas()

    def _selected_step(self) -> int | None:
        if self._view is None:
            return None
        for run in self._view.runs:
            for point in run.points:
                if point.checkpoint == self._selected:
                    return point.step
        return None

    def _draw_atlas(self) -> None:
        view = self._view
        run = next((r for r in (view.runs if view else []) if r.name == self.classes_of.value), None)
        rows = run is not None and any(p.row is not None for p in run.points)
        self.atlas.visible = rows
        if rows:
            title = f"Failure classes of {run.name} (pairs per class)"
            self.atlas.figure = _figure(title, atlas_traces(run), self._selected_step())


__all__ = ["CHOOSE", "FIGURES", "RunPanel", "atlas_traces", "curve_traces"]
