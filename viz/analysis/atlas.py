"""The failure atlas: every pair of a split sorted by the first pipeline stage that went wrong.

    python -m viz atlas --checkpoint CK [CK2] --data ROOT [--split test] [--out atlas.json]

For each pair the checkpoint runs once (eval mode) and the ground truth judges each stage in pipeline
order; the pair's class is the first stage that failed (docs/ATLAS.md has the reasoning and the
measurements behind the default thresholds):

1. ``no_overlap``: too small a share of the image's finest patches sees the cloud (has a ground-truth
   partner patch, :func:`b23d.losses.targets.build_patch_targets`): the data, not the model, failed.
2. ``coarse``: the patch inlier ratio (PIR) of the coarse matches is below ``min_patch_inlier_ratio``.
3. ``fine``: the coarse matches are good but the fine inlier ratio (IR) is below ``min_inlier_ratio``
   or fewer than ``min_correct_matches`` fine matches are inliers.
4. ``pose``: enough correct fine matches, but PnP + RANSAC did not register (RMSE >= 0.1 m).
5. ``registered``: the pair is registered; a registered pair is never a failure, whatever its figures.

The per-pair figures are :func:`b23d.metrics.evaluate_output`'s (what ``b23d eval`` reports) and the
coarse-match correctness of :func:`viz.trace.correctness.evaluate_matches`. Next to them the atlas keeps the
uncertainty layer's variance of every matched image patch, so it can say per class whether the paper's
uncertainty flags the failing pairs, beside :mod:`viz.analysis.uncertainty_auroc`'s match-level AUROC.

Measurements are thresholds-free and cached per pair under a content hash (checkpoint bytes, inference
overrides, split metadata bytes, data root, split, pair): a rerun, or a rerun with other thresholds,
reads them back without loading the model. :class:`Atlas` is the typed result with a JSON round trip
(:meth:`Atlas.to_dict` / :meth:`Atlas.from_dict`), what the app's Atlas tab renders.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from viz.analysis.atlas_measure import (
    ATLAS_VERSION,
    CheckpointMeasurements,
    MeasurementCache,
    PairMeasurement,
    measure_checkpoint,
)


class Stage(StrEnum):
    """A pair's class: the first stage that failed, in pipeline order, or ``registered``."""

    NO_OVERLAP = "no_overlap"
    COARSE = "coarse"
    FINE = "fine"
    POSE = "pose"
    REGISTERED = "registered"


STAGES: tuple[Stage, ...] = tuple(Stage)  # pipeline order: rows and columns of every table

# The stage of the pipeline stepper (viz.rerun.record.STAGES) that shows why a pair of each class failed.
STEPPER_STAGE: dict[Stage, str] = {
    Stage.NO_OVERLAP: "inputs",
    Stage.COARSE: "coarse matches",
    Stage.FINE: "fine matches",
    Stage.POSE: "RANSAC inliers",
    Stage.REGISTERED: "pose and metrics",
}


