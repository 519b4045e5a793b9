"""B2-3Dnet debugger in the browser: ``python app.py`` serves it on http://127.0.0.1:8080.

With no arguments it opens the demo pairs and checkpoints that ``assets/manifest.json`` names. Your own:

    python app.py --data prepared/7scenes --split test --checkpoints 'runs/full/checkpoints/*.pt'

Your own photo, scan and intrinsics (ground truth optional; repeat the flags, or --pairs LIST, for more):

    python app.py --image photo.jpg --cloud scan.ply --intrinsics K.txt --checkpoints trained.safetensors

Watch a training run (repeat --run for several, e.g. full and BL): its checkpoints, new ones appearing as
they are written, and a Run tab of curves over steps (the pairs: --data, else the run's own, val split):

    python app.py --run runs/synth-bench/full --run runs/synth-bench/BL

--depth D.png and --gt POSE.txt add ground truth to a pair. A --pairs LIST file holds one pair a line,
IMAGE CLOUD INTRINSICS [DEPTH|-] [GT] (paths relative to the list; '-': no depth).

Every browser tab is its own view. See docs/APP.md for what the app shows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from b23d.options import add_device_argument, from_args
from viz.app.assets import DEFAULT_ASSETS, resolve_sources
from viz.app.server import LOOPBACK, AppOptions, serve
from viz.trace.user_inputs import add_user_pair_arguments, check_user_pair, user_pairs_from_args


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="app.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--assets", type=Path, default=DEFAULT_ASSETS, help="folder with manifest.json")
    parser.add_argument("--data", type=Path, help="prepared data root (metadata/, data/)")
    parser.add_argument(
        "--checkpoints", nargs="+", metavar="PATH", help=".pt / .safetensors files or globs (quote them)"
    )
    parser.add_argument(
        "--run", action="append", type=Path, default=[], metavar="RUN_DIR",
        help="a b23d train --out folder to follow (repeatable): its checkpoints and a Run tab",
    )  # fmt: skip
    parser.add_argument(
        "--split", help="split of --data to list (default: the manifest's, with --run val, else test)"
    )
    parser.add_argument("--host", default=LOOPBACK, help="address to listen on (default: loopback only)")
    parser.add_argument("--port", type=int, default=8080, help="taken: the next free one is used")
    parser.add_argument(
        "--token",
        nargs="?",
        const="",
        default=None,
        help="serve only URLs carrying this token (printed in the URL); without a value: a random one",
    )
    parser.add_argument("--cache", type=Path, help="trace cache folder (default ~/.cache/b23d/app)")
    parser.add_argument("--recordings", type=Path, default=Path("recordings"), help="where .rrd files go")
    add_device_argument(parser)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument(
        "--no-background",
        action="store_true",
        help="do not fill in the demo-set metrics and the modality gap behind the current pair",
    )
    parser.add_argument(
        "--demo-pairs", type=int, default=100, help="pairs (spread over the split) of the demo-set metrics"
    )
    add_user_pair_arguments(parser)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        user_pairs = user_pairs_from_args(args)
        for pair in user_pairs:  # a wrong file is one line now, not an error in the browser later
            for note in check_user_pair(pair):
                print(f"app.py: note: {note}", file=sys.stderr)
        sources = resolve_sources(
            args.assets,
            data=args.data,
            checkpoints=args.checkpoints,
            split=args.split,
            user_pairs=user_pairs,
            runs=args.run,
        )
        options = from_args(AppOptions, args, background=not args.no_background)
    except (OSError, ValueError) as error:
        print(f"app.py: error: {error}", file=sys.stderr)
        return 1
    return serve(sources, options)


if __name__ == "__main__":
    raise SystemExit(main())
