"""The Run tab's rows, shared by every tab: one :class:`viz.analysis.timeline.TimelineRow` per checkpoint of
the followed run folders (``app.py --run``), by checkpoint content, measured by the worker in the
background (behind whatever a tab asks for), cached where ``python -m viz timeline`` caches them.

Rows are requested as checkpoints are listed, newest first (the step a researcher watching a run wants),
and read from the cache when an earlier app or ``viz timeline`` measured the same bytes on the same pairs.
The training losses beside each row come from the run's ``metrics.jsonl``, re-read when it changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from viz.analysis.timeline import TimelineCache, TimelineRow, TimelineSettings, training_losses
from viz.app.worker import BACKGROUND, one_line

if TYPE_CHECKING:
    from concurrent.futures import Future


class TimelineHost(Protocol):
    """What :class:`SharedTimeline` needs of :class:`viz.app.results.SharedResults`."""

    jobs: object
    worker: object
    names: list[str]
    listeners: list
    lock: object
    gone: set[int]

    def content(self, checkpoint: int) -> str: ...


@dataclass
class RunPoint:
    """One listed checkpoint of a run, with its row once measured."""

    checkpoint: int  # index in the app's checkpoint list
    name: str
    step: int
    row: TimelineRow | None
    error: str | None = None


@dataclass
class RunCurves:
    name: str
    folder: Path
    points: list[RunPoint] = field(default_factory=list)  # by step


@dataclass
class RunView:
    """The Run tab's content: every followed run's points, and how far the measuring is."""

    runs: list[RunCurves]
    measured: int
    total: int
    settings: TimelineSettings


class SharedTimeline:
    def __init__(self, results: TimelineHost, settings: TimelineSettings) -> None:
        self.results = results
        self.settings = settings
        self.rows: dict[str, TimelineRow] = {}  # by content
        self.errors: dict[str, str] = {}  # by content
        self._requests: dict[tuple, Future] = {}
        self._losses: dict[Path, tuple[tuple, dict]] = {}  # metrics.jsonl -> (its stat, step -> losses)
        cache = results.jobs.cache
        self.cache_folder = None if cache.in_memory else cache.folder / "timeline"
        self._cache: TimelineCache | None = None

    @property
    def runs(self) -> tuple[Path, ...]:
        return self.results.jobs.sources.runs

    def _run_checkpoints(self) -> list[tuple[Path, int]]:
        """(run, checkpoint index) of every listed checkpoint of a followed run."""
        runs = {run.resolve(): run for run in self.runs}
        found = []
        for index, source in enumerate(self.results.jobs.sources.checkpoints):
            run = runs.get(source.path.parent.parent.resolve())
            if run is not None and index not in self.results.gone:
                found.append((run, index))
        return found

    def request(self) -> None:
        """Measure every listed checkpoint of the runs not measured yet, newest first (idempotent)."""
        if not self.runs:
            return
        if self._cache is None and self.cache_folder is not None:
            jobs = self.results.jobs
            try:
                self._cache = TimelineCache(self.cache_folder, jobs.sources.data, self.settings)
            except OSError as error:  # no metadata: every row says so
                self.errors["*"] = one_line(error)
                return
        sources = self.results.jobs.sources.checkpoints
        for _, index in sorted(self._run_checkpoints(), key=lambda r: -(sources[r[1]].step or 0)):
            content = self.results.content(index)
            if content in self.rows or content in self.errors:
                continue
            key = ("timeline", content)
            future = self.results.worker.submit(
                f"timeline row of {self.results.names[index]}",
                lambda progress, index=index: self.results.jobs.timeline_row(
                    index, self.settings, self._cache, progress
                ),
                priority=BACKGROUND,
                key=key,
            )
            if self._requests.get(key) is not future:
                self._requests[key] = future
                future.add_done_callback(lambda future, content=content: self._done(content, future))

    def _done(self, requested: str, future: Future) -> None:
        if future.cancelled():
            return
        with self.results.lock:
            self._requests.pop(("timeline", requested), None)
            error = future.exception()
            if error is not None:
                self.errors[requested] = one_line(error)
            else:
                row = future.result()
                self.rows[row.sha256] = row  # the bytes it ran (a file replaced meanwhile runs again)
                if row.sha256 != requested:
                    self.request()
            for listener in list(self.results.listeners):
                listener.run_changed()

    def view(self) -> RunView:
        curves = {run: RunCurves(run.name, run) for run in self.runs}
        sources = self.results.jobs.sources.checkpoints
        measured = total = 0
        for run, index in self._run_checkpoints():
            content = self.results.content(index)
            row = self.rows.get(content)
            source = sources[index]
            error = self.errors.get(content) or self.errors.get("*")
            curves[run].points.append(RunPoint(index, source.name, source.step or 0, row, error))
            total += 1
            measured += row is not None or error is not None
        for run, curve in curves.items():
            curve.points.sort(key=lambda p: p.step)
            losses = self._run_losses(run, [p.step for p in curve.points if p.row is not None])
            for point in curve.points:
                if point.row is not None:
                    point.row.losses, point.row.loss_steps = losses.get(point.step, ({}, 0))
        return RunView(list(curves.values()), measured, total, self.settings)

    def _run_losses(self, run: Path, steps: list[int]) -> dict:
        path = run / "metrics.jsonl"
        try:
            stat = path.stat()
            memo = (stat.st_size, stat.st_mtime_ns, tuple(steps))
        except OSError:
            return {}
        known = self._losses.get(path)
        if known is None or known[0] != memo:
            known = (memo, training_losses(path, steps))
            self._losses[path] = known
        return known[1]


__all__ = ["RunCurves", "RunPoint", "RunView", "SharedTimeline", "TimelineHost"]
