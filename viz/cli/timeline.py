"""``python -m viz timeline``: every checkpoint of one or more training runs measured on the same pairs
(:mod:`viz.analysis.timeline`), as a table and as JSON for the app's Run tab.

``python -m viz timeline --run RUN_DIR [--run RUN_DIR ...] --data ROOT [--split val] [--pairs N]
[--cache DIR] --out timeline.json``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from viz.analysis.timeline import (
    TimelineCache,
    TimelineSettings,
    default_cache_dir,
    format_table,
    measure_run,
    run_checkpoints,
    write_json,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from b23d.options import add_device_argument

    parser.add_argument(
        "--run", action="append", type=Path, required=True, metavar="RUN_DIR",
        help="a b23d train --out folder (repeat for several, e.g. full and BL)",
    )  # fmt: skip
    parser.add_argument("--data", type=Path, required=True, help="prepared data root (metadata/, data/)")
    parser.add_argument("--split", default=TimelineSettings.split)
    parser.add_argument(
        "--pairs", type=int, default=TimelineSettings.pairs, help="pairs spread over the split, every row"
    )
    parser.add_argument("--max-per-modality", type=int, default=TimelineSettings.max_per_modality)
    parser.add_argument("--seed", type=int, default=TimelineSettings.seed)
    parser.add_argument(
        "--cache", type=Path, default=None, help=f"row cache folder (default {default_cache_dir()})"
    )
    parser.add_argument("--no-cache", action="store_true", help="measure every checkpoint again")
    parser.add_argument("--out", type=Path, required=True, help="the timeline JSON")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    add_device_argument(parser)


def main(args: argparse.Namespace) -> int:
    import torch

    from b23d.data.dataset import metadata_path
    from b23d.device import pick_device
    from b23d.options import from_args

    settings = from_args(TimelineSettings, args)
    if not metadata_path(args.data, settings.split).is_file():
        raise ValueError(f"--data {args.data}: no metadata for split {settings.split!r}")
    for run in args.run:
        run_checkpoints(run)  # every run folder is checked before anything is measured
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    cache = None if args.no_cache else TimelineCache(args.cache or default_cache_dir(), args.data, settings)
    device = pick_device(args.device)
    runs = [
        measure_run(
            run,
            args.data,
            settings,
            cache=cache,
            device=device,
            say=lambda line: print(line, file=sys.stderr),
        )
        for run in args.run
    ]
    write_json(runs, args.data, settings, args.out)
    for timeline in runs:
        print(format_table(timeline))
    print(f"wrote {args.out}")
    return 0 if all(t.rows for t in runs) else 1
