"""The status line while a view waits for its traces, and the progress line under it.

A tab that switches checkpoint or pair keeps its previous view on screen until the new trace is drawn
(:class:`viz.app.session.Session`); meanwhile its status line says what is loading, what the worker runs
ahead of it (one job at a time, a running one cannot be stopped) and where the request stands in the
queue (:meth:`viz.app.worker.Worker.place`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from viz.app.panels import registration_message

if TYPE_CHECKING:
    from viz.app.scene import TraceGeometry
    from viz.app.worker import WorkerStatus


def ordinal(n: int) -> str:
    """1 -> "1st", 2 -> "2nd", 11 -> "11th"."""
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def loading_line(name: str, pair: int, place: int | None, status: WorkerStatus, kept: bool) -> str:
    """One view slot's status while its trace is computed: ``place`` in the worker's queue (0: running,
    None: not queued, about to be drawn); ``kept``: the previous view stays on screen meanwhile."""
    head = f"{name}: loading pair {pair}" + (" (the previous view stays until it is ready)" if kept else "")
    if place is None:
        return f"{head}."
    if place == 0:
        return f"{head}: {status.message or 'running'}."
    behind = f"waiting behind: {status.label}" if status.busy else "waiting"
    return f"{head}: {behind}, {ordinal(place)} in the queue."


def status_text(
    slots: list[tuple[str, TraceGeometry | None, bool, int | None, bool]], pair: int, status: WorkerStatus
) -> str:
    """The status line of a view's slots, A's first: (name, geometry on screen, it is the previous view
    kept while loading, the request's place in the queue, the request failed) each. A drawn slot says
    whether it registered the pair, a loading one what it waits for; a failed one says nothing here (its
    error is its own message)."""
    lines = []
    for name, geometry, kept, place, failed in slots:
        if geometry is not None and not kept:
            lines.append(registration_message(name, geometry.trace, pair)[0])
        elif not failed:
            lines.append(loading_line(name, pair, place, status, kept=geometry is not None))
    return "  \n".join(lines)


def show_progress(bar: Any, text: Any, status: WorkerStatus) -> None:
    """The progress bar and line under the status line: the worker's running job."""
    bar.visible = text.visible = status.busy
    if status.busy:
        bar.value = round(100.0 * status.fraction, 1)
        queued = f" ({status.queued} more queued)" if status.queued else ""
        text.content = f"{status.label}: {status.message}{queued}"


__all__ = ["loading_line", "ordinal", "show_progress", "status_text"]
