"""The failure atlas every tab's Atlas tab shows, computed once per checkpoint content and shared.

Each pair is one background job (:meth:`viz.app.jobs.Jobs.measure`), so a pair the user asks for
overtakes the atlas as it does the demo-set metrics. Measurements are kept by the SHA-256 of the
checkpoint bytes they came from: two checkpoint entries with the same bytes are measured once, and a
checkpoint replaced on disk is measured again. On disk they sit under the app's cache (``atlas/``) in the
format and keys of ``python -m viz atlas``'s cache. Once every pair of a checkpoint has run, its
:class:`viz.analysis.atlas.CheckpointAtlas` is built with the default thresholds (docs/ATLAS.md). Methods run
under the app's lock, as :class:`viz.app.results.SharedResults`'s do. The shared results hold the atlas
and the atlas reads them back through :class:`AtlasHost` (what it needs of them), so this module does not
import :mod:`viz.app.results`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from viz.analysis.atlas import AtlasThresholds, CheckpointAtlas, Transition
from viz.analysis.atlas_measure import CheckpointMeasurements, MeasurementCache
from viz.app.worker import BACKGROUND, Worker, WorkerStatus, one_line, wait_text

if TYPE_CHECKING:
    from concurrent.futures import Future

    from viz.analysis.atlas_measure import PairMeasurement
    from viz.app.jobs import Jobs, PairEntry


class AtlasHost(Protocol):
    """What the atlas reads of the results it is part of (:class:`viz.app.results.SharedResults`)."""

    jobs: Jobs
    worker: Worker
    names: list[str]  # the checkpoint labels
    lock: threading.RLock
    pairs: list[PairEntry]
    listeners: list[Any]  # each has atlas_changed() (viz.app.results.Listener)


@dataclass
class AtlasProgress:
    """How far one checkpoint's atlas is."""

    name: str
    total: int  # pairs in the split
    done: int = 0
    failed: int = 0
    error: str | None = None  # the first failure's message
    atlas: CheckpointAtlas | None = None  # once every pair has run (built from the pairs that did)
    partial: CheckpointAtlas | None = None  # of the pairs measured so far, until then

    @property
    def finished(self) -> bool:
        return self.total > 0 and self.done + self.failed >= self.total


# Why your own pairs get no atlas: its classes are stages that failed *under the ground truth*, and it
# measures the pairs of a prepared split (depth and pose of every pair), which your own pairs are not.
USER_PAIRS_ATLAS = (
    "it sorts each pair by the first stage that failed under the ground truth (depth and pose), so it "
    "runs on a prepared data set (--data), not on your own pairs"
)


@dataclass
class AtlasView:
    """What one session's Atlas tab shows: its checkpoints on screen (A, then B when comparing)."""

    slots: list[AtlasProgress]
    requested: bool  # whether every slot's atlas has been asked for
    transition: Transition | None = None  # A -> B, when both are complete
    refused: str | None = None  # why there is no atlas at all (your own pairs), instead of one


@dataclass
class _Run:
    """The measurements of one checkpoint content, by pair."""

    pairs: dict[int, PairMeasurement] = field(default_factory=dict)
    errors: dict[int, str] = field(default_factory=dict)
    atlas: CheckpointAtlas | None = None
    partial: CheckpointAtlas | None = None  # the pairs measured so far: the tab's table fills row by row


