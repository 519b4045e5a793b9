"""The GUI panels beside the 3D view: the image with its overlays, modality gap, metrics (scores: scores.py).

Each panel creates its handles once (in the GUI container that is current when it is built) and
updates their properties afterwards. Images are the same textures the 3D image plane shows
(:class:`viz.app.scene.TraceGeometry`), so the two views never disagree.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from viz.app.state import COLOR_BY_HEIGHT, COLOR_BY_SCORE, COLOR_BY_STAGE, COLOR_BY_UNCERTAINTY
from viz.trace import colors
from viz.trace.stages import (
    COARSE,
    FINE,
    INLIERS,
    INPUTS,
    PER_LEVEL_VARIANCE,
    POSE,
    VARIANCE,
    VIEW_STAGES,
    VIEW_TEXT,
)

if TYPE_CHECKING:
    import viser

    from viz.app.scene import TraceGeometry
    from viz.trace.trace import Trace

VARIANCE_BAND = 28  # px under each variance map for its range (two lines)
_BLANK = np.full((8, 8, 3), 255, dtype=np.uint8)
SLOT_NAMES = ("A", "B")
# A variance map whose (max - min) / mean is below this is "flat": each map's colours span its own range,
# so a flat one is painted green to red all the same. Measured on demo pair 0 at scales 0 / 1 / 2: untrained
# 0.3 / 0.6 / 0.6 % (0.00994 .. 0.00997 at scale 0), in-training (step 1000) 130 / 121 / 206 %, trained
# (step 22320) 153 / 120 / 271 %. 5 % sits about 10x above the untrained maps and 20x below the others.
FLAT_VARIANCE_SPREAD = 0.05
FLAT = "flat: no uncertainty signal"
PLOT_CONFIG = {"displayModeBar": False}  # Plotly's toolbar covered the charts' titles
SELECTED_BAR, OTHER_BAR = "rgb(60,60,60)", "rgb(190,190,190)"  # not orange / blue: those are f_i' / f_p'
COLOR_LEGENDS = {
    COLOR_BY_STAGE: "grey, but at the features stage their PCA colours, at the variance stage the matched "
    "patch's uncertainty and at the score stage the point-patch score",
    COLOR_BY_HEIGHT: "viridis, dark violet (low) -> green -> yellow (high)",
    COLOR_BY_SCORE: "each node's best final similarity, dark blue (low) -> white (high)",
    COLOR_BY_UNCERTAINTY: "the variance of the image patch each node matches best, green "
    "(certain) -> yellow -> red (uncertain)",
}


class ImagePanel:
    """The picture with the stage's overlay and the per-scale variance maps with their patch grids."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.main = [gui.add_image(_BLANK, label=name, format="jpeg") for name in SLOT_NAMES]
        self.legend = gui.add_markdown("")  # what the colours of the stage on screen mean
        gui.add_markdown(
            "**Per-patch variance** (Figure 1a), scales 0 | 1 | 2: green = certain, yellow, red = "
            "uncertain; each scale normalised to its own range, written under it (a map spreading under "
            f"{FLAT_VARIANCE_SPREAD:.0%} of its mean is marked flat)."
        )
        self.variances = [gui.add_image(_BLANK, label=name, format="jpeg") for name in SLOT_NAMES]
        for slot in range(len(SLOT_NAMES)):
            self.hide(slot)

    def show_texture(self, slot: int, texture: np.ndarray, label: str) -> None:
        self.main[slot].image = texture
        self.main[slot].label = label
        self.main[slot].visible = True

    def show_variances(self, slot: int, geometry: TraceGeometry, name: str) -> None:
        image, ranges = variance_strip(geometry)
        self.variances[slot].image = image
        self.variances[slot].label = f"{name}: " + "; ".join(ranges)
        self.variances[slot].visible = True

    def show_legend(self, trace: Trace, stage: int) -> None:
        """The legend of ``stage`` for ``trace`` (:func:`stage_legend`)."""
        self.legend.content = stage_legend(trace, stage)

    def hide(self, slot: int) -> None:
        self.main[slot].visible = False
        self.variances[slot].visible = False


