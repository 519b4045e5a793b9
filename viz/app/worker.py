"""One background thread for everything slow (inference, t-SNE, recordings), so the GUI never waits.

Jobs run one at a time, lowest ``priority`` first and in submission order within a priority: what the
user just asked for (:data:`INTERACTIVE`) overtakes the demo-set metrics and the modality gap that fill
in behind it (:data:`BACKGROUND`). One thread, because two model runs at once would only share the
same cores. A job is a function of a ``progress(fraction, message)`` callback; the worker reports
progress to ``on_status`` (the GUI's progress bar) and returns a :class:`concurrent.futures.Future`.
"""

from __future__ import annotations

import heapq
import itertools
import threading
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

INTERACTIVE = 0
BACKGROUND = 1

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class WorkerStatus:
    """What the worker is doing: shown in the GUI's progress bar."""

    label: str  # the running job, "" when idle
    fraction: float  # of the running job, 0..1
    message: str  # its latest progress message
    queued: int  # jobs waiting behind it

    @property
    def busy(self) -> bool:
        return bool(self.label)


@dataclass(order=True)
class _Job:
    priority: int
    order: int
    label: str = ""
    fn: Callable[[Progress], Any] | None = None
    future: Future | None = None
    key: Hashable | None = None


class Worker:
    """A priority queue of jobs served by one daemon thread.

    Args:
        on_status: called (on the worker thread) whenever the status changes.
    """

    def __init__(self, on_status: Callable[[WorkerStatus], None] | None = None) -> None:
        self._on_status = on_status
        self._heap: list[_Job] = []
        self._pending: dict[Hashable, _Job] = {}
        self._counter = itertools.count()
        self._cond = threading.Condition()
        self._closed = False
        self._running: _Job | None = None
        self._fraction, self._message = 0.0, ""  # of the running job
        self._thread = threading.Thread(target=self._serve, name="b23d-app-worker", daemon=True)
        self._thread.start()

    def submit(
        self,
        label: str,
        fn: Callable[[Progress], Any],
        *,
        priority: int = INTERACTIVE,
        key: Hashable | None = None,
    ) -> Future:
        """Queue ``fn(progress)``; a job with the same ``key`` still waiting is reused (its priority raised).

        Returns the job's future (cancel it to drop the job before it starts).
        """
        with self._cond:
            if self._closed:
                raise RuntimeError("Worker: closed")
            if key is not None and key in self._pending:
                job = self._pending[key]
                if priority < job.priority:
                    job.priority = priority
                    heapq.heapify(self._heap)
                return job.future
            job = _Job(priority, next(self._counter), label, fn, Future(), key)
            heapq.heappush(self._heap, job)
            if key is not None:
                self._pending[key] = job
            self._cond.notify()
            status = self._status()
        self._report(status)
        return job.future

    def cancel_pending(self, predicate: Callable[[Hashable | None], bool]) -> int:
        """Cancel the waiting jobs whose key satisfies ``predicate``; returns how many."""
        with self._cond:
            dropped = [job for job in self._heap if predicate(job.key) and job.future.cancel()]
            if dropped:
                self._heap = [job for job in self._heap if not job.future.cancelled()]
                heapq.heapify(self._heap)
                for job in dropped:
                    self._pending.pop(job.key, None)
        return len(dropped)

    def reprioritize(self, predicate: Callable[[Hashable | None], bool], priority: int) -> int:
        """Give the waiting jobs whose key satisfies ``predicate`` a new ``priority``; returns how many."""
        with self._cond:
            changed = [job for job in self._heap if predicate(job.key) and job.priority != priority]
            for job in changed:
                job.priority = priority
            if changed:
                heapq.heapify(self._heap)
        return len(changed)

    def place(self, key: Hashable) -> int | None:
        """Where the job with ``key`` stands: 0 while it runs, ``n`` >= 1 while ``n - 1`` waiting jobs
        run before it, None when no such job is queued or running."""
        return self.first_place(lambda k: k == key)

    def first_place(self, predicate: Callable[[Hashable | None], bool]) -> int | None:
        """:meth:`place` of the first job (running, else next to run) whose key satisfies ``predicate``."""
        with self._cond:
            running = self._running
            if running is not None and running.key is not None and predicate(running.key):
                return 0
            waiting = sorted(job for job in self._heap if not job.future.cancelled())
            return next(
                (n for n, job in enumerate(waiting, 1) if job.key is not None and predicate(job.key)), None
            )

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until no job is queued or running; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._heap and self._running is None, timeout)

    def close(self, wait: bool = True) -> None:
        """Stop taking jobs, cancel the waiting ones and (``wait``) let the running one finish."""
        with self._cond:
            self._closed = True
            for job in self._heap:
                job.future.cancel()
            self._heap.clear()
            self._pending.clear()
            self._cond.notify_all()
        if wait and self._thread is not threading.current_thread():
            self._thread.join()

    @property
    def status(self) -> WorkerStatus:
        with self._cond:
            return self._status()

    # ------------------------------------------------------------------------------------ internals

    def _status(self) -> WorkerStatus:
        running = self._running
        if running is None:
            return WorkerStatus("", 0.0, "", len(self._heap))
        return WorkerStatus(running.label, self._fraction, self._message, len(self._heap))

    def _report(self, status: WorkerStatus) -> None:
        if self._on_status is not None:
            try:
                self._on_status(status)
            except Exception:  # noqa: BLE001 - a broken progress display must not stop the jobs
                pass

    def _serve(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._heap or self._closed)
                if self._closed:
                    self._running = None
                    self._cond.notify_all()
                    return
                job = heapq.heappop(self._heap)
                self._pending.pop(job.key, None)
                if not job.future.set_running_or_notify_cancel():
                    continue
                self._running = job

            def progress(fraction: float, message: str = "") -> None:
                with self._cond:
                    self._fraction, self._message = min(max(float(fraction), 0.0), 1.0), message
                    status = self._status()
                self._report(status)

            progress(0.0, "started")
            try:
                result = job.fn(progress)
            except BaseException as error:  # noqa: BLE001 - the future carries it to whoever waits
                outcome: tuple[bool, Any] = (False, error)
            else:
                outcome = (True, result)
            # Done callbacks run here, on the worker thread, while the job still counts as running:
            # wait_idle() returns only once what they drew is in place.
            if outcome[0]:
                job.future.set_result(outcome[1])
            else:
                job.future.set_exception(outcome[1])
            with self._cond:
                self._running = None
                status = self._status()
                self._cond.notify_all()
            self._report(status)


def ordinal(n: int) -> str:
    """1 -> "1st", 2 -> "2nd", 11 -> "11th"."""
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def wait_text(place: int | None, status: WorkerStatus) -> str:
    """What a job at ``place`` (:meth:`Worker.place`) waits for: "running: ...", "waiting behind: modality
    gap of BL, 2nd in the queue", or "" when it is not queued."""
    if place is None:
        return ""
    if place == 0:
        return f"running: {status.message or 'started'}"
    behind = f"waiting behind: {status.label}, " if status.busy else ""
    return f"{behind}{ordinal(place)} in the queue"


def one_line(error: BaseException) -> str:
    """A failed job's error as the one line the GUI shows (its type's name when it says nothing)."""
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


__all__ = [
    "BACKGROUND",
    "INTERACTIVE",
    "Progress",
    "Worker",
    "WorkerStatus",
    "one_line",
    "ordinal",
    "wait_text",
]