class SharedAtlas:
    """The atlas of each checkpoint on the app's split, for every session."""

    def __init__(self, results: AtlasHost, thresholds: AtlasThresholds | None = None) -> None:
        self.results = results
        self.thresholds = thresholds or AtlasThresholds()  # read when a checkpoint's atlas is built
        cache = results.jobs.cache
        self.cache = None if cache.in_memory else MeasurementCache(cache.folder / "atlas")
        self.digests: dict[int, str] = {}  # checkpoint -> digest its latest measurement came from
        self.runs: dict[str, _Run] = {}  # by digest
        self.requested: set[int] = set()
        self.errors: dict[int, dict[int, str]] = {}  # checkpoint -> pair -> message, before any digest
        self._requests: dict[tuple, Future] = {}

    def request(self, checkpoint: int) -> None:
        """Measure every pair of the split under ``checkpoint`` in the background (idempotent)."""
        results = self.results
        if not results.pairs or self.refused is not None:
            return
        self.requested.add(checkpoint)
        if checkpoint in self.digests:
            # A file replaced on disk is another content with its own atlas. Hashing is remembered while
            # the file's stat stays, so this is one stat unless the file changed.
            try:
                self.digests[checkpoint] = self.results.jobs.cache.file_digest(self._source(checkpoint).path)
            except OSError:
                pass  # gone: the pair jobs say so
        run = self._run(checkpoint)
        for entry in results.pairs:
            pair = entry.index
            if run is not None and (pair in run.pairs or pair in run.errors):
                continue
            if pair in self.errors.get(checkpoint, {}):
                continue
            key = ("atlas", checkpoint, pair)
            future = results.worker.submit(
                f"atlas of {results.names[checkpoint]}, pair {pair}",
                lambda progress, pair=pair: results.jobs.measure(checkpoint, pair, self.cache, progress),
                priority=BACKGROUND,
                key=key,
            )
            if self._requests.get(key) is not future:  # one done callback however often it is asked for
                self._requests[key] = future
                future.add_done_callback(lambda future, pair=pair: self._done(checkpoint, pair, future))

    @property
    def refused(self) -> str | None:
        """Why no checkpoint can have an atlas (:data:`USER_PAIRS_ATLAS`), or None."""
        return USER_PAIRS_ATLAS if self.results.jobs.sources.user_pairs else None

    def progress(self, checkpoint: int) -> AtlasProgress:
        run = self._run(checkpoint)
        early = self.errors.get(checkpoint, {})
        failures = {**early, **(run.errors if run else {})}
        return AtlasProgress(
            name=self.results.names[checkpoint],
            total=len(self.results.pairs),
            done=len(run.pairs) if run else 0,
            failed=len(failures),
            error=next(iter(failures.values()), None),
            atlas=run.atlas if run else None,
            partial=run.partial if run else None,
        )

    def wait(self, checkpoint: int, status: WorkerStatus) -> str:
        """What ``checkpoint``'s next pair job waits for (:func:`viz.app.worker.wait_text`)."""
        place = self.results.worker.first_place(
            lambda k: isinstance(k, tuple) and k[:2] == ("atlas", checkpoint)
        )
        return wait_text(place, status)

    def view(self, checkpoints: tuple[int, ...]) -> AtlasView:
        """The Atlas tab's content for the checkpoints a session shows."""
        from viz.analysis.atlas import transition

        slots = [self.progress(c) for c in checkpoints]
        atlases = [s.atlas for s in slots]
        both = len(atlases) == 2 and all(a is not None for a in atlases)
        same_pairs = both and atlases[0].stages().keys() == atlases[1].stages().keys()
        return AtlasView(
            slots=slots,
            requested=all(c in self.requested for c in checkpoints),
            transition=transition(*atlases) if same_pairs else None,
            refused=self.refused,
        )

    # --------------------------------------------------------------------------------- internals

    def _source(self, checkpoint: int):
        return self.results.jobs.sources.checkpoints[checkpoint]

    def _run(self, checkpoint: int) -> _Run | None:
        digest = self.digests.get(checkpoint)
        return None if digest is None else self.runs.get(digest)

    def _done(self, checkpoint: int, pair: int, future: Future) -> None:
        if future.cancelled():
            return
        results = self.results
        with results.lock:
            self._requests.pop(("atlas", checkpoint, pair), None)
            error = future.exception()
            if error is not None:
                message = f"{results.names[checkpoint]}, pair {pair}: {one_line(error)}"
                run = self._run(checkpoint)
                (run.errors if run is not None else self.errors.setdefault(checkpoint, {}))[pair] = message
            else:
                digest, measured = future.result()
                replaced = self.digests.get(checkpoint) not in (None, digest)
                self.digests[checkpoint] = digest
                run = self.runs.setdefault(digest, _Run())
                # Pairs that failed before any pair gave the content a digest failed under it too: kept as
                # its failures (dropping them made "failed" shrink and the atlas wait for them for ever).
                for early, message in self.errors.pop(checkpoint, {}).items():
                    run.errors.setdefault(early, message)
                run.pairs[pair] = measured
                if replaced:  # the file changed under the app: the pairs measured before run again
                    self.request(checkpoint)
            self._build(checkpoint)
            for listener in list(results.listeners):
                listener.atlas_changed()

    def _build(self, checkpoint: int) -> None:
        """The checkpoint's atlas once every pair of the split has run (or failed), until then the atlas of
        the pairs measured so far (its table is the tab's, filled row by row)."""
        from viz.analysis.atlas import build_checkpoint_atlas

        run, digest = self._run(checkpoint), self.digests.get(checkpoint)
        if run is None or run.atlas is not None or not run.pairs:
            return
        complete = len(run.pairs) + len(run.errors) >= len(self.results.pairs)
        source = self._source(checkpoint)
        measured = CheckpointMeasurements(
            checkpoint=str(source.path),
            label=source.name,
            sha256=digest,
            step=source.step or 0,
            ablation=source.ablation or "",
            pairs=[run.pairs[p] for p in sorted(run.pairs)],
        )
        built = build_checkpoint_atlas(measured, self.thresholds)
        run.atlas, run.partial = (built, None) if complete else (None, built)


__all__ = ["USER_PAIRS_ATLAS", "AtlasHost", "AtlasProgress", "AtlasView", "SharedAtlas"]