class GapPanel:
    """The modality gap (Figure 1b): t-SNE of f_i' vs f_p' for one checkpoint, MMD across checkpoints."""

    def __init__(self, gui: viser.GuiApi) -> None:
        import plotly.graph_objects as go

        self.info = gui.add_markdown("The modality gap is computed in the background.")
        # Each plot is hidden, with a line saying how far it is, until it has data: an empty Plotly
        # figure draws made-up axes (-1..4, 0..6).
        self.tsne_note = gui.add_markdown("")
        self.tsne = gui.add_plotly(go.Figure(), config=PLOT_CONFIG, aspect=1.0, visible=False)
        self.mmd_note = gui.add_markdown("")
        self.mmd = gui.add_plotly(go.Figure(), config=PLOT_CONFIG, aspect=1.6, visible=False)
        # What the notes say, from the latest show(): (t-SNE's checkpoint or None when drawn or refused,
        # it failed, checkpoints done, the MMD is drawn, failed, listed, background).
        self._notes: tuple = (None, False, 0, True, 0, 1, True)
        self._wait = ""

    def waiting(self, wait: str) -> None:
        """What the selected checkpoint's gap job waits for (:func:`viz.app.worker.wait_text`)."""
        if wait != self._wait:
            self._wait = wait
            self._render_notes()

    def _render_notes(self) -> None:
        """The line in place of each plot without data: how far it is, or why nothing comes."""
        name, failed, done, mmd_drawn, errors, total, background = self._notes
        wait = f": {self._wait}" if self._wait else ""
        # A job queued on request is computing even with --no-background.
        state = f"computing ({done} of {total} checkpoints done){wait}" if background or wait else ""
        if errors >= total:
            state = "no checkpoint has a gap (see the table)"
        state = state or "not computed (--no-background)"
        tsne = (
            "" if name is None else f"**t-SNE of {name}**: {'failed (see the table)' if failed else state}."
        )
        mmd = "" if mmd_drawn else f"**MMD**: {state}."
        for handle, text in ((self.tsne_note, tsne), (self.mmd_note, mmd)):
            handle.visible = bool(text)
            if handle.content != text:
                handle.content = text

    def show(
        self,
        results: dict[int, Any],
        names: list[str],
        selected: int,
        errors: dict[int, str],
        refused: str | None = None,
        background: bool = True,
        wait: str = "",
    ) -> None:
        """``results``: checkpoint index -> :class:`viz.analysis.gap.GapResult` (those computed so far);
        ``refused``: why no checkpoint can have a gap (your own pairs), shown instead of any table;
        ``background``: whether the gaps are computed at all (not with ``--no-background``); ``wait``: what
        the selected checkpoint's gap job waits for, "" when none is queued."""
        import plotly.graph_objects as go

        self._wait = wait
        done = sorted(results)
        current = results.get(selected)
        self.tsne.visible, self.mmd.visible = current is not None, bool(done) and refused is None
        if refused is not None:  # nothing will ever be computed: say why, instead of "computing"
            self.info.content = f"**The modality gap needs a prepared data set:** it {refused}."
            self._notes = (None, False, 0, True, 0, 1, background)
            self._render_notes()
            return
        lines = []
        name = None if current is not None else names[selected]
        self._notes = (name, selected in errors, len(done), bool(done), len(errors), len(names), background)
        self._render_notes()
        if current is not None:
            traces = []
            for label, name, rgb in ((1, "image f_i'", colors.IMAGE), (0, "point f_p'", colors.POINT)):
                keep = current.modality == label
                traces.append(
                    go.Scatter(
                        x=current.embedding[keep, 0],
                        y=current.embedding[keep, 1],
                        mode="markers",
                        name=name,
                        marker=dict(size=4, color=f"rgb({rgb[0]},{rgb[1]},{rgb[2]})", opacity=0.7),
                    )
                )
            figure = go.Figure(traces)
            figure.update_layout(
                title=f"t-SNE, {names[selected]}: MMD {current.mmd:.4f}",
                margin=dict(l=10, r=10, t=40, b=10),
                legend=dict(orientation="h"),
                xaxis=dict(visible=False),
                yaxis=dict(visible=False, scaleanchor="x"),
            )
            self.tsne.figure = figure
        if done:
            bar_colors = [SELECTED_BAR if i == selected else OTHER_BAR for i in done]
            figure = go.Figure(go.Bar(x=[names[i] for i in done], y=[results[i].mmd for i in done]))
            figure.update_traces(marker_color=bar_colors)
            figure.update_layout(title="MMD of image vs point features", margin=dict(l=10, r=10, t=40, b=10))
            self.mmd.figure = figure
        for i in done:
            r = results[i]
            lines.append(f"| {names[i]} | {r.mmd:.4f} | {r.num_image} / {r.num_point} |")
        for i, message in sorted(errors.items()):
            lines.append(f"| {names[i]} | error | {message} |")
        waiting = len(names) - len(done) - len(errors)
        table = "| checkpoint | MMD | image / point features |\n|---|---|---|\n" + "\n".join(lines)
        if not background:
            note = f"\n\n{waiting} checkpoint(s) not computed: the app runs with --no-background."
        else:
            note = f"\n\n{waiting} checkpoint(s) still to compute." if waiting > 0 else ""
        empty = "The modality gap is computed in the background." if background else ""
        self.info.content = (table if lines else empty) + note


