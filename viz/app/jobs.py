"""What the app's worker thread runs: traces (cached), the modality gap, Rerun recordings.

Everything here calls the ``viz`` package: :class:`viz.trace.probe.Probe` for a trace,
:func:`viz.analysis.gap.analyse_checkpoint` for the t-SNE and MMD (cached by checkpoint content hash under the
app's cache), :func:`viz.rerun.record.record_trace` for a recording. Models stay loaded for the last few
checkpoint contents used, keyed by the digest of the bytes they were built from (a file replaced on disk is
loaded again), so stepping through pairs of one checkpoint loads it once. Methods are meant for one thread
(the worker's).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from viz.app.assets import CheckpointSource, Sources
from viz.app.cache import CACHE_VERSION, TraceCache
from viz.app.worker import Progress

if TYPE_CHECKING:
    from viz.analysis.atlas_measure import MeasurementCache, PairMeasurement

MODELS_KEPT = 2  # loaded models kept in memory (the two sides of a comparison)


@dataclass(frozen=True)
class PairEntry:
    index: int  # in the split's metadata, or in the user's pair list
    scene: str
    image_file: str
    overlap: float | None  # None: a user's pair (no ground truth to measure it)
    description: str = ""  # a user pair's label (:attr:`viz.trace.user_inputs.UserPairFiles.label`)

    @property
    def label(self) -> str:
        """ "003 scene-01 seq-02/frame-000050 (62 %)": how the pair selector lists it."""
        if self.overlap is None:
            return f"{self.index:03d} {self.description}"
        where = Path(self.image_file)
        return f"{self.index:03d} {self.scene} {where.parent.name}/{where.stem} ({self.overlap:.0%})"


class Jobs:
    """Traces, gap results and recordings for the app's sources.

    Args:
        sources: the prepared data, its split and the checkpoints.
        cache: where traces are kept; the gap analysis caches under ``cache.folder / "gap"``.
        device: ``auto`` | ``cpu`` | ``cuda`` | ``cuda:N``.
        threads: torch intra-op threads (0: torch's default). Small models on a busy machine run far
            faster on one.
        gap_pairs: pairs whose features the modality gap pools (:class:`viz.analysis.gap.GapSettings`).
        gap_points: features per modality in the modality gap's t-SNE and MMD.
    """

    def __init__(
        self,
        sources: Sources,
        cache: TraceCache,
        *,
        device: str = "auto",
        threads: int = 0,
        gap_pairs: int = 8,
        gap_points: int = 1000,
    ) -> None:
        self.sources = sources
        self.cache = cache
        self.device_name = device
        self.threads = threads
        self.gap_pairs = gap_pairs
        self.gap_points = gap_points
        self._models: OrderedDict[str, tuple[Any, Any, str]] = OrderedDict()  # by content digest
        self._datasets: dict[tuple, Any] = {}
        self._configured = False

    # ---------------------------------------------------------------------------------------- pairs

    def pairs(self, progress: Progress | None = None) -> list[PairEntry]:
        """The split's pairs (reads the metadata only), or the user's pairs."""
        self._configure()
        if self.sources.user_pairs:
            return [
                PairEntry(i, "user", str(files.image), None, files.label)
                for i, files in enumerate(self.sources.user_pairs)
            ]
        from b23d.data import PairDataset

        dataset = PairDataset(self.sources.data, self.sources.split)
        return [
            PairEntry(i, str(e["scene_name"]), str(e["image_file"]), float(e["overlap"]))
            for i, e in enumerate(dataset.entries)
        ]

    # --------------------------------------------------------------------------------------- traces

    def trace(
        self,
        checkpoint: int,
        pair: int,
        progress: Progress | None = None,
        defer_save: Callable[[Callable[[], None]], None] | None = None,
    ):
        """The :class:`viz.trace.trace.Trace` of ``pair`` under ``checkpoint``: from the cache, else computed
        and cached; ``defer_save`` is handed the cache write instead, to run it after the trace is drawn.

        Raises what reading the checkpoint or the pair raises (one line naming the file).
        """
        return self.content_trace(checkpoint, pair, progress, defer_save)[1]

    def content_trace(
        self,
        checkpoint: int,
        pair: int,
        progress: Progress | None = None,
        defer_save: Callable[[Callable[[], None]], None] | None = None,
    ):
        """(digest of the checkpoint bytes it ran, :meth:`trace`): the app files results under the digest,
        so a file replaced while the job ran is never shown under its new content."""
        progress = progress or _no_progress
        source = self.sources.checkpoints[checkpoint]
        digest = self._digest(source)
        cached = self.cache.load(self._key(digest, pair))
        if cached is not None:
            progress(1.0, "from the cache")
            return digest, cached
        trace, digest, key = self._run(source, pair, progress)
        save = functools.partial(self.cache.save, key, trace)
        if defer_save is None:
            save()
        else:
            defer_save(save)
        progress(1.0, "done")
        return digest, trace

    def metrics(self, checkpoint: int, pair: int, progress: Progress | None = None) -> tuple[str, str, dict]:
        """(checkpoint digest, scene name, metrics) of ``pair`` under ``checkpoint`` for the demo-set table:
        from the cache, else computed (then only the metrics are kept, not the trace)."""
        progress = progress or _no_progress
        source = self.sources.checkpoints[checkpoint]
        digest = self._digest(source)
        cached = self.cache.load_metrics(self._key(digest, pair))
        if cached is not None:
            return digest, *cached
        trace, digest, key = self._run(source, pair, progress)
        self.cache.save_metrics(key, trace.sample.scene_name, trace.metrics)
        return digest, trace.sample.scene_name, dict(trace.metrics)

    def _run(self, source: CheckpointSource, pair: int, progress: Progress):
        """Probe ``pair`` under ``source``; returns the trace, the digest of the bytes it came from and
        their cache key."""
        self._configure()
        from viz.trace.probe import Probe
        from viz.trace.stages import MODEL_STAGES

        progress(0.05, f"loading {source.name}")
        model, loaded, digest = self._model(source)
        progress(0.15, f"reading pair {pair}")
        sample = self._sample(model.config, pair)
        with Probe(model) as probe, _stage_progress(model, MODEL_STAGES, progress, 0.2, 0.85):
            probe.run(sample)
            progress(0.9, "ground-truth correctness and metrics")
            trace = probe.trace(checkpoint=source.name, step=loaded.step)
        return trace, digest, self._key(digest, pair)

    def _sample(self, config, pair: int):
        """Pair ``pair`` prepared for a model built with ``config``."""
        user_pairs = self.sources.user_pairs
        if user_pairs:
            if not 0 <= pair < len(user_pairs):
                raise ValueError(f"pair {pair}: {len(user_pairs)} pairs were given")
            sample = user_pairs[pair].read(config).sample
            sample.index = pair  # names the trace and its recording apart from the other pairs
            return sample
        dataset = self._dataset(config)
        if not 0 <= pair < len(dataset):
            raise ValueError(f"pair {pair}: the {self.sources.split} split has {len(dataset)} pairs")
        return dataset[pair]

    def measure(
        self,
        checkpoint: int,
        pair: int,
        atlas_cache: MeasurementCache | None,
        progress: Progress | None = None,
    ) -> tuple[str, PairMeasurement]:
        """(digest, :class:`viz.analysis.atlas_measure.PairMeasurement`) of ``pair`` under ``checkpoint`` for
        the Atlas tab: from ``atlas_cache`` (a :class:`viz.analysis.atlas_measure.MeasurementCache`, keyed as
        ``python -m viz atlas``
        keys it), else measured with the model kept for the checkpoint's content and cached."""
        progress = progress or _no_progress
        from viz.analysis.atlas_measure import measure_pair

        source = self.sources.checkpoints[checkpoint]
        digest = self._digest(source)
        if atlas_cache is not None and (hit := atlas_cache.load(self._atlas_key(digest), pair)) is not None:
            return digest, hit
        self._configure()
        progress(0.1, f"loading {source.name}")
        model, _, digest = self._model(source)
        dataset = self._dataset(model.config)
        if not 0 <= pair < len(dataset):
            raise ValueError(f"pair {pair}: the {self.sources.split} split has {len(dataset)} pairs")
        sample = dataset[pair]
        progress(0.3, f"running pair {pair}")
        output = model.predict(sample.to(next(model.parameters()).device))
        measured = measure_pair(sample, output.cpu(), model.config)
        if atlas_cache is not None:
            atlas_cache.save(self._atlas_key(digest), measured)  # under the digest of the bytes it ran
        return digest, measured

    def _atlas_key(self, digest: str) -> str:
        from b23d.data.dataset import metadata_path
        from viz.analysis.atlas_measure import run_key

        metadata = self.cache.file_digest(metadata_path(Path(self.sources.data), self.sources.split))
        return run_key(digest, Path(self.sources.data), self.sources.split, metadata, {})

    # --------------------------------------------------------------------------------- timeline

    def timeline_row(self, checkpoint: int, settings, cache, progress: Progress | None = None):
        """The Run tab's :class:`viz.analysis.timeline.TimelineRow` of ``checkpoint``: from ``cache`` (a
        :class:`viz.analysis.timeline.TimelineCache`, shared with ``python -m viz timeline``), else measured
        with the model kept for the checkpoint's content and cached."""
        progress = progress or _no_progress
        from viz.analysis.timeline import measure_checkpoint

        source = self.sources.checkpoints[checkpoint]
        digest = self._digest(source)
        if cache is not None and (hit := cache.load(digest)) is not None:
            return hit
        self._configure()
        progress(0.05, f"loading {source.name}")
        loaded = self._model(source)
        row = measure_checkpoint(
            source.path,
            self.sources.data,
            settings,
            device=next(loaded[0].parameters()).device,
            loaded=loaded,
            progress=lambda done, total: progress(0.05 + 0.95 * done / total, f"pair {done} / {total}"),
        )
        if cache is not None:
            cache.save(row)
        return row

    # ------------------------------------------------------------------------------ modality gap

    def gap(self, checkpoint: int, progress: Progress | None = None):
        """:func:`viz.analysis.gap.analyse_checkpoint` of one checkpoint on the split (cached by content
        hash)."""
        progress = progress or _no_progress
        self._configure()
        from b23d.device import pick_device
        from viz.analysis.gap import GapSettings, analyse_checkpoint

        source = self.sources.checkpoints[checkpoint]
        if self.sources.data is None:
            raise ValueError("the modality gap runs on a prepared data set (--data), not on your own pairs")
        if not source.path.is_file():
            raise FileNotFoundError(f"{source.path}: checkpoint not found")
        progress(0.1, f"features and t-SNE of {source.name}")
        settings = GapSettings(
            split=self.sources.split, pairs=self.gap_pairs, max_per_modality=self.gap_points
        )
        return analyse_checkpoint(
            source.path,
            self.sources.data,
            settings,
            cache_dir=None if self.cache.in_memory else self.cache.folder / "gap",
            device=pick_device(self.device_name),
        )

    # -------------------------------------------------------------------------------- recordings

    def record(self, trace, folder: str | Path, progress: Progress | None = None) -> Path:
        """Write ``trace``'s Rerun recording (:func:`viz.rerun.record.record_trace`) into ``folder``."""
        progress = progress or _no_progress
        from viz.rerun.record import record_trace, recording_id

        progress(0.2, "writing the Rerun recording")
        return record_trace(trace, Path(folder) / f"{recording_id(trace)}.rrd")

    # --------------------------------------------------------------------------------- internals

    def _digest(self, source: CheckpointSource) -> str:
        if not source.path.is_file():
            raise FileNotFoundError(f"{source.path}: checkpoint not found")
        return self.cache.file_digest(source.path)

    def _key(self, digest: str, pair: int) -> str:
        user_pairs = self.sources.user_pairs
        if not user_pairs:
            return self.cache.key(digest, self.sources.data, self.sources.split, pair)
        from viz.trace.trace import FORMAT_VERSION

        # A user's pair is filed under its files' contents (edited files are read again).
        fields = {
            "version": CACHE_VERSION,
            "trace_format": FORMAT_VERSION,
            "checkpoint": digest,
            "user_pair": {k: self.cache.file_digest(p) for k, p in user_pairs[pair].files.items()},
            "pair": int(pair),
        }
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()

    def _configure(self) -> None:
        if not self._configured and self.threads > 0:
            import torch

            torch.set_num_threads(self.threads)
        self._configured = True

    def _model(self, source: CheckpointSource):
        """(model, checkpoint, digest of the bytes it was built from), kept by that digest: a file
        replaced on disk has another digest, so its old model is never reused for it."""
        from b23d.device import pick_device
        from viz.trace.checkpoints import load_model_snapshot

        digest = self._digest(source)
        if digest in self._models:
            self._models.move_to_end(digest)
            return self._models[digest]
        model, checkpoint, digest = load_model_snapshot(source.path, pick_device(self.device_name))
        self._models[digest] = (model, checkpoint, digest)
        while len(self._models) > MODELS_KEPT:
            self._models.popitem(last=False)
        return model, checkpoint, digest

    def _dataset(self, config):
        from b23d.data import PairDataset

        key = (tuple(config.image_size), config.point_backbone.max_points)
        if key not in self._datasets:
            self._datasets[key] = PairDataset(
                self.sources.data, self.sources.split, image_size=key[0], max_points=key[1]
            )
        return self._datasets[key]


def _no_progress(fraction: float, message: str = "") -> None:
    pass


@contextlib.contextmanager
def _stage_progress(model, stages: tuple[str, ...], progress: Progress, start: float, end: float):
    """Report ``progress`` as each of the model's stage submodules finishes (forward hooks)."""
    present = [(name, m) for name in stages if (m := getattr(model, name, None)) is not None]
    handles = []
    for i, (name, module) in enumerate(present):

        def hook(*_: Any, i: int = i, name: str = name) -> None:
            progress(start + (end - start) * (i + 1) / len(present), f"ran {name.replace('_', ' ')}")

        handles.append(module.register_forward_hook(hook))
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


__all__ = ["MODELS_KEPT", "Jobs", "PairEntry"]
