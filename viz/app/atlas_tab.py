"""The inspector's Atlas tab: the failure atlas (:mod:`viz.analysis.atlas`) of the checkpoints on screen.

Per checkpoint the pairs per class (the first stage that failed) as a bar chart; when comparing, the
class-to-class transition matrix A -> B; and the per-pair table, sorted and filtered by dropdowns.
Choosing a row in "Open pair" opens that pair in this tab with the stage stepper at the stage where it
failed (:data:`viz.analysis.atlas.STEPPER_STAGE`). The content comes from :class:`viz.app.atlas_results.
SharedAtlas` as an :class:`viz.app.atlas_results.AtlasView`; the tab only renders it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from viz.analysis.atlas import STAGES, STEPPER_STAGE, AtlasRow, Stage
from viz.app.panels import PLOT_CONFIG

if TYPE_CHECKING:
    import viser

    from viz.app.atlas_results import AtlasProgress, AtlasView

TABLE_ROWS = 12  # rows of the markdown table; "Open pair" lists every row
CHOOSE = "(choose a pair to open it)"
ALL = "all pairs"
CHANGED, FIXED, BROKEN, REGRESSED = (
    "changed A -> B",
    "fixed (B registers, A did not)",
    "broken (A registers, B does not)",
    "regressed (B fails at an earlier stage)",
)
CLASSES = tuple(stage.value for stage in STAGES)  # plain strings, in pipeline order
SLOT_COLORS = ("rgb(255,150,30)", "rgb(70,130,200)")  # A, B


def _low_first(value: float | None) -> float:
    return math.inf if value is None else value


# Sort-by label -> key of an AtlasRow (ascending; missing values last).
SORTS: dict[str, Callable[[AtlasRow], Any]] = {
    "pair": lambda r: r.index,
    "class (pipeline order)": lambda r: (STAGES.index(r.stage), r.index),
    "PIR, lowest first": lambda r: (r.patch_inlier_ratio, r.index),
    "IR, lowest first": lambda r: (r.inlier_ratio, r.index),
    "RMSE, highest first": lambda r: (-r.rmse if r.rmse is not None else math.inf, r.index),
    "RANSAC inliers, fewest first": lambda r: (r.ransac_inliers, r.index),
    "patch variance, highest first": lambda r: (
        -r.normalised_variance if r.normalised_variance is not None else math.inf,
        r.index,
    ),
}


class AtlasPanel:
    """The Atlas tab's handles; :meth:`show` renders an :class:`AtlasView`."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.info = gui.add_markdown(
            "**Failure atlas**: every pair of the split by the first pipeline stage that failed "
            "(no overlap, coarse, fine, pose) or registered; `python -m viz atlas` on the command line."
        )
        self.compute = gui.add_button("Compute the atlas of the checkpoints on screen")
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.status = gui.add_markdown("")
        # Plots stay hidden until they have data: an empty Plotly figure draws made-up axes.
        self.counts = gui.add_plotly(_blank_figure(), config=PLOT_CONFIG, aspect=0.6, visible=False)
        self.transition = gui.add_plotly(_blank_figure(), config=PLOT_CONFIG, aspect=0.8, visible=False)
        self.transition_text = gui.add_markdown("", visible=False)
        self.sort = gui.add_dropdown("Sort by", tuple(SORTS))
        self.filter = gui.add_dropdown("Show", (ALL, *CLASSES))
        self.table = gui.add_markdown("")
        self.open = gui.add_dropdown("Open pair", (CHOOSE,))
        self.uncertainty = gui.add_markdown("")
        self.view: AtlasView | None = None
        self.waits: list[str] = []  # per slot: what its next pair job waits behind (:meth:`waiting`)
        self.rows: list[AtlasRow] = []  # the table's rows, in order (what "Open pair" lists)
        self._figures_for: tuple | None = None

    def wire(
        self,
        guard: Callable[..., None],
        open_pair: Callable[[int, str], None],
        compute: Callable[[], None],
    ) -> None:
        """``open_pair(pair index, stepper stage name)`` opens a row; ``compute`` asks for the atlas;
        ``guard(action, *args)`` runs a callback under the app's lock."""
        self.sort.on_update(lambda _: guard(self._render_table))
        self.filter.on_update(lambda _: guard(self._render_table))
        self.compute.on_click(lambda _: guard(compute))
        self.open.on_update(lambda _: guard(self._on_open, open_pair))

    def waiting(self, waits: list[str]) -> None:
        """Per slot, what its next pair job waits for ("" when none is queued): said in the progress."""
        if waits != self.waits:
            self.waits = waits
            if self.view is not None and self.view.refused is None:
                self._render_progress(self.view.slots)

    def show(self, view: AtlasView) -> None:
        """Render ``view``: progress always, the figures only when an atlas on screen changed."""
        self.view = view
        parts = (self.sort, self.filter, self.table, self.open, self.uncertainty)
        for part in parts:
            if part.visible != (view.refused is None):  # progress re-renders: send only what changed
                part.visible = view.refused is None
        if view.refused is not None:  # nothing to compute, measure or open: say why, once
            self.compute.visible = self.progress.visible = self.transition.visible = self.counts.visible = (
                False
            )
            self.transition_text.visible = False
            self.status.content = f"**The failure atlas needs ground truth:** {view.refused}."
            return
        self.compute.visible = not view.requested
        self._render_progress(view.slots)
        # The atlases are kept by SharedAtlas, so their ids name them; the transition follows from them.
        figures_for = (
            tuple((s.name, id(s.atlas), id(s.partial)) for s in view.slots),
            view.transition is not None,
        )
        if figures_for != self._figures_for:
            self._figures_for = figures_for
            self._render_counts(view.slots)
            self._render_transition(view)
            self._render_uncertainty(view.slots)
        comparing = view.transition is not None
        options = (ALL, *CLASSES, *((CHANGED, FIXED, BROKEN, REGRESSED) if comparing else ()))
        if tuple(self.filter.options) != options:
            self.filter.options = options  # resets to ALL when the filter no longer applies
        self._render_table()

    # ------------------------------------------------------------------------------------ parts

    def _render_progress(self, slots: list[AtlasProgress]) -> None:
        lines, running = [], []
        for i, (slot, s) in enumerate(zip("AB", slots, strict=False)):
            prefix = f"{slot}: " if len(slots) > 1 else ""
            failed = f", {s.failed} failed ({s.error})" if s.failed else ""
            state = "done" if s.atlas is not None else f"{s.done} / {s.total} pairs measured"
            if s.finished and s.atlas is None:
                state = "no pair could be measured"
            elif s.total == 0:
                state = "waiting for the pair list"
            wait = self.waits[i] if i < len(self.waits) and s.atlas is None else ""
            lines.append(f"{prefix}**{s.name}**: {state}{failed}" + (f"; {wait}" if wait else ""))
            if s.total and not s.finished:
                running.append((s.done + s.failed) / max(s.total, 1))
        self.status.content = "  \n".join(lines)
        self.progress.visible = bool(running) and bool(self.view and self.view.requested)
        if running:
            self.progress.value = round(100.0 * min(running), 1)

    def _render_counts(self, slots: list[AtlasProgress]) -> None:
        import plotly.graph_objects as go

        done = [
            (i, s, s.atlas or s.partial) for i, s in enumerate(slots) if (s.atlas or s.partial) is not None
        ]
        self.counts.visible = bool(done)
        if not done:
            return
        so_far = ", ".join(f"{s.done} of {s.total} so far" for _, s, _ in done if s.atlas is None)
        figure = go.Figure(
            [
                go.Bar(
                    x=list(CLASSES),
                    y=[atlas.counts[stage] for stage in STAGES],
                    name=(f"{'AB'[i]}: " if len(slots) > 1 else "") + s.name,
                    marker_color=SLOT_COLORS[i],
                )
                for i, s, atlas in done
            ]
        )
        figure.update_layout(
            title="pairs per class (first stage that failed)" + (f": {so_far}" if so_far else ""),
            barmode="group",
            margin=dict(l=10, r=10, t=40, b=10),
            legend=dict(orientation="h"),
            yaxis=dict(title="pairs"),
        )
        self.counts.figure = figure

    def _render_transition(self, view: AtlasView) -> None:
        import plotly.graph_objects as go

        t = view.transition
        self.transition.visible = self.transition_text.visible = t is not None
        if t is None:
            return
        z = [[t.matrix[a][b] for b in CLASSES] for a in CLASSES]
        figure = go.Figure(
            go.Heatmap(
                z=z, x=CLASSES, y=CLASSES, text=z, texttemplate="%{text}", colorscale="Blues", showscale=False
            )
        )
        figure.update_layout(
            title=f"transition A: {t.before} -> B: {t.after}",
            margin=dict(l=10, r=10, t=40, b=10),
            xaxis=dict(title="B", side="bottom"),
            yaxis=dict(title="A", autorange="reversed"),
        )
        self.transition.figure = figure
        regressed = t.regressed  # between two failures, failing earlier in the pipeline
        self.transition_text.content = (
            f"**{len(t.fixed)} fixed**, **{len(t.broken)} broken**, **{regressed} regressed** (B fails at "
            f"an earlier stage than A), {len(t.moved) - regressed} got further (B fails at a later stage), "
            f"{t.unchanged} unchanged."
        )

    def _render_uncertainty(self, slots: list[AtlasProgress]) -> None:
        lines = []
        for slot, s in zip("AB", slots, strict=False):
            if s.atlas is None:
                continue
            u, prefix = s.atlas.uncertainty, f"{slot}: " if len(slots) > 1 else ""
            if u is None:
                lines.append(f"{prefix}{s.name}: no uncertainty layer, no variance figures.")
                continue
            with_variance = [r.stage for r in s.atlas.rows if r.normalised_variance is not None]
            per_class = ", ".join(
                f"{k} {_num(v, 3)} (n {with_variance.count(k)})" for k, v in u.normalised_variance.items()
            )
            (wrong, right), (failing, others) = u.match_counts, u.pair_counts
            lines.append(
                f"{prefix}{s.name}: normalised patch variance per class {per_class}; AUROC of the "
                f"variance for a wrong coarse match {_num(u.match_auroc, 2)} (n {wrong} wrong / {right} "
                f"right), for a pair failing at the coarse stage {_num(u.coarse_failure_auroc, 2)} "
                f"(n {failing} failing / {others} not)."
            )
        self.uncertainty.content = "**Uncertainty per class**  \n" + "  \n".join(lines) if lines else ""

    def _render_table(self) -> None:
        view = self.view
        slot = view.slots[0] if view is not None and view.slots else None
        first = slot and (slot.atlas or slot.partial)  # the pairs measured so far, row by row
        if first is None:
            self.rows = []
            self.table.content = ""
            if tuple(self.open.options) != (CHOOSE,):
                self.open.options = (CHOOSE,)
            return
        after = view.transition and view.slots[1].atlas.stages()
        rows = [r for r in first.rows if _keep(r, self.filter.value, after)]
        rows.sort(key=SORTS[self.sort.value])
        self.rows = rows
        compare = "B | " if after else ""
        a = "A: " if after else ""  # the figures are A's: say so beside B's class
        lines = [
            f"| pair | {'A' if after else 'class'} | {compare}{a}PIR % | {a}IR % | {a}RMSE m | {a}inliers | "
            f"{a}var |",
            "|---|---|" + ("---|" if after else "") + "---|---|---|---|---|",
        ]
        for r in rows[:TABLE_ROWS]:
            b = f"{after[r.index]} | " if after else ""
            lines.append(
                f"| {r.index:03d} | {r.stage} | {b}{_pct(r.patch_inlier_ratio)} | {_pct(r.inlier_ratio)} | "
                f"{_fixed(r.rmse, 3)} | {r.ransac_inliers} | {_fixed(r.normalised_variance, 2)} |"
            )
        more = f'\n\n{len(rows) - TABLE_ROWS} more in "Open pair".' if len(rows) > TABLE_ROWS else ""
        so_far = f" (measured so far: {slot.done} of {slot.total})" if slot.atlas is None else ""
        content = (
            f"{len(rows)} of {len(first.rows)} pairs{so_far} ({self.filter.value}), sorted by "
            f"{self.sort.value}:\n\n" + "\n".join(lines) + more
        )
        options = (CHOOSE, *(row_label(r) for r in rows))
        # Progress of another checkpoint re-renders the tab: send only what changed.
        if self.table.content != content:
            self.table.content = content
        if tuple(self.open.options) != options:
            self.open.options = options

    def _on_open(self, open_pair: Callable[[int, str], None]) -> None:
        label = self.open.value
        if label == CHOOSE:
            return
        row = next((r for r in self.rows if row_label(r) == label), None)
        self.open.value = CHOOSE  # ready for the next choice (runs this again, which returns above)
        if row is not None:
            open_pair(row.index, STEPPER_STAGE[row.stage])


