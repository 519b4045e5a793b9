"""B2-3Dnet debugger in the browser: ``python app.py`` serves it on http://127.0.0.1:8080.

With no arguments it opens the demo pairs and checkpoints that ``assets/manifest.json`` names. Your own:

    python app.py --data prepared/7scenes --split test --checkpoints 'runs/full/checkpoints/*.pt'

Every browser tab is its own view. See docs/APP.md for what the app shows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from b23d.options import add_device_argument, from_args
from viz.app.assets import DEFAULT_ASSETS, resolve_sources
from viz.app.server import LOOPBACK, AppOptions, serve


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="app.py", description=__doc__.splitlines()[0])
    parser.add_argument("--assets", type=Path, default=DEFAULT_ASSETS, help="folder with manifest.json")
    parser.add_argument("--data", type=Path, help="prepared data root (metadata/, data/)")
    parser.add_argument(
        "--checkpoints", nargs="+", metavar="PATH", help=".pt / .safetensors files or globs (quote them)"
    )
    parser.add_argument("--split", help="split of --data to list (default: the manifest's, else test)")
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
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        sources = resolve_sources(args.assets, data=args.data, checkpoints=args.checkpoints, split=args.split)
        options = from_args(AppOptions, args, background=not args.no_background)
    except (OSError, ValueError) as error:
        print(f"app.py: error: {error}", file=sys.stderr)
        return 1
    return serve(sources, options)


if __name__ == "__main__":
    raise SystemExit(main())
