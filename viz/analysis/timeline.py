"""A training run's diagnostics over its checkpoints: the rows of ``python -m viz timeline`` and the app's
Run tab.

Every checkpoint of a run folder (``RUN/checkpoints/step-<n>.pt``, :mod:`b23d.run_folder`) is measured on
the same pairs of a split: ``pairs`` of them spread evenly over it (:func:`viz.analysis.gap.pair_indices`,
the pairs ``viz gap --pairs`` pools), one forward pass per pair feeding every figure of its row:

- the collapse meter (:mod:`b23d.collapse`) of the fine features and of the coarse tokens (the
  transformer's finest-grid image tokens against its point nodes, ground-truth pairs = patch pairs that
  overlap), and the fine recall in the patch (:func:`b23d.learning_curve.patch_recall`);
- PIR, IR, FMR and RR, aggregated per scene then averaged as ``b23d eval`` does;
- the MMD of the transformer features, pooled and subsampled as ``viz gap`` does (the same figure as
  ``viz gap --pairs N`` for the same N; without its t-SNE, the expensive half);
- the AUROC of patch variance for wrong coarse matches (:mod:`viz.analysis.uncertainty_auroc`, pooled over
  scales; None for a model without per-patch variance);
- the failure-atlas class counts (:func:`viz.analysis.atlas.classify`, default thresholds).

A row is cached under the checkpoint's content digest (with the split's metadata digest and the settings),
so a rerun measures only checkpoints it has not seen; the training losses beside each row are read from
the run's ``metrics.jsonl`` every time (they are the run's, not the checkpoint's).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from viz.analysis.atlas import STAGES, AtlasThresholds, classify

TIMELINE_VERSION = 1  # of the cached rows and the JSON; bump when a measurement changes
LOSS_WINDOW = 50  # training steps up to a checkpoint whose losses are averaged beside its row
LOSS_TERMS = ("loss", "coarse", "fine", "fine_patch", "sigma", "domain", "fine_recall", "fine_patch_recall")
COLLAPSE_FIELDS = ("pixel_pixel", "point_point", "pixel_point", "pixel_point_gt", "gap")


@dataclass(frozen=True)
class TimelineSettings:
    """What every row of a timeline is measured on (part of each row's cache key)."""

    split: str = "val"
    pairs: int = 16
    max_per_modality: int = 1000  # features per modality in the MMD (GapSettings)
    seed: int = 0  # the MMD's subsampling (GapSettings)

    def __post_init__(self) -> None:
        if self.pairs < 1:
            raise ValueError(f"--pairs must be >= 1, got {self.pairs}")

    @property
    def gap(self):
        """These settings as :class:`viz.analysis.gap.GapSettings` (imported here: it imports torch)."""
        from viz.analysis.gap import GapSettings

        return GapSettings(
            split=self.split, pairs=self.pairs, max_per_modality=self.max_per_modality, seed=self.seed
        )


@dataclass
class TimelineRow:
    """One checkpoint's figures (fractions in [0, 1]; None where a figure cannot be computed)."""

    step: int
    checkpoint: str
    sha256: str
    pairs: int  # measured
    fine: dict[str, float]  # the collapse meter of the fine features (COLLAPSE_FIELDS)
    coarse: dict[str, float]  # the same of the coarse tokens
    patch_recall: float | None
    patch_chance: float | None
    pir: float | None
    ir: float
    fmr: float
    rr: float
    mmd: float | None
    auroc: float | None
    auroc_matches: int  # coarse matches the AUROC ranks (0: no per-patch variance)
    atlas: dict[str, int]  # stage -> pairs (viz.analysis.atlas.Stage values)
    losses: dict[str, float] = field(default_factory=dict)  # from metrics.jsonl, not cached
    loss_steps: int = 0  # records averaged into ``losses``

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TimelineRow:
        """The row a :meth:`to_dict` gave; ValueError for anything else (a cache entry edited by hand)."""
        if not isinstance(values, dict):
            raise ValueError("not a mapping")
        names = {f.name for f in dataclasses.fields(cls)}
        if set(values) != names:
            raise ValueError(f"fields {sorted(set(values) ^ names)} differ")
        row = cls(**values)
        if not (isinstance(row.step, int) and isinstance(row.atlas, dict) and isinstance(row.fine, dict)):
            raise ValueError("a field has the wrong type")
        for value in (row.ir, row.fmr, row.rr, row.pir, row.patch_recall, row.mmd, row.auroc):
            if value is not None and not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"{value!r} is not a finite number")
        return row


