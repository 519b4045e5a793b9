"""What a pair needs at each stage before it registers: the data behind the atlas's default thresholds.

    python benchmarks/atlas_thresholds.py --data runs/bench/prepared --checkpoint assets/*.safetensors

For each checkpoint (measured through :func:`viz.analysis.atlas_measure.measure_checkpoint`, so the atlas's
cache is shared), and pooled over all of them, each stage's figure against what passing that stage must allow,
the next stage's success under the default thresholds: share of finest patches with a ground-truth
partner against PIR >= its threshold, PIR against IR >= its threshold, IR and the correct fine matches
against registration. Printed: the figure's distribution where the next stage passed and where it did
not, and per bin of the figure how many pairs passed the next stage. A threshold is justified where
(almost) nothing below it passes. Then the class counts under the default thresholds.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np

from viz.analysis.atlas import STAGES, AtlasThresholds, build_checkpoint_atlas
from viz.analysis.atlas_measure import MeasurementCache, default_cache_dir, measure_checkpoint

# (figure, what passing it must allow: the next stage's success, bin edges)
FIGURES: dict[str, tuple[Callable, Callable, tuple[float, ...]]] = {
    "overlap fraction": (
        lambda p: p.overlap_fraction,
        lambda p, t: p.patch_inlier_ratio >= t.min_patch_inlier_ratio,
        (0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.01),
    ),
    "PIR": (
        lambda p: p.patch_inlier_ratio,
        lambda p, t: p.inlier_ratio >= t.min_inlier_ratio,
        (0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.01),
    ),
    "IR": (
        lambda p: p.inlier_ratio,
        lambda p, t: p.registered,
        (0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 1.01),
    ),
    "correct matches": (
        lambda p: p.correct_matches,
        lambda p, t: p.registered,
        (0, 4, 6, 8, 10, 15, 20, 30, 50, 10**6),
    ),
}
NEXT = {
    "overlap fraction": "PIR >= threshold",
    "PIR": "IR >= threshold",
    "IR": "registered",
    "correct matches": "registered",
}


def describe(name: str, pairs: list, thresholds: AtlasThresholds) -> None:
    value_of, passes, edges = FIGURES[name]
    values = np.array([value_of(p) for p in pairs], dtype=np.float64)
    ok = np.array([passes(p, thresholds) for p in pairs], dtype=bool)
    print(f"  {name} (next: {NEXT[name]}):")
    for label, keep in ((NEXT[name], ok), ("not", ~ok)):
        if keep.any():
            v = values[keep]
            print(
                f"    {label:<17} n={keep.sum():<4} min {v.min():.3g}  p5 {np.percentile(v, 5):.3g}  "
                f"median {np.median(v):.3g}  max {v.max():.3g}"
            )
    cells = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        at = (values >= lo) & (values < hi)
        if at.any():
            cells.append(f"[{lo:g}, {hi:g}) {ok[at].sum()}/{at.sum()}")
    print("    next passes / pairs per bin: " + ", ".join(cells))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--override", action="append", default=[], metavar="SECTION__FIELD=VALUE")
    args = parser.parse_args()
    from b23d.config import parse_overrides

    cache = MeasurementCache(args.cache or default_cache_dir())
    everything = []
    thresholds = AtlasThresholds()
    atlases = []
    for path in args.checkpoint:
        measured = measure_checkpoint(
            path, args.data, args.split, cache=cache, overrides=parse_overrides(args.override), progress=False
        )
        pairs = measured.pairs
        everything += pairs
        print(f"{measured.label}: {sum(p.registered for p in pairs)} of {len(pairs)} registered")
        for name in FIGURES:
            describe(name, pairs, thresholds)
        atlases.append(build_checkpoint_atlas(measured, thresholds))
    print(f"pooled over {len(args.checkpoint)} checkpoints:")
    for name in FIGURES:
        describe(name, everything, thresholds)
    print(f"classes under the defaults {thresholds}:")
    for atlas in atlases:
        print(f"  {atlas.label:<22}" + "  ".join(f"{s.value} {atlas.counts[s.value]}" for s in STAGES))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
