"""Measuring one checkpoint on a split for the failure atlas (:mod:`viz.analysis.atlas`): per-pair figures,
cached.

Each pair's measurement is thresholds-free (:func:`viz.analysis.atlas.classify` draws the class from it) and
is cached as JSON under a content hash of everything it depends on.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from b23d.config import ModelConfig
    from b23d.data.sample import PairSample
    from b23d.model.outputs import B23DOutput
    from viz.trace.correctness import MatchCorrectness

ATLAS_VERSION = 1  # of the per-pair cache files and the JSON; bump when a measurement changes


# ----------------------------------------------------------------------------- measurement of one pair


@dataclass(frozen=True)
class PairMeasurement:
    """Everything the atlas needs of one pair under one checkpoint; no threshold applied (cached)."""

    index: int  # position in the split's metadata
    scene: str
    image_file: str
    overlap_patches: int  # finest-grid image patches with a ground-truth partner patch (overlap > 0)
    grid_patches: int  # finest-grid image patches in all
    patch_inlier_ratio: float  # PIR of the coarse matches (0 without matches)
    inlier_ratio: float  # IR of the fine matches (0 without matches)
    fine_matches: int
    correct_matches: int  # fine matches that are IR inliers
    ransac_inliers: int  # PnP + RANSAC inliers of the final pose (0 when it failed)
    pose_success: bool
    registered: bool  # RMSE < 0.1 m
    rmse: float | None  # metres; None without a pose
    rre: float | None  # degrees; None without a pose
    rte: float | None  # metres; None without a pose
    match_variances: tuple[float, ...] = ()  # (K,) variance of each coarse match's image patch; empty: none
    match_scales: tuple[int, ...] = ()  # (K,) scale of each coarse match's image patch
    match_correct: tuple[bool, ...] = ()  # (K,) the coarse match is a ground-truth patch pair

    @property
    def overlap_fraction(self) -> float:
        return self.overlap_patches / self.grid_patches if self.grid_patches else 0.0

    @property
    def mean_variance(self) -> float | None:
        """Mean variance of the matched image patches (channel mean, each on its own scale's map)."""
        return float(np.mean(self.match_variances)) if self.match_variances else None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PairMeasurement:
        """The measurement a :meth:`to_dict` gave; ValueError for anything else (a cache entry edited
        by hand, or of another layout), so that a bad entry is a cache miss and never a traceback."""
        if not isinstance(values, dict):
            raise ValueError("not a mapping")
        values = dict(values)
        for name, kind in _FIELD_KINDS.items():
            value = values.get(name)
            optional = kind.endswith("?")
            if optional and value is None:
                continue
            kind = kind.rstrip("?")
            ok = {
                "int": isinstance(value, int) and not isinstance(value, bool) and value >= 0,
                "bool": isinstance(value, bool),
                "str": isinstance(value, str),
                "real": isinstance(value, int | float)
                and not isinstance(value, bool)
                and math.isfinite(value),
            }[kind]
            if not ok:
                raise ValueError(f"field {name!r}: {value!r} is not a {kind}")
        values["match_variances"] = tuple(float(v) for v in values.get("match_variances", ()))
        values["match_scales"] = tuple(int(v) for v in values.get("match_scales", ()))
        values["match_correct"] = tuple(bool(v) for v in values.get("match_correct", ()))
        lengths = {len(values[n]) for n in ("match_variances", "match_scales", "match_correct")}
        if len(lengths) != 1:
            raise ValueError("the per-match lists differ in length")
        return cls(**values)


# The scalar fields of PairMeasurement and what a cached value must be ("?": or None).
_FIELD_KINDS = {
    "index": "int", "scene": "str", "image_file": "str", "overlap_patches": "int", "grid_patches": "int",
    "patch_inlier_ratio": "real", "inlier_ratio": "real", "fine_matches": "int", "correct_matches": "int",
    "ransac_inliers": "int", "pose_success": "bool", "registered": "bool", "rmse": "real?", "rre": "real?",
    "rte": "real?",
}  # fmt: skip


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def match_variances(output: B23DOutput) -> tuple[np.ndarray, np.ndarray] | None:
    """(K,) variance of each coarse match's image patch on its scale's map and (K,) that scale, or None
    when a matched scale has no per-patch variance: no uncertainty layer (the BL and M1 ablations have
    none at all), or one variance for the whole level (variant "released")."""
    coarse, layout = output.coarse, output.layout
    scales = coarse.scales.cpu().numpy()
    tokens = coarse.image_indices.cpu().numpy()
    variance = np.full(len(tokens), np.nan)
    for scale, maps in enumerate(output.variance_maps):
        at = scales == scale
        if maps is not None and maps.numel() == 1 and tuple(layout.grid_shapes[scale]) != (1, 1):
            maps = None  # one value for the level: nothing to tell its patches apart
        if maps is None:
            if at.any():
                return None
            continue
        variance[at] = maps.detach().cpu().numpy().ravel()[tokens[at] - layout.offsets[scale]]
    return variance, scales


def measure_pair(
    sample: PairSample, output: B23DOutput, config: ModelConfig, judged: MatchCorrectness | None = None
) -> PairMeasurement:
    """The atlas's measurement of one pair from the model's ``output`` and the sample's ground truth;
    ``judged``: :func:`viz.trace.correctness.evaluate_matches` of them, when the caller has it already."""
    from viz.trace.correctness import evaluate_matches

    judged = judged or evaluate_matches(sample, output, config)
    metrics = judged.metrics
    layout = output.layout
    targets = judged.patch_targets
    finest = targets.image_indices[targets.overlaps > 0].cpu().numpy()
    finest = finest[finest < layout.offsets[1]]
    estimate = output.pose_estimate
    variances = match_variances(output)
    return PairMeasurement(
        index=int(sample.index),
        scene=str(sample.scene_name),
        image_file=str(sample.image_file),
        overlap_patches=int(len(np.unique(finest))),
        grid_patches=int(layout.offsets[1]),
        patch_inlier_ratio=float(metrics.patch_inlier_ratio or 0.0),
        inlier_ratio=float(metrics.inlier_ratio),
        fine_matches=int(metrics.num_correspondences),
        correct_matches=int(judged.fine_correct.sum()),
        ransac_inliers=0 if estimate is None or not estimate.success else int(estimate.num_inliers),
        pose_success=bool(metrics.pose_success),
        registered=bool(metrics.registered),
        rmse=_finite_or_none(metrics.rmse),
        rre=_finite_or_none(metrics.rre),
        rte=_finite_or_none(metrics.rte),
        match_variances=() if variances is None else tuple(float(v) for v in variances[0]),
        match_scales=tuple(int(s) for s in output.coarse.scales.cpu().numpy()),
        match_correct=tuple(bool(c) for c in judged.coarse_correct),
    )


# ----------------------------------------------------------------------------- the per-pair cache


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/b23d/atlas`` (``~/.cache/b23d/atlas``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "b23d" / "atlas"


def run_key(checkpoint_sha256: str, data: Path, split: str, metadata_sha256: str, overrides: dict) -> str:
    """Content hash of everything a checkpoint's measurements on a split depend on."""
    fields = {
        "version": ATLAS_VERSION,
        "checkpoint": checkpoint_sha256,
        "overrides": overrides,
        "metadata": metadata_sha256,
        "data": str(Path(data).resolve()),
        "split": split,
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()


class MeasurementCache:
    """Per-pair measurements as JSON under ``<folder>/<run key>/<index>.json``, written atomically; an
    unreadable file, or one of another version, is a miss."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def path(self, key: str, index: int) -> Path:
        return self.folder / key[:32] / f"{index:05d}.json"

    def load(self, key: str, index: int) -> PairMeasurement | None:
        path = self.path(key, index)
        try:
            payload = json.loads(path.read_text(encoding="utf-8"))
            if payload.get("version") != ATLAS_VERSION or payload.get("key") != key:
                return None
            pair = PairMeasurement.from_dict(payload["pair"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
        return pair if pair.index == index else None  # an entry copied into another pair's slot: a miss

    def save(self, key: str, pair: PairMeasurement) -> Path:
        from b23d.fileio import atomic_write_text

        payload = {"version": ATLAS_VERSION, "key": key, "pair": pair.to_dict()}
        path = self.path(key, pair.index)
        if path.is_dir():  # something else stands in the entry's place: measure, but do not cache
            return path
        return atomic_write_text(path, json.dumps(payload))


# ----------------------------------------------------------------------------- one checkpoint on a split


@dataclass
class CheckpointMeasurements:
    """A checkpoint's measurements on every pair of a split, in split order."""

    checkpoint: str
    label: str  # "<run> step N"
    sha256: str
    step: int
    ablation: str
    pairs: list[PairMeasurement]
    computed: int = 0  # pairs the model ran on in this call (the rest came from the cache)


def measure_checkpoint(
    checkpoint: str | Path,
    data: str | Path,
    split: str = "test",
    *,
    cache: MeasurementCache | None = None,
    device: str = "cpu",
    limit: int | None = None,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    on_pair: Callable[[int, int], None] | None = None,
) -> CheckpointMeasurements:
    """Measure every pair of ``split`` (the first ``limit``) under ``checkpoint``; cached pairs are read
    back, and the model is loaded only when a pair is missing. ``on_pair(done, count)`` follows the
    progress (for a background job; ``progress`` is the terminal's bar)."""
    from tqdm import tqdm

    from b23d.checkpoint import file_digest, load_checkpoint
    from b23d.data import PairDataset
    from b23d.device import pick_device
    from viz.trace.checkpoints import checkpoint_label

    checkpoint = Path(checkpoint)
    overrides = dict(overrides or {})
    header = load_checkpoint(checkpoint)  # config and step; the model is built only for a cache miss
    config = header.config
    dataset = PairDataset(
        data, split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    if len(dataset) == 0:
        raise ValueError(f"--data: {data}: split {split!r} has no pairs")
    digest = file_digest(checkpoint)
    key = run_key(digest, Path(data), split, file_digest(dataset.metadata_file), overrides)
    count = len(dataset) if limit is None else min(limit, len(dataset))
    model = None
    pairs: list[PairMeasurement] = []
    computed = 0
    label = checkpoint_label(checkpoint, header.step)
    for index in tqdm(range(count), desc=f"atlas {label}", disable=not progress, dynamic_ncols=True):
        pair = cache.load(key, index) if cache is not None else None
        if pair is None:
            if model is None:
                from b23d.checkpoint import model_from_checkpoint

                model, loaded = model_from_checkpoint(checkpoint, pick_device(device), overrides)
                config = loaded.config
            sample = dataset[index]
            output = model.predict(sample.to(next(model.parameters()).device))
            pair = measure_pair(sample, output.cpu(), config)
            computed += 1
            if cache is not None:
                cache.save(key, pair)
        pairs.append(pair)
        if on_pair is not None:
            on_pair(len(pairs), count)
    return CheckpointMeasurements(
        checkpoint=str(checkpoint),
        label=label,
        sha256=digest,
        step=header.step,
        ablation=config.ablation,
        pairs=pairs,
        computed=computed,
    )
