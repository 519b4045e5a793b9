"""``b23d compare``: two runs' evaluations at the same checkpoints, with a paired significance test.

    b23d compare --a results/eval-full-step-*.json --b results/eval-BL-step-*.json [--json OUT]

Registration recall moves by several points between checkpoints 500 steps apart, so one checkpoint per
run says little about which ablation is better. This pairs the ``b23d eval --json`` files of run A and run
B by training step (the step in each file's checkpoint name; both runs must have the same steps), checks
that they scored the same pairs, and reports for RR, IR and PIR:

- the macro mean of each run at each step, and at how many steps A >= B;
- a one-sided paired Wilcoxon signed-rank test of "A > B" over the test pairs, each pair's value being its
  mean over the steps (RR: the share of the steps at which the pair registered). Pairs are the unit,
  which counts pairs of one room as independent draws: a small p says the difference is consistent
  across these pairs, not that it holds for new rooms (the benchmark has 4 test rooms).
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

# metric name -> (the per-pair field of b23d eval --json, the key of its "mean")
METRICS: dict[str, tuple[str, str]] = {
    "RR": ("registered", "RR"),
    "IR": ("inlier_ratio", "IR"),
    "PIR": ("patch_inlier_ratio", "PIR"),
}
_STEP = re.compile(r"step-(\d+)")


@dataclass(frozen=True)
class MetricComparison:
    metric: str
    steps: list[int]
    mean_a: list[float | None]  # macro mean of A at each step (fraction, None: undefined)
    mean_b: list[float | None]
    steps_a_at_least_b: int  # steps at which A's macro mean >= B's (both defined)
    pairs: int  # pairs with the metric defined in every file of both runs
    nonzero: int  # of which the per-pair mean differs between the runs
    mean_difference: float | None  # mean over those pairs of (A - B), per-pair means over the steps
    p_greater: float | None  # Wilcoxon signed-rank, H1: A > B; None when no pair differs


@dataclass(frozen=True)
class RunComparison:
    name_a: str
    name_b: str
    split: str
    metrics: list[MetricComparison]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _load(path: Path) -> tuple[int, dict[str, Any]]:
    """(training step, eval JSON) of one file; ValueError naming the file when it is not one."""
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
        checkpoint, pairs, mean = str(result["checkpoint"]), result["pairs"], result["mean"]
        if not isinstance(pairs, list) or not isinstance(mean, dict):
            raise TypeError("'pairs' must be a list and 'mean' an object")
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error.strerror or error})") from None
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a b23d eval --json file ({error})") from None
    match = _STEP.search(Path(checkpoint).name)
    if match is None:
        raise ValueError(f"{path}: its checkpoint {checkpoint!r} names no training step (step-NNNNNNN)")
    return int(match.group(1)), result


def _by_step(paths: list[Path], option: str) -> dict[int, dict[str, Any]]:
    runs: dict[int, dict[str, Any]] = {}
    for path in paths:
        step, result = _load(path)
        if step in runs:
            raise ValueError(f"{option}: two files of step {step} ({path} is the second)")
        runs[step] = result
    return runs


def _value(pair: dict[str, Any], field: str) -> float | None:
    value = pair.get(field)
    if value is None or isinstance(value, str):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _nan_if_none(value: float | None) -> float:
    return np.nan if value is None else value


def _wilcoxon_greater(differences: np.ndarray) -> float | None:
    from scipy.stats import wilcoxon

    nonzero = differences[differences != 0]
    if len(nonzero) == 0:
        return None
    return float(wilcoxon(nonzero, alternative="greater").pvalue)


def compare_runs(
    files_a: list[Path], files_b: list[Path], name_a: str = "A", name_b: str = "B"
) -> RunComparison:
    """Compare the eval JSONs of two runs, paired by step (see the module docstring)."""
    if not files_a or not files_b:
        raise ValueError("--a and --b each need at least one eval JSON")
    runs_a, runs_b = _by_step(files_a, "--a"), _by_step(files_b, "--b")
    if sorted(runs_a) != sorted(runs_b):
        raise ValueError(
            f"--a has steps {sorted(runs_a)} and --b {sorted(runs_b)}: compare the same steps of both runs"
        )
    steps = sorted(runs_a)
    reference = runs_a[steps[0]]
    scenes = [pair.get("scene") for pair in reference["pairs"]]
    for option, runs in (("--a", runs_a), ("--b", runs_b)):
        for step in steps:
            result = runs[step]
            if (
                result.get("split") != reference.get("split")
                or [p.get("scene") for p in result["pairs"]] != scenes
            ):
                raise ValueError(
                    f"{option}: step {step} scored other pairs ({result.get('split')!r}, "
                    f"{len(result['pairs'])} pairs) than --a step {steps[0]} ({reference.get('split')!r}, "
                    f"{len(scenes)} pairs)"
                )

    comparisons = []
    for metric, (field, mean_key) in METRICS.items():
        mean_a = [_value(runs_a[s]["mean"], mean_key) for s in steps]
        mean_b = [_value(runs_b[s]["mean"], mean_key) for s in steps]
        at_least = sum(a >= b for a, b in zip(mean_a, mean_b, strict=True) if a is not None and b is not None)
        # (runs, steps, pairs) per-pair values, NaN where undefined.
        values = np.array(
            [
                [
                    [_value(p, field) if _value(p, field) is not None else np.nan for p in runs[s]["pairs"]]
                    for s in steps
                ]
                for runs in (runs_a, runs_b)
            ],
            dtype=np.float64,
        )
        defined = np.isfinite(values).all(axis=(0, 1))  # (pairs,)
        per_pair = values[:, :, defined].mean(axis=1)  # (2, pairs)
        differences = per_pair[0] - per_pair[1]
        nonzero = int((differences != 0).sum())
        comparisons.append(
            MetricComparison(
                metric=metric,
                steps=steps,
                mean_a=mean_a,
                mean_b=mean_b,
                steps_a_at_least_b=int(at_least),
                pairs=int(defined.sum()),
                nonzero=nonzero,
                mean_difference=float(differences.mean()) if len(differences) else None,
                p_greater=_wilcoxon_greater(differences),
            )
        )
    return RunComparison(name_a, name_b, str(reference.get("split")), comparisons)


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def format_comparison(result: RunComparison) -> str:
    a, b = result.name_a, result.name_b
    lines = []
    for m in result.metrics:
        lines.append(f"{m.metric} (%) at steps {', '.join(map(str, m.steps))} ({result.split} split):")
        lines.append(f"  {a:>10s}: " + "  ".join(f"{_percent(v):>5s}" for v in m.mean_a))
        lines.append(f"  {b:>10s}: " + "  ".join(f"{_percent(v):>5s}" for v in m.mean_b))
        p = "n/a (no pair differs)" if m.p_greater is None else f"{m.p_greater:.3g}"
        lines.append(
            f"  {a} >= {b} at {m.steps_a_at_least_b} of {len(m.steps)} steps; per pair (mean over the steps) "
            f"{a} - {b} = {_percent(m.mean_difference)} points over {m.pairs} pairs ({m.nonzero} differ), "
            f"one-sided Wilcoxon p = {p}"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--a", required=True, nargs="+", type=Path, metavar="EVAL.json", help="run A's evals")
    parser.add_argument("--b", required=True, nargs="+", type=Path, metavar="EVAL.json", help="run B's evals")
    parser.add_argument("--names", nargs=2, default=None, metavar=("A", "B"), help="labels (default: A B)")
    parser.add_argument(
        "--json", type=Path, default=None, metavar="OUT", help="also write the result as JSON"
    )


def main(args: argparse.Namespace) -> int:
    from b23d.fileio import atomic_write_text

    name_a, name_b = args.names or ("A", "B")
    result = compare_runs(list(args.a), list(args.b), name_a, name_b)
    print(format_comparison(result))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(result.to_dict(), indent=2))
    return 0


__all__ = ["METRICS", "MetricComparison", "RunComparison", "compare_runs", "format_comparison"]
