"""What every browser tab shares, computed once: the pair list, drawn-ready traces, demo-set metrics and
modality-gap results, and the background jobs that fill them in.

A session asks for a (checkpoint, pair) trace; the first request submits one job to the worker and later
ones (from any tab) wait on the same job. When a result arrives every session is told and draws it if it
still shows that pair; errors are remembered so a pair that cannot run is not retried. All methods run
under the app's lock (callbacks come from viser's thread pool and from the worker's thread).

Every result is filed under the content digest of the checkpoint bytes it ran (traces, demo-set metrics,
gaps, errors), never under the checkpoint's place in the list: a file replaced on disk is another content,
so a tab never shows the old weights' figures for it, nor mixes the two in the demo-set row. Sessions still
ask by checkpoint index; :meth:`SharedResults.content` maps an index to its file's digest now, which is one
``stat`` while every field of it (device, inode, size, mtime, ctime) stays and a rehash when any changes
(:meth:`viz.app.cache.TraceCache.file_digest`). The trust that remains: a file whose stat is unchanged in
every field, ctime included, has unchanged bytes (only the kernel sets ctime, on every write).
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from viz.analysis.timeline import TimelineSettings
from viz.app.atlas_results import SharedAtlas
from viz.app.jobs import Jobs, PairEntry
from viz.app.scene import TraceGeometry
from viz.app.timeline_results import SharedTimeline
from viz.app.worker import BACKGROUND, INTERACTIVE, Worker, WorkerStatus, one_line, wait_text

if TYPE_CHECKING:
    from concurrent.futures import Future

GEOMETRIES_KEPT = 12  # traces kept drawn-ready in memory, over all sessions
USER_PAIRS_GAP = "runs on a prepared data set (--data), not on your own pairs"


class Listener(Protocol):
    """What a session implements to hear about shared results."""

    def pairs_loaded(self) -> None: ...
    def trace_arrived(self, checkpoint: int, pair: int) -> None: ...
    def metrics_changed(self) -> None: ...
    def gap_changed(self) -> None: ...
    def atlas_changed(self) -> None: ...
    def run_changed(self) -> None: ...
    def wanted(self) -> set[tuple[int, int]]: ...


class SharedResults:
    """Results shared by the sessions of one app.

    Args:
        jobs: what computes them; worker: the thread that runs the jobs; names: the checkpoint labels;
        lock: the app's lock; demo_pairs: pairs of the demo-set metrics (spread over the split);
        background: fill in the demo-set metrics and the modality gap behind the current pair.
    """

    def __init__(
        self,
        jobs: Jobs,
        worker: Worker,
        names: list[str],
        lock: threading.RLock,
        *,
        demo_pairs: int,
        background: bool,
        timeline: TimelineSettings | None = None,
    ) -> None:
        self.jobs, self.worker, self.names, self.lock = jobs, worker, names, lock
        self.background = background
        self.listeners: list[Listener] = []
        self.pairs: list[PairEntry] = []
        self.pairs_error: str | None = None
        self.demo_pairs: list[int] = []  # the pairs the demo-set metrics cover
        # All by content (:meth:`content`): (content, pair) / content -> ...
        self.geometries: OrderedDict[tuple[str, int], TraceGeometry] = OrderedDict()
        self._errors: dict[tuple[str, int], str] = {}
        self.demo: dict[str, dict[int, tuple[str, dict]]] = {}  # content -> pair -> (scene, metrics)
        self._gap: dict[str, Any] = {}
        self._gap_errors: dict[str, str] = {}
        self._gap_refused: str | None = None  # why no checkpoint has a gap (your own pairs)
        self._requests: dict[tuple, Future] = {}
        self.first_ready = threading.Event()  # set once a trace is ready to draw
        self._saves = itertools.count()
        self._demo_pairs_wanted = demo_pairs
        self.atlas = SharedAtlas(self)  # the Atlas tab's, per checkpoint content
        self.gone: set[int] = set()  # checkpoints of a followed run whose files were deleted (unlisted)
        self.timeline = SharedTimeline(self, timeline or TimelineSettings())  # the Run tab's rows

    # ------------------------------------------------------------------------------------ pairs

    def load_pairs(self) -> None:
        self.worker.submit("reading the pair list", self.jobs.pairs, key=("pairs",)).add_done_callback(
            self._pairs_done
        )

    def _pairs_done(self, future: Future) -> None:
        from viz.analysis.gap import pair_indices

        with self.lock:
            try:
                self.pairs = future.result()
                if self.user_pairs:
                    # Your own pairs are not a demo set, and the modality gap pools a prepared split.
                    self._gap_refused = USER_PAIRS_GAP
                else:
                    self.demo_pairs = pair_indices(len(self.pairs), self._demo_pairs_wanted)
            except Exception as error:  # noqa: BLE001 - shown in every session
                self.pairs_error = f"cannot read the pairs of {self.jobs.sources.describe}: {one_line(error)}"
            for listener in list(self.listeners):
                listener.pairs_loaded()
            if self.pairs:
                # The first view every tab opens on, prepared before the first tab connects.
                first = self.jobs.sources.default_checkpoint
                self.request_trace(first, 0)
                self.queue_background(first, gap_all=True)
                self.timeline.request()

    def checkpoints_changed(self) -> None:
        """Checkpoints were listed or unlisted (a followed run): measure the new ones' Run-tab rows."""
        if self.pairs:
            self.timeline.request()
        for listener in list(self.listeners):
            listener.run_changed()

    def listed(self, keep: tuple[int, ...] = ()) -> list[str]:
        """The names the checkpoint choices offer: all but the unlisted, except those in ``keep`` (what a
        tab shows stays choosable until it moves away)."""
        return [n for i, n in enumerate(self.names) if i not in self.gone or i in keep]

    @property
    def user_pairs(self) -> bool:
        """The pairs are a user's own (``--image`` / ``--pairs``), not a prepared split."""
        return bool(self.jobs.sources.user_pairs)

    def pair_index(self, label: str) -> int | None:
        """The pair the selector lists as ``label`` (:attr:`PairEntry.label`), None for another label."""
        return next((entry.index for entry in self.pairs if entry.label == label), None)

    def pairs_description(self) -> str:
        """ "12 pairs in prepared (test)." / "2 pairs of your own.": the status line once they are read."""
        if self.user_pairs:
            return f"{len(self.pairs)} pair(s) of your own."
        return f"{len(self.pairs)} pairs in {self.jobs.sources.describe}."

    # ---------------------------------------------------------------------------------- content

    def content(self, checkpoint: int) -> str:
        """The key ``checkpoint``'s results are filed under: its file's SHA-256 now, or ``"missing:<index>"``
        while the file cannot be read (its errors stay its own, and a file that appears is run)."""
        try:
            return self.jobs.cache.file_digest(self.jobs.sources.checkpoints[checkpoint].path)
        except OSError:
            return f"missing:{checkpoint}"

    def _indices(self, content: str) -> list[int]:
        """The checkpoints whose files hold ``content`` now (one file may be listed twice)."""
        return [i for i in range(len(self.names)) if self.content(i) == content]

    @property
    def errors(self) -> dict[tuple[int, int], str]:
        """(checkpoint, pair) -> why it could not run, for the checkpoints' contents now."""
        contents = [self.content(i) for i in range(len(self.names))]
        return {(i, p): m for (c, p), m in self._errors.items() for i, now in enumerate(contents) if now == c}

    @property
    def gap(self) -> dict[int, Any]:
        """checkpoint -> :class:`viz.analysis.gap.GapResult` of its content now."""
        return {i: self._gap[c] for i in range(len(self.names)) if (c := self.content(i)) in self._gap}

    @property
    def gap_errors(self) -> dict[int, str]:
        """checkpoint -> why its content has no gap."""
        if self._gap_refused is not None:
            return dict.fromkeys(range(len(self.names)), self._gap_refused)
        contents = {i: self.content(i) for i in range(len(self.names))}
        return {i: self._gap_errors[c] for i, c in contents.items() if c in self._gap_errors}

    # ----------------------------------------------------------------------------------- traces

    def geometry(self, checkpoint: int, pair: int) -> TraceGeometry | None:
        """The drawing-ready trace of the checkpoint's content now, None until it is computed."""
        key = (self.content(checkpoint), pair)
        geometry = self.geometries.get(key)
        if geometry is not None:
            self.geometries.move_to_end(key)
        return geometry

    def is_current(self, checkpoint: int, geometry: TraceGeometry) -> bool:
        """Whether ``geometry`` ran the bytes ``checkpoint``'s file holds now (False once it is replaced)."""
        return geometry.sha256 == self.content(checkpoint)

    def request_trace(self, checkpoint: int, pair: int) -> None:
        """Compute (or read from the cache) the trace of (checkpoint, pair) for whoever shows it."""
        content = self.content(checkpoint)
        self._submit_once(
            ("trace", content, pair),
            f"{self.names[checkpoint]}, pair {pair}",
            lambda progress: self.jobs.content_trace(checkpoint, pair, progress, defer_save=self._save_later),
            INTERACTIVE,
            lambda future: self._trace_done(checkpoint, content, pair, future),
        )
        self.reprioritize()

    def trace_place(self, checkpoint: int, pair: int) -> int | None:
        """Where the trace job of (checkpoint, pair) stands in the worker's queue (:meth:`Worker.place`)."""
        return self.worker.place(("trace", self.content(checkpoint), pair))

    def _save_later(self, save: Callable[[], None]) -> None:
        """Write a computed trace to the cache as the next job, once it is drawn (not before drawing)."""
        key = ("save", next(self._saves))
        self.worker.submit("caching the trace", lambda progress: save(), priority=INTERACTIVE, key=key)

    def flush(self, timeout: float) -> None:
        """Drop the waiting jobs but the cache writes, and let those finish (before the app closes)."""
        self.worker.cancel_pending(lambda key: not (isinstance(key, tuple) and key[:1] == ("save",)))
        self.worker.wait_idle(timeout)

    def reprioritize(self) -> None:
        """Waiting traces no session shows any more fall behind the ones on screen."""
        wanted = set().union(*(listener.wanted() for listener in self.listeners))
        keys = {("trace", self.content(c), p) for c, p in wanted}
        self.worker.reprioritize(lambda k: k is not None and k[0] == "trace" and k not in keys, BACKGROUND)
        self.worker.reprioritize(lambda k: k is not None and k in keys, INTERACTIVE)

    def _trace_done(self, checkpoint: int, requested: str, pair: int, future: Future) -> None:
        if future.cancelled():
            return
        geometry = error = None
        content = requested
        try:
            # Drawing-ready geometry is built before taking the lock: the GUI stays responsive meanwhile.
            content, trace = future.result()
            geometry = dataclasses.replace(TraceGeometry.from_trace(trace), sha256=content)
        except Exception as caught:  # noqa: BLE001 - shown in the GUI
            error = caught
        with self.lock:
            self._requests.pop(("trace", requested, pair), None)
            if error is not None:
                self._errors[(content, pair)] = f"{self.names[checkpoint]}, pair {pair}: {one_line(error)}"
            else:
                trace = geometry.trace
                self.demo.setdefault(content, {})[pair] = (trace.sample.scene_name, dict(trace.metrics))
                self.geometries[(content, pair)] = geometry
                while len(self.geometries) > GEOMETRIES_KEPT:
                    self.geometries.popitem(last=False)
                self.first_ready.set()
            indices = self._indices(content)
            if checkpoint not in indices and self.content(checkpoint) != content:
                # The file was replaced while the job ran: what was computed is not its content now.
                if (checkpoint, pair) in set().union(*(listener.wanted() for listener in self.listeners)):
                    self.request_trace(checkpoint, pair)
            for listener in list(self.listeners):
                for index in indices:
                    listener.trace_arrived(index, pair)
                listener.metrics_changed()

    # ------------------------------------------------------------------------------- background

    def queue_background(self, checkpoint: int, gap_all: bool = False) -> None:
        """Fill in behind the current pair: this checkpoint's gap, demo-set metrics and atlas, the others'
        gaps."""
        if not self.background or not self.pairs:
            return
        self.request_gap(checkpoint)
        self.request_demo(checkpoint)
        self.atlas.request(checkpoint)
        if gap_all:
            for other in range(len(self.names)):
                self.request_gap(other)

    def request_demo(self, checkpoint: int) -> None:
        """Run ``checkpoint`` on the demo pairs in the background, for the demo-set metrics."""
        content = self.content(checkpoint)
        done = self.demo.get(content, {})
        for pair in self.demo_pairs:
            if pair not in done and (content, pair) not in self._errors:
                self._submit_once(
                    ("metrics", content, pair),
                    f"{self.names[checkpoint]}, pair {pair} (demo set)",
                    lambda progress, pair=pair: self.jobs.metrics(checkpoint, pair, progress),
                    BACKGROUND,
                    lambda future, pair=pair: self._metrics_done(checkpoint, content, pair, future),
                )

    def _metrics_done(self, checkpoint: int, requested: str, pair: int, future: Future) -> None:
        if future.cancelled():
            return
        with self.lock:
            self._requests.pop(("metrics", requested, pair), None)
            error = future.exception()
            if error is not None:
                message = f"{self.names[checkpoint]}, pair {pair}: {one_line(error)}"
                self._errors[(requested, pair)] = message
            else:
                content, scene, metrics = future.result()  # content: the bytes it ran
                self.demo.setdefault(content, {})[pair] = (scene, metrics)
            for listener in list(self.listeners):
                listener.metrics_changed()

    def request_gap(self, checkpoint: int) -> None:
        """Compute (or read from the cache) the modality gap of ``checkpoint`` in the background."""
        content = self.content(checkpoint)
        if content in self._gap or content in self._gap_errors or self._gap_refused is not None:
            return
        self._submit_once(
            ("gap", content),
            f"modality gap (t-SNE, MMD) of {self.names[checkpoint]}",
            lambda progress: self.jobs.gap(checkpoint, progress),
            BACKGROUND,
            lambda future: self._gap_done(checkpoint, content, future),
        )

    def gap_wait(self, checkpoint: int, status: WorkerStatus) -> str:
        """What ``checkpoint``'s gap job waits for (:func:`viz.app.worker.wait_text`), "" when not queued."""
        return wait_text(self.worker.place(("gap", self.content(checkpoint))), status)

    def _gap_done(self, checkpoint: int, requested: str, future: Future) -> None:
        if future.cancelled():
            return
        with self.lock:
            self._requests.pop(("gap", requested), None)
            error = future.exception()
            if error is not None:
                self._gap_errors[requested] = one_line(error)
            else:
                result = future.result()
                self._gap[result.sha256] = result  # the bytes the model was built from
                if result.sha256 != requested:  # replaced while it ran: measure what the file holds now
                    self.request_gap(checkpoint)
            for listener in list(self.listeners):
                listener.gap_changed()

    def demo_summaries(self) -> list[tuple[str, Any, int, int, int]]:
        """Per checkpoint: (name, :class:`b23d.metrics.MetricsSummary` or None, pairs done, failed, total)."""
        from viz.app.state import demo_summary

        demo = set(self.demo_pairs)
        summaries = []
        for checkpoint, name in enumerate(self.names):
            content = self.content(checkpoint)
            done = {p: m for p, m in self.demo.get(content, {}).items() if p in demo}
            failed = sum(1 for c, p in self._errors if c == content and p in demo)
            summary = demo_summary(done.values()) if done else None
            summaries.append((name, summary, len(done), failed, len(demo)))
        return summaries

    def _submit_once(self, key: tuple, label: str, fn: Callable, priority: int, on_done: Callable) -> None:
        """Submit a keyed job with one done callback, however often it is requested while it waits."""
        future = self.worker.submit(label, fn, priority=priority, key=key)
        if self._requests.get(key) is not future:
            self._requests[key] = future
            future.add_done_callback(on_done)


__all__ = ["GEOMETRIES_KEPT", "USER_PAIRS_GAP", "Listener", "SharedResults"]