def row_label(row: AtlasRow) -> str:
    """ "007 coarse (PIR 12.0 %, IR 3.1 %)": how "Open pair" lists a row."""
    return (
        f"{row.index:03d} {row.stage} (PIR {_pct(row.patch_inlier_ratio)} %, IR {_pct(row.inlier_ratio)} %)"
    )


def _keep(row: AtlasRow, shown: str, after: dict[int, Stage] | None) -> bool:
    if shown == ALL:
        return True
    if shown in CLASSES:
        return row.stage == shown
    if not after:
        return True
    b = after[row.index]
    if shown == FIXED:
        return row.stage != Stage.REGISTERED and b == Stage.REGISTERED
    if shown == BROKEN:
        return row.stage == Stage.REGISTERED and b != Stage.REGISTERED
    if shown == REGRESSED:
        return row.stage != Stage.REGISTERED and b != Stage.REGISTERED and _earlier(b, row.stage)
    return row.stage != b  # CHANGED


def _earlier(stage: str, than: str) -> bool:
    """Whether class ``stage`` comes before ``than`` in the pipeline (fails earlier)."""
    return CLASSES.index(stage) < CLASSES.index(than)


def _blank_figure():
    import plotly.graph_objects as go

    return go.Figure()


def _pct(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100.0 * value:.1f}"


def _fixed(value: float | None, decimals: int) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{decimals}f}"


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"


__all__ = [
    "ALL",
    "BROKEN",
    "CHANGED",
    "CHOOSE",
    "FIXED",
    "REGRESSED",
    "SORTS",
    "TABLE_ROWS",
    "AtlasPanel",
    "row_label",
]