class MetricsPanel:
    """The pair's metrics per checkpoint on screen, and each checkpoint's over the demo set."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.pair = gui.add_markdown("No pair loaded yet.")
        self.demo = gui.add_markdown("")

    def show_pair(self, rows: list[tuple[str, dict[str, Any], int]]) -> None:
        """``rows``: (checkpoint name, trace.metrics, RANSAC inlier count) per checkpoint on screen."""
        if not rows:
            self.pair.content = "No pair loaded yet."
            return
        self.pair.content = "**This pair**\n\n" + pair_metrics_table(rows)

    def show_demo(self, summaries: list[tuple[str, Any, int, int, int]]) -> None:
        """``summaries``: (name, :class:`b23d.metrics.MetricsSummary` or None, pairs done, pairs that failed
        to run, pairs in the split) per checkpoint."""
        if summaries and all(total == 0 for *_, total in summaries):
            self.demo.content = "**Over the demo set**: only for a prepared data set (`--data`)."
            return
        header = "| checkpoint | IR % | FMR % | RR % | PIR % | RRE deg | RTE m | n |\n" + "|---" * 8 + "|"
        rows = []
        for name, summary, done, failed, total in summaries:
            count = f"{done} / {total}" + (f", {failed} failed" if failed else "")
            if summary is None:
                rows.append(f"| {name} | | | | | | | {count} |")
                continue
            m = summary.mean
            # RRE / RTE average the registered pairs only: their own n, which is often 0 early in training.
            registered = sum(round(s.registration_recall * s.pairs) for s in summary.scenes.values())
            rows.append(
                f"| {name} | {_pct(m.inlier_ratio)} | {_pct(m.feature_matching_recall)} | "
                f"{_pct(m.registration_recall)} | {_pct(m.patch_inlier_ratio)} | "
                f"{_num(m.rre, 2)} (n {registered}) | {_num(m.rte, 3)} (n {registered}) | {count} |"
            )
        self.demo.content = (
            "**Over the demo set** (per scene, then averaged)\n\n"
            + header
            + "\n"
            + "\n".join(rows)
            + "\n\nn: the pairs IR, FMR, RR and PIR average (run so far / in the demo set); RRE and RTE "
            "average the registered ones only, n in brackets."
        )


# ----------------------------------------------------------------------------------- helpers


def variance_strip(geometry: TraceGeometry, gap: int = 6) -> tuple[np.ndarray, list[str]]:
    """The per-scale variance textures side by side at a third of their width, and each one's range."""
    textures, ranges = [], []
    for s, texture in enumerate(geometry.variance_textures):
        if texture is None:  # no layer, or one variance for the level: nothing per patch to draw
            texture = np.full_like(geometry.stage_textures[0], 255)
            ranges.append(f"scale {s}: {geometry.trace.level_variance_text(s)}")
            band = ""
        else:
            band = variance_range(geometry.trace.patch_variance(s))
            ranges.append(f"scale {s}: {band}")
        height, width = texture.shape[:2]
        thumb = cv2.resize(texture, (width // 3, height // 3), interpolation=cv2.INTER_AREA)
        # The range under each map, where the eye is: the colours mean nothing without it.
        under = np.full((VARIANCE_BAND, width // 3, 3), 255, dtype=np.uint8)
        for row, text in enumerate(band.replace(" (", "\n(").split("\n")):
            cv2.putText(
                under, text, (2, 11 + 12 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1, cv2.LINE_AA
            )
        textures.append(np.concatenate([thumb, under], axis=0))
        textures.append(np.full((height // 3 + VARIANCE_BAND, gap, 3), 255, dtype=np.uint8))
    return np.concatenate(textures[:-1], axis=1), ranges


def variance_spread(variance: np.ndarray) -> float:
    """(max - min) / mean of a variance map: how much its patches differ, relative to their level."""
    values = np.asarray(variance, dtype=np.float64)
    mean = abs(float(values.mean()))
    return float(values.max() - values.min()) / mean if mean > 0 else 0.0


def variance_range(variance: np.ndarray) -> str:
    """ "0.0024 .. 0.0573", with "(flat: no uncertainty signal)" for a map under FLAT_VARIANCE_SPREAD."""
    text = f"{float(np.min(variance)):.3g} .. {float(np.max(variance)):.3g}"
    return text + (f" ({FLAT})" if variance_spread(variance) < FLAT_VARIANCE_SPREAD else "")


def pair_metrics_table(rows: list[tuple[str, dict[str, Any], int]]) -> str:
    """Markdown table: one column per checkpoint, the paper's metrics as rows.

    A metric absent from every checkpoint's dict (a pair without ground truth: :attr:`viz.trace.trace.Trace.
    metrics`) is left out, and a line under the table says which and why; nothing is shown in its place."""
    fields = (
        ("IR, inlier ratio (%)", "inlier_ratio", _pct),
        ("fine correspondences", "num_correspondences", str),
        ("RMSE (m)", "rmse", lambda v: _num(v, 3)),
        ("RRE (deg)", "rre", lambda v: _num(v, 2)),
        ("RTE (m)", "rte", lambda v: _num(v, 3)),
        ("registered (RMSE < 0.1 m)", "registered", _yes),
        ("pose estimated", "pose_success", _yes),
        ("PIR, patch inlier ratio (%)", "patch_inlier_ratio", _pct),
    )
    header = "| metric | " + " | ".join(name for name, _, _ in rows) + " |"
    rule = "|---|" + "---|" * len(rows)
    lines = [header, rule]
    absent = []
    for title, key, fmt in fields:
        if all(key not in m for _, m, _ in rows):  # not computed (None: computed, undefined)
            absent.append(title.split(",")[0].split(" (")[0])
            continue
        lines.append(f"| {title} | " + " | ".join(fmt(m.get(key)) for _, m, _ in rows) + " |")
    lines.append("| RANSAC inliers | " + " | ".join(str(n) for _, _, n in rows) + " |")
    if absent:
        missing = "no depth" if any("rmse" in m for _, m, _ in rows) else "no ground truth"
        lines += ["", f"Not computed ({missing} for this pair): {', '.join(absent)}."]
    return "\n".join(lines)


_MATCH_KINDS = {COARSE: "coarse", FINE: "fine", INLIERS: "fine"}


def stage_markdown(stage: int, trace: Trace | None = None) -> str:
    """The text under the stage slider; for a pair without ground truth, what it shows instead."""
    return f"**{stage}. {VIEW_STAGES[stage]}**  \n" + _stage_text(stage, trace)


def _stage_text(stage: int, trace: Trace | None) -> str:
    if stage == POSE and trace is not None and trace.output.pose is None:
        # No estimated camera to promise: say that the pose failed, and why.
        estimate = trace.output.pose_estimate
        why = estimate.failure if estimate is not None and estimate.failure else "the pose step did not run"
        shown = " The ground-truth camera (green) is shown." if trace.gt_pose is not None else ""
        return f"No pose was estimated: {why}.{shown} Metrics in the Metrics tab."
    if trace is None or trace.has_ground_truth:
        return VIEW_TEXT[stage]
    placed = (
        "the ground-truth frustum (green)"
        if trace.gt_pose is not None
        else "the estimated camera's frustum (no ground-truth pose)"
        if trace.output.pose is not None
        else "no frustum: no camera is known (no ground truth, no pose estimate), see the Image tab"
    )
    if stage == INPUTS:
        return f"The picture on {placed}, and the fragment."
    if stage in _MATCH_KINDS:
        what = {COARSE: "Coarse patch matches", FINE: "Fine pixel-point matches", INLIERS: "RANSAC inliers"}
        return f"{what[stage]}, {trace.match_legend(_MATCH_KINDS[stage])}."
    if stage == POSE:
        if trace.gt_pose is None:
            return "The estimated camera (magenta); no ground-truth pose to compare it with."
    return VIEW_TEXT[stage]


def stage_legend(trace: Trace, stage: int) -> str:
    """What the colours on screen mean at ``stage``: the match colours, and why a pair without ground
    truth shows scores instead of correctness."""
    if stage in _MATCH_KINDS:
        return f"**Match colours:** {trace.match_legend(_MATCH_KINDS[stage])}."
    per_level = [s for s in range(trace.layout.num_scales) if trace.variance_kind(s) == "per level"]
    if stage == VARIANCE and per_level:
        scales = ", ".join(str(s) for s in per_level)
        return f"**Variance, scale {scales}:** {PER_LEVEL_VARIANCE}, no per-patch map to draw."
    if stage == VARIANCE:
        maps = [(s, trace.patch_variance(s)) for s in range(trace.layout.num_scales)]
        ranges = "; ".join(f"scale {s} {variance_range(v)}" for s, v in maps if v is not None)
        return f"**Variance** (green .. red spans each scale's own range): {ranges}."
    if not trace.has_ground_truth:
        missing = "no depth" if trace.gt_pose is not None else "no ground truth"
        return f"**This pair has {missing}:** matches are coloured by score, not correctness."
    return ""


def registration_message(name: str, trace: Trace, pair: int) -> tuple[str, bool]:
    """(status line, is an error) for ``trace`` just drawn: registered or not, as far as it is known."""
    metrics = trace.metrics
    count = metrics.get("num_correspondences", len(trace.output.fine.pixels))
    if not metrics.get("pose_success"):
        # Not registering is a finding about the model, not a failure of the app: no "Error".
        estimate = trace.output.pose_estimate
        why = "0 fine matches passed the threshold" if count == 0 else None
        why = why or (estimate.failure if estimate is not None and estimate.failure else "no pose")
        return f"{name}: not registered on pair {pair}: {why} ({count} fine matches).", False
    if metrics.get("rmse") is None:
        inliers = int(trace.ransac_inliers.sum())
        return (
            f"{name}: pose estimated on pair {pair} from {count} fine matches ({inliers} RANSAC inliers); "
            "no ground-truth pose to check it against.",
            False,
        )
    if not metrics.get("registered"):
        return (
            f"{name}: pose estimated on pair {pair} but not registered (RMSE {metrics['rmse']:.3f} m).",
            False,
        )
    return f"{name}: registered on pair {pair} (RMSE {metrics['rmse']:.3f} m).", False


def registration_status(drawn: list[tuple[str, Trace]], pair: int) -> str:
    """The status line of the (name, trace) scenes drawn: one :func:`registration_message` line each."""
    return "  \n".join(registration_message(name, trace, pair)[0] for name, trace in drawn)


def show_look_through(button, geometry: TraceGeometry | None) -> None:
    """Name the camera the "look through" ``button`` goes to, and disable it when the pair has none."""
    if geometry is not None:
        label, disabled = look_through_label(geometry)
        if (button.label, button.disabled) != (label, disabled):
            button.label, button.disabled = label, disabled


def look_through_label(geometry: TraceGeometry) -> tuple[str, bool]:
    """(label, disabled) of the "look through" button: the camera it goes to, the picture's (the ground
    truth, else the estimate), or disabled when the pair has neither."""
    if geometry.gt_camera is not None:
        return "Look through the ground-truth camera", False
    if geometry.view_camera is not None:
        return "Look through the estimated camera (no ground truth)", False
    return "Look through: no camera is known for this pair", True


def color_legend(mode: str) -> str:
    """What the fragment's colours mean in colour ``mode`` (:data:`viz.app.state.COLOR_MODES`)."""
    return f"*Points:* {COLOR_LEGENDS[mode]}; grey: in no patch." if mode in COLOR_LEGENDS else ""


def _pct(value) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100.0 * value:.1f}"


def _num(value, digits: int) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _yes(value) -> str:
    return "-" if value is None else ("yes" if value else "no")


__all__ = [
    "COLOR_LEGENDS",
    "PLOT_CONFIG",
    "color_legend",
    "GapPanel",
    "ImagePanel",
    "MetricsPanel",
    "look_through_label",
    "registration_status",
    "show_look_through",
    "pair_metrics_table",
    "registration_message",
    "variance_range",
    "variance_spread",
    "variance_strip",
    "stage_legend",
    "stage_markdown",
]
