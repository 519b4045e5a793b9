"""``python -m viz.uncertainty_auroc``: the AUROC of the patch variance against wrong coarse matches
(:mod:`viz.analysis.uncertainty_auroc`), printed as JSON.

    python -m viz.uncertainty_auroc --checkpoint CK --data DIR [--split test] [--pairs N] [--json OUT]

The command keeps the name it had before the viz packages: :mod:`viz.uncertainty_auroc` runs this
module's :func:`main`.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from viz.analysis import uncertainty_auroc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m viz.uncertainty_auroc", description=uncertainty_auroc.__doc__.splitlines()[0]
    )
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--pairs", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    result = uncertainty_auroc.measure(args.checkpoint, args.data, args.split, args.pairs)
    print(json.dumps(asdict(result), indent=2))
    if args.json is not None:
        from b23d.fileio import atomic_write_text

        atomic_write_text(args.json, json.dumps(asdict(result), indent=2) + "\n")
    return 0