@dataclass
class RunTimeline:
    """A run folder's rows, by step; ``errors``: checkpoints that could not be measured (one line each)."""

    name: str
    folder: str
    rows: list[TimelineRow]
    errors: dict[str, str] = field(default_factory=dict)  # checkpoint path -> message

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "folder": self.folder,
            "rows": [r.to_dict() for r in self.rows],
            "errors": dict(self.errors),
        }


# ------------------------------------------------------------------------------------- one checkpoint


def _nan_to_none(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _meter_dict(meter) -> dict[str, float]:
    values = meter.to_dict()
    return {name: float(values[name]) for name in COLLAPSE_FIELDS}


def measure_checkpoint(
    path: str | Path,
    data: str | Path,
    settings: TimelineSettings = TimelineSettings(),
    *,
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    loaded: tuple | None = None,
) -> TimelineRow:
    """The :class:`TimelineRow` of one checkpoint (without the training losses).

    ``loaded``: ``(model, checkpoint, digest)`` of :func:`viz.trace.checkpoints.load_model_snapshot`, when
    the caller has it already; ``progress(done, total)`` after each pair.
    """
    import torch

    from b23d.collapse import collapse_meter, mean_meter
    from b23d.data import PairDataset
    from b23d.learning_curve import fine_diagnostics
    from b23d.losses.targets import output_patch_targets
    from b23d.metrics import MetricThresholds, aggregate
    from viz.analysis.atlas_measure import measure_pair
    from viz.analysis.gap import pair_indices, subsample_features
    from viz.analysis.mmd import mmd2_unbiased
    from viz.analysis.uncertainty_auroc import pooled_auroc
    from viz.trace.checkpoints import load_model_snapshot
    from viz.trace.correctness import evaluate_matches

    model, ckpt, digest = loaded or load_model_snapshot(Path(path), device)
    config = model.config
    dataset = PairDataset(
        data, settings.split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    if len(dataset) == 0:
        raise ValueError(f"{data}: split {settings.split!r} has no pairs")
    indices = pair_indices(len(dataset), settings.pairs)
    fine_meters, coarse_meters, recalls, chances, per_pair = [], [], [], [], []
    image_tokens, point_nodes, variances, scales, wrong = [], [], [], [], []
    atlas = dict.fromkeys((str(s) for s in STAGES), 0)
    thresholds, atlas_thresholds = MetricThresholds(), AtlasThresholds()
    with torch.no_grad():
        for done, index in enumerate(indices):
            sample = dataset[index]
            output = model.predict(sample.to(device)).cpu()
            sample = sample.to("cpu")
            judged = evaluate_matches(sample, output, config, thresholds)
            per_pair.append((sample.scene_name, judged.metrics))
            measured = measure_pair(sample, output, config, judged=judged)
            atlas[str(classify(measured, atlas_thresholds))] += 1
            if measured.match_variances:
                variances.append(np.asarray(measured.match_variances))
                scales.append(np.asarray(measured.match_scales))
                wrong.append(~np.asarray(measured.match_correct, dtype=bool))

            meter, choice = fine_diagnostics(sample, output, config.loss, seed=index)
            fine_meters.append(meter)
            if choice is not None:
                recalls.append(choice[0])
                chances.append(choice[1])
            # Coarse tokens: the finest grid's image tokens (layout order starts with them) and the nodes.
            targets = output_patch_targets(sample, output, config.loss)
            finest = targets.image_indices < output.layout.offsets[1]
            coarse_meters.append(
                collapse_meter(
                    output.transformer.image,
                    output.transformer.points,
                    targets.image_indices[finest],
                    targets.node_indices[finest],
                    seed=index,
                )
            )
            image_tokens.append(output.transformer.image.float().numpy())
            point_nodes.append(output.transformer.points.float().numpy())
            if progress is not None:
                progress(done + 1, len(indices))

    summary = aggregate(per_pair).mean
    pooled = np.concatenate(image_tokens), np.concatenate(point_nodes)
    image, points = subsample_features(*pooled, settings.gap)
    mmd = mmd2_unbiased(image, points).mmd if len(image) > 1 and len(points) > 1 else None
    auroc, matches = None, 0
    if variances:
        variance, scale, is_wrong = (np.concatenate(x) for x in (variances, scales, wrong))
        keep = np.isfinite(variance)
        matches = int(keep.sum())
        if matches:
            auroc, _ = pooled_auroc(variance[keep], scale[keep], is_wrong[keep])
    return TimelineRow(
        step=int(ckpt.step),
        checkpoint=str(path),
        sha256=digest,
        pairs=len(indices),
        fine=_meter_dict(mean_meter(fine_meters)),
        coarse=_meter_dict(mean_meter(coarse_meters)),
        patch_recall=float(np.mean(recalls)) if recalls else None,
        patch_chance=float(np.mean(chances)) if chances else None,
        pir=_nan_to_none(summary.patch_inlier_ratio),
        ir=float(summary.inlier_ratio),
        fmr=float(summary.feature_matching_recall),
        rr=float(summary.registration_recall),
        mmd=_nan_to_none(mmd),
        auroc=auroc,
        auroc_matches=matches,
        atlas=atlas,
    )


# ------------------------------------------------------------------------------------------ the cache


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/b23d/timeline`` (``~/.cache/b23d/timeline``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "b23d" / "timeline"


class TimelineCache:
    """Rows as JSON under ``<folder>/<key>.json``, written atomically; an unreadable entry is a miss."""

    def __init__(self, folder: str | Path, data: str | Path, settings: TimelineSettings) -> None:
        from b23d.checkpoint import file_digest
        from b23d.data.dataset import metadata_path

        self.folder = Path(folder)
        self.data, self.settings = Path(data), settings
        self.metadata = file_digest(metadata_path(self.data, settings.split))

    def key(self, checkpoint_sha256: str) -> str:
        fields = {
            "version": TIMELINE_VERSION,
            "checkpoint": checkpoint_sha256,
            "metadata": self.metadata,
            "data": str(self.data.resolve()),
            "settings": dataclasses.asdict(self.settings),
        }
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()

    def load(self, checkpoint_sha256: str) -> TimelineRow | None:
        key = self.key(checkpoint_sha256)
        try:
            payload = json.loads((self.folder / f"{key}.json").read_text(encoding="utf-8"))
            if payload.get("version") != TIMELINE_VERSION or payload.get("key") != key:
                return None
            row = TimelineRow.from_dict(payload["row"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
        return row if row.sha256 == checkpoint_sha256 else None

    def save(self, row: TimelineRow) -> None:
        from b23d.fileio import atomic_write_text

        key = self.key(row.sha256)
        payload = {"version": TIMELINE_VERSION, "key": key, "row": {**row.to_dict(), "losses": {}}}
        payload["row"]["loss_steps"] = 0
        target = self.folder / f"{key}.json"
        if not target.is_dir():  # something else in the entry's place: measured, not cached
            atomic_write_text(target, json.dumps(payload))


# ---------------------------------------------------------------------------------------- run folders


def training_losses(metrics_file: Path, steps: Iterable[int], window: int = LOSS_WINDOW) -> dict[int, tuple]:
    """step -> (mean of each of LOSS_TERMS over the ``window`` records up to that step, records used).

    Lines that are not JSON records with a step (a line cut by a crash) are skipped.
    """
    wanted = sorted(set(steps))
    records: list[tuple[int, dict]] = []
    try:
        with metrics_file.open(encoding="utf-8") as lines:
            for line in lines:
                try:
                    record = json.loads(line)
                    step = int(record["step"])
                except (ValueError, KeyError, TypeError):
                    continue
                records.append((step, record))
    except OSError:
        return {}
    records.sort(key=lambda r: r[0])
    record_steps = np.array([s for s, _ in records], dtype=np.int64)
    found = {}
    for step in wanted:
        inside = [r for s, r in records[np.searchsorted(record_steps, step - window, "right") :] if s <= step]
        if not inside:
            continue
        means = {}
        for term in LOSS_TERMS:
            values = [float(r[term]) for r in inside if isinstance(r.get(term), int | float)]
            if values:
                means[term] = float(np.mean(values))
        found[step] = (means, len(inside))
    return found


def run_checkpoints(run: Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of the run's checkpoints; ValueError in one line for a folder that has none."""
    from b23d.run_folder import checkpoint_files, stray_checkpoint_names

    if not run.is_dir():
        raise ValueError(f"--run {run}: not a folder")
    found = checkpoint_files(run)
    if not found:
        stray = stray_checkpoint_names(run)
        also = f" ({len(stray)} other files there, e.g. {stray[0].name})" if stray else ""
        raise ValueError(f"--run {run}: no step-<n>.pt checkpoints in {run / 'checkpoints'}{also}")
    return found


def measure_run(
    run: str | Path,
    data: str | Path,
    settings: TimelineSettings = TimelineSettings(),
    *,
    cache: TimelineCache | None = None,
    device: str = "cpu",
    say: Callable[[str], None] | None = None,
) -> RunTimeline:
    """Every checkpoint of ``run`` (cached rows read, new ones measured and cached), with its losses."""
    from b23d.checkpoint import file_digest

    run = Path(run)
    rows, errors = [], {}
    for step, path in run_checkpoints(run):
        try:
            digest = file_digest(path)
            row = None if cache is None else cache.load(digest)
            if row is None:
                if say is not None:
                    say(f"{run.name} step {step}: measuring {settings.pairs} pairs")
                row = measure_checkpoint(path, data, settings, device=device)
                if cache is not None:
                    cache.save(row)
            row.checkpoint = str(path)
            rows.append(row)
        except Exception as error:  # noqa: BLE001 - one line per checkpoint, the others still run
            errors[str(path)] = (str(error).strip().splitlines() or [type(error).__name__])[0]
    losses = training_losses(run / "metrics.jsonl", [r.step for r in rows])
    for row in rows:
        row.losses, row.loss_steps = losses.get(row.step, ({}, 0))
    rows.sort(key=lambda r: r.step)
    return RunTimeline(name=run.name, folder=str(run), rows=rows, errors=errors)


def write_json(
    runs: list[RunTimeline], data: str | Path, settings: TimelineSettings, path: str | Path
) -> Path:
    from b23d.fileio import atomic_write_text

    payload = {
        "version": TIMELINE_VERSION,
        "data": str(data),
        "settings": dataclasses.asdict(settings),
        "runs": [r.to_dict() for r in runs],
    }
    return atomic_write_text(Path(path), json.dumps(payload, indent=1))


def format_table(timeline: RunTimeline) -> str:
    """A plain-text table of one run's rows (percent for fractions)."""

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{100 * value:.1f}"

    def num(value: float | None, digits: int = 3) -> str:
        return "-" if value is None else f"{value:.{digits}f}"

    header = ("step", "RR", "IR", "FMR", "PIR", "recall", "fine pp", "fine gap", "coarse gap", "MMD", "AUROC")
    lines = [f"{timeline.name} ({timeline.folder})", "  ".join(f"{h:>10}" for h in header)]
    for r in timeline.rows:
        cells = (
            str(r.step), pct(r.rr), pct(r.ir), pct(r.fmr), pct(r.pir), pct(r.patch_recall),
            num(r.fine["pixel_pixel"]), num(r.fine["gap"]), num(r.coarse["gap"]), num(r.mmd), num(r.auroc),
        )  # fmt: skip
        lines.append("  ".join(f"{c:>10}" for c in cells))
    for path, message in timeline.errors.items():
        where = "" if path in message else f"{path}: "  # most errors name the file already
        lines.append(f"  {where}not measured: {message}")
    return "\n".join(lines)


__all__ = [
    "COLLAPSE_FIELDS",
    "LOSS_TERMS",
    "LOSS_WINDOW",
    "TIMELINE_VERSION",
    "RunTimeline",
    "TimelineCache",
    "TimelineRow",
    "TimelineSettings",
    "default_cache_dir",
    "format_table",
    "measure_checkpoint",
    "measure_run",
    "run_checkpoints",
    "training_losses",
    "write_json",
]
