"""``python -m viz gap``: the modality gap of checkpoints (:mod:`viz.analysis.gap`) as a Rerun recording
(:mod:`viz.rerun.gap`), and optionally as JSON.

``python -m viz gap --checkpoints CK... --data DIR [--pairs N] [--out FILE.rrd] [--json OUT]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

from viz.analysis.gap import GapSettings, analyse, default_cache_dir, write_json
from viz.rerun.gap import record_gap


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from b23d.options import add_device_argument

    parser.add_argument("--checkpoints", nargs="+", type=Path, required=True, metavar="CK")
    parser.add_argument("--data", type=Path, required=True, help="prepared data root (metadata/, data/)")
    parser.add_argument("--split", default="test")
    parser.add_argument(
        "--pairs", type=int, default=GapSettings.pairs, help="pairs whose features are pooled"
    )
    parser.add_argument("--max-per-modality", type=int, default=GapSettings.max_per_modality)
    parser.add_argument("--perplexity", type=float, default=GapSettings.perplexity)
    parser.add_argument("--seed", type=int, default=GapSettings.seed)
    parser.add_argument("--out", type=Path, default=Path("modality_gap.rrd"), help="the Rerun recording")
    parser.add_argument("--json", type=Path, default=None, help="also write the MMD per checkpoint here")
    parser.add_argument(
        "--cache", type=Path, default=None, help=f"cache folder (default {default_cache_dir()})"
    )
    parser.add_argument("--no-cache", action="store_true")
    add_device_argument(parser)


def main(args: argparse.Namespace) -> int:
    from b23d.device import pick_device
    from b23d.options import from_args

    settings = from_args(GapSettings, args)
    cache_dir = None if args.no_cache else (args.cache or default_cache_dir())
    results = analyse(
        args.checkpoints, args.data, settings, cache_dir=cache_dir, device=pick_device(args.device)
    )
    record_gap(results, args.out)
    if args.json is not None:
        write_json(results, settings, args.json)
    for result in results:
        print(f"{result.label}: MMD {result.mmd:.4f}{' (cached)' if result.cached else ''}")
    print(f"wrote {args.out}" + (f" and {args.json}" if args.json else ""))
    return 0
