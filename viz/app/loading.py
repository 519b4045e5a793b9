"""The status line while a view waits for its traces, and the progress line under it.

A tab that switches checkpoint or pair keeps its previous view on screen until the new trace is drawn
(:class:`viz.app.session.Session`); meanwhile its status line says what is loading, what the worker runs
ahead of it (one job at a time, a running one cannot be stopped) and where the request stands in the
queue (:meth:`viz.app.worker.Worker.place`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from viz.app.panels import registration_message
from viz.app.worker import wait_text

if TYPE_CHECKING:
    from viz.app.results import SharedResults
    from viz.app.state import Shown
    from viz.app.worker import WorkerStatus


def loading_line(name: str, pair: int, place: int | None, status: WorkerStatus, kept: bool) -> str:
    """One view slot's status while its trace is computed: ``place`` in the worker's queue (0: running,
    None: not queued, about to be drawn); ``kept``: the previous view stays on screen meanwhile."""
    head = f"{name}: loading pair {pair}" + (" (the previous view stays until it is ready)" if kept else "")
    wait = wait_text(place, status)
    return f"{head}: {wait}." if wait else f"{head}."


def status_text(
    shown: list[tuple[str, Shown]], results: SharedResults, pair: int, status: WorkerStatus
) -> str:
    """The status line of a view's (name, :class:`viz.app.state.Shown`) slots, A's first. A drawn slot says
    whether it registered the pair, a loading one what it waits for; a failed one says nothing here (its
    error is its own message)."""
    lines, errors = [], results.errors
    for name, s in shown:
        if s.geometry is not None and not s.kept:
            lines.append(registration_message(name, s.geometry.trace, pair)[0])
        elif s.checkpoint is not None and (s.checkpoint, s.pair) not in errors:
            place = results.trace_place(s.checkpoint, s.pair)
            lines.append(loading_line(name, pair, place, status, kept=s.geometry is not None))
    return "  \n".join(lines)


def show_progress(bar: Any, text: Any, status: WorkerStatus) -> None:
    """The progress bar and line under the status line: the worker's running job. Both stay on screen
    when idle (empty bar, :data:`viz.app.controls.IDLE`), so the controls below never move."""
    from viz.app.controls import IDLE

    bar.value = round(100.0 * status.fraction, 1) if status.busy else 0.0
    queued = f" ({status.queued} more queued)" if status.queued else ""
    content = f"{status.label}: {status.message}{queued}" if status.busy else IDLE
    if text.content != content:
        text.content = content


__all__ = ["loading_line", "show_progress", "status_text"]