@dataclass(frozen=True)
class AtlasThresholds:
    """Where each stage counts as failed. A stage passes when its figure is *at least* the threshold.

    Each default is the level a stage's output needs for the next stage to have a chance, measured on the
    generated benchmark (docs/ATLAS.md, ``benchmarks/atlas_thresholds.py``): with less overlap no pair's
    coarse matching reached the PIR threshold; below PIR 0.5 no pair's fine matching reached the IR
    threshold; IR 0.1 is where 50 000 RANSAC draws of 4 matches find an all-inlier sample with 99 %
    confidence (and the paper's FMR threshold); no pair with fewer correct fine matches registered.
    """

    min_overlap_fraction: float = 0.6  # share of the finest-grid image patches with a ground-truth partner
    min_patch_inlier_ratio: float = 0.5  # PIR of the coarse matches
    min_inlier_ratio: float = 0.1  # IR of the fine matches
    min_correct_matches: int = 6  # fine matches that are IR inliers

    def __post_init__(self) -> None:
        for name in ("min_overlap_fraction", "min_patch_inlier_ratio", "min_inlier_ratio"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{_option(name)} must be in [0, 1], got {value}")
        if self.min_correct_matches < 0:
            raise ValueError(f"{_option('min_correct_matches')} must be >= 0, got {self.min_correct_matches}")


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def classify(pair: PairMeasurement, thresholds: AtlasThresholds = AtlasThresholds()) -> Stage:
    """The first stage ``pair`` failed under ``thresholds``, or :attr:`Stage.REGISTERED`."""
    if pair.registered:
        return Stage.REGISTERED
    if pair.overlap_fraction < thresholds.min_overlap_fraction:
        return Stage.NO_OVERLAP
    if pair.patch_inlier_ratio < thresholds.min_patch_inlier_ratio:
        return Stage.COARSE
    if (
        pair.inlier_ratio < thresholds.min_inlier_ratio
        or pair.correct_matches < thresholds.min_correct_matches
    ):
        return Stage.FINE
    return Stage.POSE


# ----------------------------------------------------------------------------- the atlas of a checkpoint


@dataclass(frozen=True)
class AtlasRow:
    """One line of the per-pair table."""

    index: int
    scene: str
    image_file: str
    stage: Stage
    overlap_fraction: float
    patch_inlier_ratio: float
    inlier_ratio: float
    fine_matches: int
    correct_matches: int
    ransac_inliers: int
    rmse: float | None
    registered: bool
    mean_variance: float | None  # of the matched image patches; None without an uncertainty layer
    normalised_variance: float | None  # the same after dividing each scale by its median over the split


@dataclass(frozen=True)
class Uncertainty:
    """The paper's uncertainty claim on this checkpoint: do failing matches and pairs carry more variance?"""

    match_auroc: float | None  # wrong coarse match vs its patch's variance (uncertainty_auroc's pooling)
    match_auroc_per_scale: dict[str, float | None]
    coarse_failure_auroc: float | None  # pair failing at the coarse stage vs its normalised mean variance
    mean_variance: dict[str, float | None]  # per class, mean over its pairs of the raw mean variance
    normalised_variance: dict[str, float | None]  # per class, of the normalised mean variance
    match_counts: tuple[int, int] = (0, 0)  # (wrong, correct) coarse matches match_auroc ranks
    pair_counts: tuple[int, int] = (
        0,
        0,
    )  # (failing at the coarse stage, the others) for coarse_failure_auroc


@dataclass(frozen=True)
class CheckpointAtlas:
    checkpoint: str
    label: str
    sha256: str
    step: int
    ablation: str
    counts: dict[str, int]  # per class, over the split (every class present, in pipeline order)
    counts_per_scene: dict[str, dict[str, int]]  # scene -> class -> pairs
    rows: list[AtlasRow]
    uncertainty: Uncertainty | None  # None for a model without an uncertainty layer

    def stages(self) -> dict[int, Stage]:
        """Pair index -> class."""
        return {row.index: row.stage for row in self.rows}


def _zero_counts() -> dict[str, int]:
    return {stage.value: 0 for stage in STAGES}


def _mean_or_none(values: Iterable[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def _scale_medians(pairs: Sequence[PairMeasurement]) -> dict[int, float]:
    """Median variance of the matched patches per scale over the split (their ranges differ by decades)."""
    variance = np.array([v for p in pairs for v in p.match_variances], dtype=np.float64)
    scales = np.array([s for p in pairs if p.match_variances for s in p.match_scales], dtype=np.int64)
    return {int(s): float(np.median(variance[scales == s])) for s in np.unique(scales)}


def build_checkpoint_atlas(
    measured: CheckpointMeasurements, thresholds: AtlasThresholds = AtlasThresholds()
) -> CheckpointAtlas:
    """Classify every pair and gather the counts, the table and the uncertainty figures."""
    from viz.analysis.uncertainty_auroc import pooled_auroc

    pairs = measured.pairs
    has_variance = any(p.match_variances for p in pairs)
    medians = _scale_medians(pairs) if has_variance else {}

    def normalised(pair: PairMeasurement) -> float | None:
        if not pair.match_variances:
            return None
        scale = np.array([medians[s] for s in pair.match_scales])
        return float(np.mean(np.asarray(pair.match_variances) / np.where(scale > 0, scale, 1.0)))

    rows = [
        AtlasRow(
            index=p.index,
            scene=p.scene,
            image_file=p.image_file,
            stage=classify(p, thresholds),
            overlap_fraction=p.overlap_fraction,
            patch_inlier_ratio=p.patch_inlier_ratio,
            inlier_ratio=p.inlier_ratio,
            fine_matches=p.fine_matches,
            correct_matches=p.correct_matches,
            ransac_inliers=p.ransac_inliers,
            rmse=p.rmse,
            registered=p.registered,
            mean_variance=p.mean_variance,
            normalised_variance=normalised(p),
        )
        for p in pairs
    ]
    counts = _zero_counts()
    per_scene: dict[str, dict[str, int]] = {}
    for row in rows:
        counts[row.stage] += 1
        per_scene.setdefault(row.scene, _zero_counts())[row.stage] += 1

    uncertainty = None
    if has_variance:
        with_variance = [p for p in pairs if p.match_variances]
        variance = np.concatenate([p.match_variances for p in with_variance])
        scales = np.concatenate([p.match_scales for p in with_variance]).astype(np.int64)
        wrong = ~np.concatenate([p.match_correct for p in with_variance]).astype(bool)
        match_auroc, per_scale = pooled_auroc(variance, scales, wrong)
        # Pair level: among pairs that reached the coarse stage, does more variance mean a coarse failure?
        judged = [r for r in rows if r.stage != Stage.NO_OVERLAP and r.normalised_variance is not None]
        coarse_failure_auroc, _ = pooled_auroc(
            np.array([r.normalised_variance for r in judged]),
            np.zeros(len(judged), dtype=np.int64),
            np.array([r.stage == Stage.COARSE for r in judged], dtype=bool),
        )
        uncertainty = Uncertainty(
            match_auroc=match_auroc,
            match_auroc_per_scale=per_scale,
            coarse_failure_auroc=coarse_failure_auroc,
            match_counts=(int(wrong.sum()), int((~wrong).sum())),
            pair_counts=(
                sum(r.stage == Stage.COARSE for r in judged),
                sum(r.stage != Stage.COARSE for r in judged),
            ),
            mean_variance={
                s.value: _mean_or_none(r.mean_variance for r in rows if r.stage == s) for s in STAGES
            },
            normalised_variance={
                s.value: _mean_or_none(r.normalised_variance for r in rows if r.stage == s) for s in STAGES
            },
        )
    return CheckpointAtlas(
        checkpoint=measured.checkpoint,
        label=measured.label,
        sha256=measured.sha256,
        step=measured.step,
        ablation=measured.ablation,
        counts=counts,
        counts_per_scene=dict(sorted(per_scene.items())),
        rows=rows,
        uncertainty=uncertainty,
    )


def _uncertainty(values: dict[str, Any]) -> Uncertainty:
    """:class:`Uncertainty` from JSON (its counts come back as lists)."""
    counts = {k: tuple(values[k]) for k in ("match_counts", "pair_counts") if k in values}
    return Uncertainty(**{**values, **counts})


# ----------------------------------------------------------------------------- two checkpoints compared


@dataclass(frozen=True)
class Transition:
    """How the pairs' classes moved from checkpoint ``before`` to ``after``."""

    before: str  # label
    after: str
    matrix: dict[str, dict[str, int]]  # before class -> after class -> pairs
    fixed: list[int]  # pair indices: not registered before, registered after
    broken: list[int]  # registered before, not after
    moved: list[int]  # failing in both, at another stage
    unchanged: int  # pairs in the same class in both

    @property
    def regressed(self) -> int:
        """Of ``moved``, the pairs failing at an earlier stage after than before (fine -> coarse): a
        regression, where a later stage (coarse -> fine) means the pair got further."""
        order = [stage.value for stage in STAGES if stage != Stage.REGISTERED]
        return sum(self.matrix[a][b] for i, a in enumerate(order) for b in order[:i])


def transition(before: CheckpointAtlas, after: CheckpointAtlas) -> Transition:
    """The class-to-class transition matrix of two atlases of the same pairs."""
    first, second = before.stages(), after.stages()
    if first.keys() != second.keys():
        raise ValueError(
            f"the two checkpoints were measured on different pairs ({len(first)} vs {len(second)})"
        )
    matrix = {stage.value: _zero_counts() for stage in STAGES}
    fixed, broken, moved, unchanged = [], [], [], 0
    for index in sorted(first):
        a, b = first[index], second[index]
        matrix[a][b] += 1
        if a == b:
            unchanged += 1
        elif b == Stage.REGISTERED:
            fixed.append(index)
        elif a == Stage.REGISTERED:
            broken.append(index)
        else:
            moved.append(index)
    return Transition(before.label, after.label, matrix, fixed, broken, moved, unchanged)


# ----------------------------------------------------------------------------- the atlas and its JSON


@dataclass(frozen=True)
class Atlas:
    """The failure atlas of one or two checkpoints on one split: what ``--out`` holds."""

    data: str
    split: str
    thresholds: AtlasThresholds
    checkpoints: list[CheckpointAtlas]
    transition: Transition | None = None  # with two checkpoints: first -> second
    version: int = field(default=ATLAS_VERSION)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able: ``{"version", "data", "split", "thresholds", "stages", "checkpoints", "transition"}``;
        each checkpoint has ``counts``, ``counts_per_scene``, ``rows`` and ``uncertainty``."""
        return {
            "version": self.version,
            "data": self.data,
            "split": self.split,
            "stages": [s.value for s in STAGES],
            "thresholds": dataclasses.asdict(self.thresholds),
            "checkpoints": [dataclasses.asdict(c) for c in self.checkpoints],
            "transition": None if self.transition is None else dataclasses.asdict(self.transition),
        }

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Atlas:
        if values.get("version") != ATLAS_VERSION:
            raise ValueError(f"atlas version {values.get('version')!r}, this code reads {ATLAS_VERSION}")
        checkpoints = []
        for c in values["checkpoints"]:
            rows = [AtlasRow(**{**r, "stage": Stage(r["stage"])}) for r in c["rows"]]
            u = c["uncertainty"]
            checkpoints.append(
                CheckpointAtlas(**{**c, "rows": rows, "uncertainty": None if u is None else _uncertainty(u)})
            )
        t = values.get("transition")
        return cls(
            data=values["data"],
            split=values["split"],
            thresholds=AtlasThresholds(**values["thresholds"]),
            checkpoints=checkpoints,
            transition=None if t is None else Transition(**t),
        )

    def write(self, path: str | Path) -> Path:
        from b23d.fileio import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def read(cls, path: str | Path) -> Atlas:
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text(encoding="utf-8")))
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path}: not an atlas file ({error})") from None


def build_atlas(
    checkpoints: Sequence[str | Path],
    data: str | Path,
    split: str = "test",
    thresholds: AtlasThresholds = AtlasThresholds(),
    *,
    cache: MeasurementCache | None = None,
    device: str = "cpu",
    limit: int | None = None,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    on_pair: Callable[[int, int], None] | None = None,
    on_measured: Callable[[CheckpointMeasurements], None] | None = None,
) -> Atlas:
    """The atlas of one or two checkpoints (two: with the transition from the first to the second).

    ``on_pair(done, count)`` follows each checkpoint's pairs, ``on_measured`` gets each checkpoint's
    measurements once they are complete."""
    if not 1 <= len(checkpoints) <= 2:
        raise ValueError(f"--checkpoint: give one or two checkpoints, got {len(checkpoints)}")
    atlases = []
    for path in checkpoints:
        measured = measure_checkpoint(
            path,
            data,
            split,
            cache=cache,
            device=device,
            limit=limit,
            overrides=overrides,
            progress=progress,
            on_pair=on_pair,
        )
        if on_measured is not None:
            on_measured(measured)
        atlases.append(build_checkpoint_atlas(measured, thresholds))
    return Atlas(
        data=str(data),
        split=split,
        thresholds=thresholds,
        checkpoints=atlases,
        transition=transition(*atlases) if len(atlases) == 2 else None,
    )


# ----------------------------------------------------------------------------- text report


def _cell(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def format_atlas(atlas: Atlas) -> str:
    """The printed summary: per checkpoint the class counts per scene and the variance per class, then
    the transition matrix."""
    names = [s.value for s in STAGES]
    width = max(len(n) for n in names) + 2
    lines = []
    for c in atlas.checkpoints:
        scenes = list(c.counts_per_scene)
        columns = [*scenes, "all"]
        col = max(8, *(len(s) + 2 for s in columns))
        lines += ["", f"{c.label} ({c.ablation}) on {atlas.split}: {sum(c.counts.values())} pairs"]
        lines.append(f"{'class':<{width}}" + "".join(f"{s:>{col}}" for s in columns))
        for name in names:
            values = [c.counts_per_scene[s][name] for s in scenes] + [c.counts[name]]
            lines.append(f"{name:<{width}}" + "".join(f"{v:>{col}}" for v in values))
        u = c.uncertainty
        if u is None:
            lines.append("no uncertainty layer: no variance figures")
            continue
        lines.append(
            "mean patch variance per class (raw / normalised per scale): "
            + ", ".join(f"{n} {_cell(u.mean_variance[n])} / {_cell(u.normalised_variance[n])}" for n in names)
        )
        lines.append(
            f"AUROC of variance: wrong coarse match {_cell(u.match_auroc)}, "
            f"pair failing at the coarse stage {_cell(u.coarse_failure_auroc)}"
        )
    t = atlas.transition
    if t is not None:
        lines += ["", f"transition {t.before} -> {t.after} (rows: before, columns: after)"]
        lines.append(f"{'':<{width}}" + "".join(f"{n:>{width}}" for n in names))
        for name in names:
            lines.append(f"{name:<{width}}" + "".join(f"{t.matrix[name][m]:>{width}}" for m in names))
        lines.append(
            f"fixed {len(t.fixed)}, broken {len(t.broken)}, regressed {t.regressed} (failing at an earlier "
            f"stage), got further {len(t.moved) - t.regressed} (failing at a later stage), "
            f"unchanged {t.unchanged}"
        )
    return "\n".join(lines[1:])


__all__ = [
    "STAGES",
    "STEPPER_STAGE",
    "Atlas",
    "AtlasRow",
    "AtlasThresholds",
    "CheckpointAtlas",
    "Stage",
    "Transition",
    "Uncertainty",
    "build_atlas",
    "build_checkpoint_atlas",
    "classify",
    "format_atlas",
    "transition",
]
