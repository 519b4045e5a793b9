"""The paper's claim on the uncertainty layer, measured: do wrongly matched image patches get higher variance?

    python -m viz.uncertainty_auroc --checkpoint CK --data DIR [--split test] [--pairs N] [--json OUT]

For every coarse match of every pair (eval mode, the variance is the model's, its correctness the ground
truth's: the patches overlap), the matched image patch's variance (channel mean, on its own scale's map)
scores how likely the match is wrong. The AUROC of that score against the ground truth is 0.5 for a
variance that says nothing and 1.0 when every wrong match has a higher variance than every correct one.
Scales are pooled after normalising each scale's variances by their median over the split, since the
three layers' variances live on different ranges. The command line is :mod:`viz.cli.uncertainty_auroc`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viz.trace.stages import PER_LEVEL_VARIANCE


@dataclass
class AurocResult:
    checkpoint: str
    split: str
    pairs: int
    matches: int
    wrong: int
    auroc: float | None  # pooled over scales; None when all matches are right or all wrong
    auroc_per_scale: dict[str, float | None]
    mean_variance_correct: float | None
    mean_variance_wrong: float | None


def _auroc(score: np.ndarray, positive: np.ndarray) -> float | None:
    from sklearn.metrics import roc_auc_score

    if positive.all() or not positive.any():
        return None
    return float(roc_auc_score(positive, score))


def pooled_auroc(
    variance: np.ndarray, scale: np.ndarray, wrong: np.ndarray
) -> tuple[float | None, dict[str, float | None]]:
    """AUROC of (K,) variances against (K,) bool ``wrong``, pooled over the (K,) scales after dividing each
    scale's variances by their median, and per scale."""
    normalised = variance.astype(np.float64)
    per_scale = {}
    for s in np.unique(scale):
        at = scale == s
        normalised[at] = variance[at] / np.median(variance[at])
        per_scale[str(int(s))] = _auroc(variance[at], wrong[at])
    return _auroc(normalised, wrong), per_scale


def match_variances(trace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K,) variance of each coarse match's image patch, (K,) its scale, (K,) bool wrong."""
    layout, coarse = trace.layout, trace.output.coarse
    variance = np.full(len(coarse.image_indices), np.nan)
    for scale in range(layout.num_scales):
        maps = trace.patch_variance(scale)  # None: no layer, or one variance per level
        if maps is None:
            continue
        at = coarse.scales == scale
        variance[at] = maps.ravel()[coarse.image_indices[at] - layout.offsets[scale]]
    return variance, coarse.scales, ~trace.truth.coarse_correct


def measure(
    checkpoint: str | Path, data: str | Path, split: str = "test", pairs: int | None = None
) -> AurocResult:
    import torch

    from b23d.checkpoint import model_from_checkpoint
    from b23d.data import PairDataset
    from viz.trace.probe import Probe

    model, ckpt = model_from_checkpoint(checkpoint)
    if not ckpt.config.uhmm.use_uncertainty:
        raise ValueError(f"{checkpoint}: ablation {ckpt.config.ablation} has no uncertainty layer")
    if ckpt.config.variant == "released":
        raise ValueError(f"{checkpoint}: {PER_LEVEL_VARIANCE}: no per-patch variance to rank matches by")
    dataset = PairDataset(
        data, split, image_size=ckpt.config.image_size, max_points=ckpt.config.point_backbone.max_points
    )
    count = len(dataset) if pairs is None else min(pairs, len(dataset))
    variances, scales, wrong = [], [], []
    with torch.no_grad(), Probe(model) as probe:
        for index in range(count):
            probe.run(dataset[index])
            v, s, w = match_variances(probe.trace(checkpoint=str(checkpoint), step=ckpt.step))
            variances.append(v)
            scales.append(s)
            wrong.append(w)
    variance, scale, is_wrong = (np.concatenate(x) for x in (variances, scales, wrong))
    keep = np.isfinite(variance)
    variance, scale, is_wrong = variance[keep], scale[keep], is_wrong[keep]
    pooled, per_scale = pooled_auroc(variance, scale, is_wrong)
    return AurocResult(
        checkpoint=str(checkpoint),
        split=split,
        pairs=count,
        matches=int(len(variance)),
        wrong=int(is_wrong.sum()),
        auroc=pooled,
        auroc_per_scale=per_scale,
        mean_variance_correct=float(variance[~is_wrong].mean()) if (~is_wrong).any() else None,
        mean_variance_wrong=float(variance[is_wrong].mean()) if is_wrong.any() else None,
    )


__all__ = ["AurocResult", "match_variances", "measure", "pooled_auroc"]
