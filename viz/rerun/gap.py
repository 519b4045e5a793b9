"""The modality gap as one Rerun recording: per checkpoint the t-SNE plot of f_i' and f_p', and the MMD.

The results are :func:`viz.analysis.gap.analyse`'s. The recording logs them over a ``checkpoint``
sequence timeline (0, 1, ... in the order given), so scrubbing compares embeddings while the MMD curve
builds up.
"""

from __future__ import annotations

from pathlib import Path

from b23d.fileio import atomic_write
from viz.analysis.gap import IMAGE_LABEL, POINT_LABEL, GapResult
from viz.trace import colors


def record_gap(results: list[GapResult], path: str | Path, *, application_id: str = "b23d") -> Path:
    """One Rerun recording: per checkpoint (``checkpoint`` timeline) the t-SNE plot and the MMD."""
    import rerun as rr
    import rerun.blueprint as rrb

    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="t-SNE of f_i' (orange, image) and f_p' (blue, point)", origin="gap/tsne"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="MMD (image vs point features)", origin="gap/mmd"),
                rrb.TextDocumentView(name="checkpoints", origin="gap/info"),
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="checkpoint", state="expanded"),
    )

    def write(tmp: Path) -> None:
        rec = rr.RecordingStream(application_id, recording_id="modality-gap", send_properties=False)
        rec.set_log_time_enabled(False)
        rec.save(tmp, default_blueprint=blueprint)
        rec.send_recording_name(f"modality gap over {len(results)} checkpoints")
        try:
            rec.log(
                "gap",
                rr.AnnotationContext(
                    [
                        (IMAGE_LABEL, "image feature", colors.IMAGE),
                        (POINT_LABEL, "point feature", colors.POINT),
                    ]
                ),
                static=True,
            )
            rec.log("gap/mmd", rr.SeriesLines(names="MMD"), static=True)
            for index, result in enumerate(results):
                rec.set_time("checkpoint", sequence=index)
                rec.log(
                    "gap/tsne",
                    rr.Points2D(result.embedding, class_ids=result.modality, radii=rr.Radius.ui_points(2.0)),
                )
                rec.log("gap/mmd", rr.Scalars(result.mmd))
                rec.log("gap/info", rr.TextDocument(_table(results, index), media_type="text/markdown"))
        finally:
            rec.disconnect()

    atomic_write(Path(path), write)
    return Path(path)


def _table(results: list[GapResult], current: int) -> str:
    rows = "\n".join(
        f"| {f'**{r.label}**' if i == current else r.label} | {r.mmd:.4f} | {r.num_image} / {r.num_point} |"
        for i, r in enumerate(results)
    )
    return f"| checkpoint | MMD | image / point features |\n|---|---|---|\n{rows}\n"


__all__ = ["record_gap"]
