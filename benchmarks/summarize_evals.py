"""Mean and spread of ``b23d eval --json`` results over several checkpoints of one run.

    .venv/bin/python benchmarks/summarize_evals.py runs/synth-bench/results/same-step-full-step-*.json

Registration recall moves by several points between checkpoints 500 steps apart, so comparing two runs
on one checkpoint each says little; this prints each file's macro means and their mean +- sample
standard deviation (IR, FMR, RR, PIR in %).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

METRICS = ("IR", "FMR", "RR", "PIR")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", type=Path, nargs="+", metavar="EVAL.json")
    args = parser.parse_args(argv)
    rows = []
    for path in args.files:
        try:
            result = json.loads(path.read_text(encoding="utf-8"))
            rows.append(
                (Path(result["checkpoint"]).name, {k: 100 * float(result["mean"][k]) for k in METRICS})
            )
        except (OSError, ValueError, KeyError, TypeError) as error:
            parser.error(f"{path}: not a b23d eval JSON ({error})")
    print(f"{'checkpoint':28s}" + "".join(f"{k:>8s}" for k in METRICS))
    for name, means in rows:
        print(f"{name:28s}" + "".join(f"{means[k]:8.1f}" for k in METRICS))
    if len(rows) > 1:
        summary = {
            k: (statistics.mean(m[k] for _, m in rows), statistics.stdev(m[k] for _, m in rows))
            for k in METRICS
        }
        print(
            f"mean +- sd of {len(rows)}: "
            + "  ".join(f"{k} {a:.1f} +- {b:.1f}" for k, (a, b) in summary.items())
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
